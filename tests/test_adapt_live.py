"""`capa adapt` on live input: a watched folder and a stream cut on the fly (issue 14, part 3)."""

import shutil
import threading
import time

import pytest
from sqlalchemy import select
from test_ingest import stub_config

from capa.adapt import adapter as adapt
from capa.adapt import live as adapt_live
from capa.kb import adapt_store
from capa.kb.base import KnowledgeBase
from capa.kb.models import Clip
from capa.perception.frames import MediaError
from capa.perception.live import LiveOptions, is_stream, live_keyframes
from capa.rl.taskset import training as taskset
from capa.rl.taskset.policy import TaskSetConfig
from capa.services.build import build_from_observations
from capa.services.ingest import ingest
from capa.synth.video import write_dataset


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("live")
    clips = write_dataset(root / "videos", tasks=2, clips=2, seed=3)
    return root, clips


@pytest.fixture
def kb(tmp_path, dataset):
    root, _ = dataset
    handle = KnowledgeBase(f"sqlite:///{tmp_path / 'live.db'}")
    ingest(handle, [root / "videos"], stub_config())
    build_from_observations(handle)
    taskset.ensure(handle, TaskSetConfig(episodes=50))
    yield handle
    handle.close()


def test_live_cuts_fall_on_the_scenes_of_the_video(dataset):
    _, clips = dataset
    clip = clips[0]
    frames = list(live_keyframes(str(clip.path), LiveOptions(every=1000)))
    starts = sorted({f.scene[0] for f in frames})
    assert len(starts) == len(clip.cuts) + 1  # one keyframe per scene when scenes are short of `every`
    for found, cut in zip(starts[1:], clip.cuts):
        assert abs(found - cut) <= 1
    assert all(f.index - f.scene[0] == round(0.5 * 25) - 1 for f in frames)  # settled half a second in
    every = list(live_keyframes(str(clip.path), LiveOptions(every=0.4)))
    assert len(every) > len(frames)  # long scenes are looked at again


def test_a_stream_that_cannot_be_opened_is_one_clear_error(tmp_path):
    with pytest.raises(MediaError, match="cannot open"):
        list(live_keyframes(str(tmp_path / "nope.mp4")))
    assert is_stream("rtsp://robot.local/cam") and is_stream("/dev/video0") and is_stream("0")
    assert not is_stream("videos/a.mp4")


def test_a_stream_is_decided_per_scene_and_stops_after_the_current_observation(kb, dataset):
    _, clips = dataset
    source = str(clips[0].path)
    seen = []
    run_id = adapt_live.stream(
        kb, source, adapt.AdaptConfig(), stub_config(), stop=lambda: len(seen) >= 2, report=seen.append
    )
    with kb.begin() as conn:
        steps = adapt_store.steps(conn, run_id)
    assert len(steps) == len(seen) == 2 and steps[0]["decision"] == "known"
    # The next run over the same source continues the same run.
    again = adapt_live.stream(kb, source, adapt.AdaptConfig(), stub_config(), stop=lambda: False)
    assert again == run_id
    with kb.begin() as conn:
        assert [s["seq"] for s in adapt_store.steps(conn, run_id)][:3] == [0, 1, 2]


def _watch_in_thread(kb, folder):
    rows, done = [], threading.Event()

    def stop():
        return done.is_set()

    thread = threading.Thread(
        target=lambda: adapt_live.watch(
            kb, folder, adapt.AdaptConfig(), stub_config(), stop=stop, poll=0.1, settle=0.3, report=rows.append
        )
    )
    thread.start()
    return rows, done, thread


def test_watch_takes_each_new_file_once_and_waits_for_files_being_written(kb, tmp_path, dataset):
    _, clips = dataset
    inbox = tmp_path / "inbox"
    inbox.mkdir()
    rows, done, thread = _watch_in_thread(kb, inbox)
    try:
        shutil.copy(clips[0].path, inbox / "first.mp4")
        # A file still being written: half of it, then, after a pause, the rest.
        data = clips[1].path.read_bytes()
        growing = inbox / "second.mp4"
        growing.write_bytes(data[: len(data) // 2])
        time.sleep(0.15)
        growing.write_bytes(data)
        (inbox / "broken.mp4").write_bytes(b"not a video at all")
        deadline = time.monotonic() + 60
        while len({r["source"] for r in rows}) < 2 and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(1.0)  # another few looks at the folder: nothing is taken twice
    finally:
        done.set()
        thread.join(30)
    sources = [r["source"] for r in rows]
    assert set(sources) == {str((inbox / "first.mp4").resolve()), str(growing.resolve())}
    per_file = {s: sources.count(s) for s in set(sources)}
    with kb.begin() as conn:
        status = dict(conn.execute(select(Clip.path, Clip.status).where(Clip.pipeline.like("watch:%"))).all())
    assert status[str((inbox / "broken.mp4").resolve())] == "failed"
    assert status[str(growing.resolve())] == "done"
    # A restart over the same folder takes nothing again.
    rows2, done2, thread2 = _watch_in_thread(kb, inbox)
    time.sleep(1.5)
    done2.set()
    thread2.join(30)
    assert rows2 == [] and all(n >= 1 for n in per_file.values())


def test_the_cli_plays_a_file_as_a_stream_and_refuses_a_missing_folder(cli, tmp_path, dataset):
    root, clips = dataset
    assert cli("ingest", str(root / "videos")).exit_code == 0
    assert cli("kb", "build", "--from-observations", "--policy-episodes", "50").exit_code == 0
    result = cli("adapt", str(clips[0].path), "--live", "--every", "100", "--json")
    assert result.exit_code == 0, result.output
    missing = cli("adapt", "--watch", str(tmp_path / "nope"))
    assert missing.exit_code == 2 and "Traceback" not in missing.output
    nostream = cli("adapt", "rtsp://127.0.0.1:9/none")
    assert nostream.exit_code != 0 and "Traceback" not in nostream.output

"""`capa ingest` end to end: labels, re-runs, broken files, a real HTTP model server, kill -9."""

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time

import pytest

from capa.core.errors import CapaError
from capa.kb.base import KnowledgeBase
from capa.kb.queries import all_counts
from capa.perception import backends
from capa.perception.backends.base import Prompts
from capa.perception.backends.http import HttpOptions
from capa.perception.pipeline import PerceptionConfig
from capa.services.build import build_from_observations
from capa.services.ingest import Labelling, ingest
from capa.synth.video import write_dataset


def stub_config(**kw):
    return PerceptionConfig(
        vision=backends.resolve("vision", "stub", None, None),
        text=backends.resolve("text", "stub", None, None),
        prompts=Prompts.load(),
        **kw,
    )


@pytest.fixture
def videos(tmp_path):
    write_dataset(tmp_path / "videos", tasks=3, clips=2, seed=1)
    return tmp_path / "videos"


def rows(db, sql):
    with sqlite3.connect(db) as conn:
        return conn.execute(sql).fetchall()


def test_folders_label_clips_and_a_rerun_skips_them(videos, tmp_path):
    db = tmp_path / "k.db"
    with KnowledgeBase(f"sqlite:///{db}") as kb:
        report = ingest(kb, [videos], stub_config())
        assert (report.count("done"), report.count("failed")) == (6, 0)
        again = ingest(kb, [videos], stub_config())
        assert again.count("skipped") == 6 and again.frames == 0
        build = build_from_observations(kb)
        with kb.begin() as conn:
            counts = all_counts(conn)
    assert set(counts) == {"drinking", "walking", "cleaning"}
    assert counts["drinking"]["blue"] > 0 and counts["walking"]["green"] > 0
    assert build.totals.added == report.frames
    (n,) = rows(db, "SELECT count(*) FROM observations WHERE kind = 'ingest'")[0]
    assert n == report.frames
    assert rows(db, "SELECT DISTINCT backend, model FROM observations") == [
        ("stub/stub", "stub-vision-1 / stub-text-1")
    ]
    assert rows(db, "SELECT count(*) FROM observations WHERE description IS NULL OR frame_time IS NULL") == [(0,)]


def test_another_pipeline_is_another_observation(videos, tmp_path):
    with KnowledgeBase(f"sqlite:///{tmp_path / 'k.db'}") as kb:
        first = ingest(kb, [videos], stub_config())
        from capa.perception.frames import KeyframeOptions

        other = ingest(kb, [videos], stub_config(keyframes=KeyframeOptions(max_frames=1)))
    assert other.count("done") == 6 and other.frames == 6 and first.frames > 6


def test_label_and_unlabelled_override_folders(videos, tmp_path):
    db = tmp_path / "k.db"
    with KnowledgeBase(f"sqlite:///{db}") as kb:
        ingest(kb, [videos / "drinking"], stub_config(), Labelling(fixed="sipping"))
    assert rows(db, "SELECT DISTINCT label FROM observations") == [("sipping",)]
    db2 = tmp_path / "u.db"
    with KnowledgeBase(f"sqlite:///{db2}") as kb:
        ingest(kb, [videos], stub_config(), Labelling(unlabelled=True))
    assert rows(db2, "SELECT DISTINCT label FROM observations") == [(None,)]


def test_broken_files_get_a_failed_record_and_the_run_goes_on(videos, tmp_path):
    (videos / "drinking" / "zero.mp4").write_bytes(b"")
    (videos / "drinking" / "junk.mp4").write_bytes(b"\x13\x37" * 4000)
    data = (videos / "walking" / "clip-01.mp4").read_bytes()
    (videos / "walking" / "half.mp4").write_bytes(data[: len(data) // 3])
    warnings = []
    db = tmp_path / "k.db"
    with KnowledgeBase(f"sqlite:///{db}") as kb:
        from capa.services.ingest import Hooks

        report = ingest(kb, [videos], stub_config(), hooks=Hooks(warn=warnings.append))
    assert report.count("done") == 6 and report.count("failed") == 3
    assert len(warnings) == 3 and all(w.count("\n") == 0 for w in warnings)
    failed = rows(db, "SELECT path, error FROM clips WHERE status = 'failed' ORDER BY path")
    assert [p.rsplit("/", 1)[1] for p, _ in failed] == ["junk.mp4", "zero.mp4", "half.mp4"]
    assert "empty file" in failed[1][1]


def test_strict_stops_at_the_first_failure(videos, tmp_path):
    (videos / "cleaning" / "bad.mp4").write_bytes(b"")
    with KnowledgeBase(f"sqlite:///{tmp_path / 'k.db'}") as kb, pytest.raises(CapaError, match="--strict"):
        ingest(kb, [videos], stub_config(), strict=True)


def test_ingest_through_an_ollama_server(videos, tmp_path, httpserver):
    calls = {"vision": 0, "text": 0}

    def chat(request):
        from werkzeug import Response

        body = request.get_json()
        message = body["messages"][0]
        if "images" in message:
            calls["vision"] += 1
            content = "A person lifts a red box in a kitchen."
        else:
            calls["text"] += 1
            assert body["format"]["required"] == ["keywords"]
            content = '<think>box, kitchen</think>{"keywords": ["person", "lift", "box", "kitchen"]}'
        return Response(
            json.dumps({"message": {"role": "assistant", "content": content}, "done": True}),
            content_type="application/json",
        )

    httpserver.expect_request("/api/show").respond_with_json({"capabilities": ["completion", "vision"]})
    httpserver.expect_request("/api/chat").respond_with_handler(chat)
    url = httpserver.url_for("").rstrip("/")
    config = PerceptionConfig(
        vision=backends.resolve("vision", "ollama", url, "llava:7b"),
        text=backends.resolve("text", "ollama", url, "deepseek-r1:7b"),
        prompts=Prompts.load(),
        http=HttpOptions(attempts=2, backoff=0.01),
    )
    db = tmp_path / "k.db"
    with KnowledgeBase(f"sqlite:///{db}") as kb:
        report = ingest(kb, [videos / "walking"], config)
    assert report.count("done") == 2 and calls["vision"] == calls["text"] == report.frames
    assert rows(db, "SELECT DISTINCT description FROM observations") == [("A person lifts a red box in a kitchen.",)]
    words = {w for (w,) in rows(db, "SELECT word FROM keywords")}
    assert words == {"person", "lift", "box", "kitchen"}


def test_a_missing_model_stops_before_any_work(videos, tmp_path, httpserver):
    httpserver.expect_request("/api/show").respond_with_json({"error": "model 'llava:7b' not found"}, status=404)
    url = httpserver.url_for("").rstrip("/")
    config = PerceptionConfig(
        vision=backends.resolve("vision", "ollama", url, "llava:7b"),
        text=backends.resolve("text", "stub", None, None),
        prompts=Prompts.load(),
    )
    with KnowledgeBase(f"sqlite:///{tmp_path / 'k.db'}") as kb, pytest.raises(CapaError, match="ollama pull llava:7b"):
        ingest(kb, [videos], config)


KILL = """
import sys
from pathlib import Path
from capa.kb.base import KnowledgeBase
from capa.perception import backends
from capa.perception.backends.base import Prompts
from capa.perception.pipeline import PerceptionConfig
from capa.services.ingest import ingest
config = PerceptionConfig(vision=backends.resolve("vision", "stub", None, None),
                          text=backends.resolve("text", "stub", None, None), prompts=Prompts.load())
ingest(KnowledgeBase(sys.argv[1]), [Path(sys.argv[2])], config)
"""


@pytest.mark.slow
def test_kill_9_mid_ingest_loses_nothing_committed_and_a_rerun_completes(tmp_path):
    videos = tmp_path / "many"
    clips = write_dataset(videos, tasks=6, clips=6, seed=2)
    db = tmp_path / "kill.db"
    proc = subprocess.Popen([sys.executable, "-c", KILL, f"sqlite:///{db}", str(videos)])
    deadline, done = time.time() + 120, 0
    while time.time() < deadline and proc.poll() is None:
        time.sleep(0.02)
        try:
            done = rows(db, "SELECT count(*) FROM clips WHERE status = 'done'")[0][0]
        except sqlite3.Error:
            continue
        if done >= 3:
            break
    assert proc.poll() is None, "ingest finished before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()

    def consistent():
        per_clip = dict(rows(db, "SELECT clip_id, count(*) FROM observations GROUP BY clip_id"))
        done_clips = dict(rows(db, "SELECT id, frames FROM clips WHERE status = 'done'"))
        return per_clip == done_clips, len(done_clips)

    ok, n_done = consistent()
    assert ok and 0 < n_done < len(clips)
    with KnowledgeBase(f"sqlite:///{db}") as kb:
        report = ingest(kb, [videos], stub_config())
    assert report.count("skipped") >= n_done and report.count("failed") == 0
    ok, n_done = consistent()
    assert ok and n_done == len(clips)

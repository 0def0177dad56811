"""Evidence that accumulates over a clip, and the rule that cuts a clip where its task changes."""

import json

import pytest

from capa.kb.records import keyword_counts
from capa.novelty.clips import per_frame, segments
from capa.novelty.core import Batch, verdicts
from capa.novelty.matrix import CountsMatrix
from capa.novelty.methods import make_method
from tests.conftest import write_jsonl

TABLE = {
    # Down first: where the evidence ties, argmax takes the first task, so a tie is not "up".
    "stairs down": {"stair": 40, "railing": 30, "step": 30, "down": 30, "person": 20},
    "stairs up": {"stair": 40, "railing": 30, "step": 30, "up": 30, "person": 20},
    "drinking": {"cup": 40, "sip": 30, "mouth": 30, "drink": 30, "person": 20},
    "cleaning": {"cloth": 40, "wipe": 30, "rag": 30, "table": 30, "person": 20},
}


def run(frames, clips, method="hypotheses"):
    matrix = CountsMatrix.from_dict(TABLE)
    m = make_method(method)
    batch = Batch.encode(matrix, frames)
    scores = m(matrix, batch)
    thresholds = m.default_thresholds()[0]
    results = verdicts(matrix, batch, scores, thresholds)
    return results, segments(matrix, batch, scores, results, m.params, clips, thresholds)


def test_a_change_of_task_inside_a_clip_cuts_it_in_two():
    drink = [["cup", "sip", "mouth"], ["drink", "cup", "person"], ["sip", "mouth", "drink"]] * 2
    clean = [["cloth", "wipe", "rag"], ["rag", "table", "person"], ["wipe", "cloth", "table"]] * 2
    _, segs = run(drink + clean, ["c1"] * 12)
    assert [(s.clip, s.frames, s.result.task, s.result.decision) for s in segs] == [
        ("c1", list(range(6)), "drinking", "known"),
        ("c1", list(range(6, 12)), "cleaning", "known"),
    ]


def test_frames_each_ambiguous_add_up_to_the_right_task():
    # Most frames lack the one word that tells the stair tasks apart; the clip has it twice.
    frames = [
        ["stair", "railing", "person"],
        ["step", "stair"],
        ["stair", "up", "railing"],
        ["railing", "step"],
        ["up", "stair", "step"],
        ["stair", "railing"],
    ]
    results, segs = run(frames, ["c"] * 6)
    alone = [r.task for r in results]
    assert alone.count("stairs up") == 2  # frame by frame, only the frames with "up" are sure
    (seg,) = segs
    assert seg.result.task == "stairs up"
    assert [r.task for r in per_frame(segs, 6)] == ["stairs up"] * 6


def test_clips_are_kept_apart_and_lines_without_a_clip_are_left_out():
    frames = [["cup", "sip"], ["cloth", "wipe"], ["cup", "mouth"], ["rag", "table"]]
    _, segs = run(frames, ["a", "b", "a", None])
    assert [(s.clip, s.frames) for s in segs] == [("a", [0, 2]), ("b", [1])]
    assert per_frame(segs, 4)[3] is None


@pytest.mark.parametrize("method", ["paper", "evidence"])
def test_methods_without_a_likelihood_average_and_cut_where_the_task_changes(method):
    drink = [["cup", "sip", "mouth", "drink"]] * 4
    clean = [["cloth", "wipe", "rag", "table"]] * 4
    _, segs = run(drink + clean, ["c"] * 8, method)
    assert [s.result.task for s in segs] == ["drinking", "cleaning"]


def test_detect_reports_per_clip_and_per_frame(cli, tmp_path):
    train = write_jsonl(
        tmp_path / "train.jsonl",
        [{"task": t, "keywords": {w: c for w, c in words.items()}} for t, words in TABLE.items()],
    )
    assert cli("kb", "build", str(train), "--no-policy").exit_code == 0
    lines = (
        [{"keywords": ["cup", "sip", "mouth"], "clip": "v1", "frame": i, "task": "drinking"} for i in range(3)]
        + [{"keywords": ["cloth", "wipe", "rag"], "clip": "v1", "frame": 3 + i, "task": "cleaning"} for i in range(3)]
        + [{"keywords": ["stair", "up", "railing"], "clip": "v2", "frame": 0}]
    )
    stream = write_jsonl(tmp_path / "s.jsonl", lines)
    data = json.loads(cli("detect", "-o", str(stream), "--json", "--no-record").stdout)
    assert len(data["detections"]) == 7
    assert [(c["clip"], c["first_frame"], c["last_frame"], c["task"]) for c in data["clips"]] == [
        ("v1", 0, 2, "drinking"),
        ("v1", 3, 5, "cleaning"),
        ("v2", 0, 0, "stairs up"),
    ]
    assert data["clip_accuracy"]["decision_accuracy"] == 1.0
    text = cli("detect", "-o", str(stream), "--no-record").stdout
    assert "per clip (3 segments in 2 clips)" in text and "per clip, accuracy on 6 labelled" in text
    flat = json.loads(cli("detect", "-o", str(stream), "--json", "--no-record", "--clips", "none").stdout)
    assert flat["clips"] is None


def test_keyword_counts_normalise_like_the_kb():
    assert list(keyword_counts(["Stairs", "UP"])) == ["stair", "up"]


def test_a_video_is_one_clip(cli, tmp_path):
    videos = tmp_path / "videos"
    assert cli("kb", "synth-videos", str(videos), "--tasks", "2", "--clips", "1").exit_code == 0
    assert cli("ingest", str(videos)).exit_code == 0
    assert cli("kb", "build", "--from-observations", "--no-policy").exit_code == 0
    clip = sorted(videos.glob("*/*.mp4"))[0]
    data = json.loads(cli("detect", str(clip), "--json", "--no-record").stdout)
    (seg,) = data["clips"]
    assert seg["clip"] == str(clip) and seg["frames"] == len(data["detections"]) > 1
    assert seg["task"] == clip.parent.name and seg["decision"] == "known"

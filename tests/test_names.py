"""Names as they are (issue 33, part 4): a task name is validated once wherever it enters, and
whatever is stored reads back exactly, from the database and from the counts snapshot."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from conftest import write_jsonl
from hypothesis import given, settings
from hypothesis import strategies as st

from capa.core.errors import InputError
from capa.kb.names import MAX_NAME_CHARS, problem, task_name
from capa.novelty.matrix import CountsMatrix
from capa.services import matrix_cache


@pytest.mark.parametrize(
    "name, why",
    [
        ("drinking\x00", "unprintable character (U+0000)"),
        ("walk\ning", "unprintable character (U+000A)"),
        ("\u202egnikool", "bidirectional control (U+202E)"),
        ("look\u2066ing", "bidirectional control (U+2066)"),
        ("zero\u200bwidth", "unprintable character (U+200B)"),
        ("x" * (MAX_NAME_CHARS + 1), f"{MAX_NAME_CHARS + 1} characters long (at most {MAX_NAME_CHARS})"),
        ("", "is empty"),
        (" padded", "begins or ends with white space"),
    ],
)
def test_a_name_that_cannot_name_a_task_says_why(name, why):
    with pytest.raises(InputError, match=re.escape(why)):
        task_name(name, "f.jsonl:3")


@pytest.mark.parametrize(
    "name",
    [
        "drinking",
        "café au lait",
        "tea ceremony 茶道",
        "x" * MAX_NAME_CHARS,
        "family \U0001f468\u200d\U0001f469\u200d\U0001f467",
        "ab\u200cc",
        "شرب",
    ],
)
def test_names_people_write_are_taken_as_they_are(name):
    assert task_name(name) == name


def test_a_bad_name_in_a_jsonl_file_is_one_error_line_with_file_and_line(tmp_path, cli):
    path = write_jsonl(
        tmp_path / "train.jsonl",
        [
            {"task": "drinking", "keywords": ["cup"]},
            {"task": "drinking\u202e", "keywords": ["cup"]},
        ],
    )
    said = f"{path}:2: task name 'drinking\\u202e' holds a bidirectional control (U+202E)"
    strict = cli("kb", "build", str(path), "--no-policy", "--strict")
    assert strict.exit_code == 2 and "Traceback" not in strict.output
    assert strict.stderr.strip().splitlines() == [f"error: {said}"]
    assert "\u202e" not in strict.stderr  # the control itself never reaches the terminal
    assert json.loads(cli("kb", "tasks", "--json").stdout) == []  # --strict: nothing stored
    lenient = cli("kb", "build", str(path), "--no-policy")  # the bad line skipped, said so
    assert lenient.exit_code == 0 and f"skipped {said}" in lenient.stderr
    assert [t["task"] for t in json.loads(cli("kb", "tasks", "--json").stdout)] == ["drinking"]


def test_an_over_long_keyword_is_one_error_line(tmp_path, cli):
    path = write_jsonl(tmp_path / "train.jsonl", [{"task": "drinking", "keywords": ["cup", "y" * 5000]}])
    result = cli("kb", "build", str(path), "--no-policy", "--strict")
    assert result.exit_code == 2 and f"{path}:1: a keyword of 5000 characters" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


def test_a_folder_that_cannot_name_a_task_fails_its_clips_and_the_others_go_on(tmp_path, cli):
    from capa.synth.video import write_clip

    rng = np.random.default_rng(0)
    (tmp_path / "videos" / "drinking").mkdir(parents=True)
    bad = tmp_path / "videos" / ("x" * 250)
    bad.mkdir()
    write_clip(tmp_path / "videos" / "drinking" / "a.mp4", "drinking", rng)
    write_clip(bad / "b.mp4", "walking", rng)
    result = cli("ingest", str(tmp_path / "videos"), "--json", "--keep-going")
    assert result.exit_code == 0, result.output
    clips = {c["path"].rsplit("/", 2)[-2][:10]: c for c in json.loads(result.stdout)["files"]}
    assert clips["drinking"]["status"] == "done" and clips["drinking"]["label"] == "drinking"
    assert clips["x" * 10]["status"] == "failed" and "250 characters long" in clips["x" * 10]["error"]
    assert "250 characters long" in result.stderr


names = st.lists(st.text(min_size=1, max_size=40), min_size=1, max_size=6, unique=True)


@settings(max_examples=60, deadline=None)
@given(task_names=names, words=names)
def test_the_counts_snapshot_gives_back_every_name_and_word_exactly(tmp_path_factory, task_names, words):
    """Whatever is stored (trailing NULs, controls, surrogate-free unicode of any kind) reads
    back from the `.counts.npz` as it went in."""
    k, v = len(task_names), len(words)
    indptr = np.arange(v + 1)  # one count per word, in task (i mod k)
    matrix = CountsMatrix.from_columns(
        task_names, np.arange(1, k + 1), words, indptr, np.arange(v) % k, np.ones(v), revision=3
    )
    path = tmp_path_factory.mktemp("snap") / "kb.db.counts.npz"
    matrix_cache.save(path, "token", matrix)
    back = matrix_cache.load(path, "token")
    assert back is not None and back.task_names == task_names and list(back.vocab) == words


def test_a_task_named_with_a_trailing_nul_by_an_older_capa_keeps_its_name_through_the_snapshot(tmp_path):
    """The case issue 33 found: such a name came back as another, real task's."""
    matrix = CountsMatrix.from_columns(
        ["drinking", "drinking\x00"],
        np.array([1, 2]),
        ["cup"],
        np.array([0, 2]),
        np.array([0, 1]),
        np.array([3.0, 4.0]),
        revision=1,
    )
    matrix_cache.save(tmp_path / "s.npz", "t", matrix)
    back = matrix_cache.load(tmp_path / "s.npz", "t")
    assert back is not None and back.task_names == ["drinking", "drinking\x00"]


def test_problem_and_the_serve_model_agree():
    from pydantic import ValidationError

    from capa.serve.app import Feedback

    assert Feedback(task="drinking").task == "drinking"
    for bad in ("a\x00", "\u202eb", " c"):
        assert problem(bad) is not None
        with pytest.raises(ValidationError):
            Feedback(task=bad)

"""The `capa` command as a user meets it: help, JSON, tables, one-line errors, no tracebacks."""

import json
import sqlite3
from pathlib import Path

import pytest

from capa import __version__
from capa.cli import app
from tests.conftest import CLEANING, DRINKING, write_jsonl

COMMANDS = [
    [],
    ["kb"],
    ["kb", "build"],
    ["kb", "info"],
    ["kb", "tasks"],
    ["kb", "show"],
    ["kb", "export"],
    ["kb", "synth"],
    ["kb", "calibrate"],
    ["detect"],
]


@pytest.fixture
def seeded(cli, tmp_path):
    """A KB of the seed's Drinking task and a Cleaning task, through `capa kb build`."""
    src = write_jsonl(
        tmp_path / "akb.jsonl", [{"task": "drinking", "keywords": DRINKING}, {"task": "cleaning", "keywords": CLEANING}]
    )
    result = cli("kb", "build", str(src), "--no-policy")
    assert result.exit_code == 0, result.stderr
    return src


def test_version(cli):
    result = cli("--version")
    assert result.exit_code == 0 and result.stdout.strip() == f"capa {__version__}"


@pytest.mark.parametrize("args", COMMANDS, ids=lambda a: " ".join(a) or "capa")
def test_every_command_has_help_with_an_example(cli, args):
    result = cli(*args, "--help")
    assert result.exit_code == 0
    assert "Example" in result.stdout or "Start here" in result.stdout


def test_detect_fig2_example_end_to_end(cli, seeded):
    result = cli("detect", "--method", "paper", "--keywords", "Cups", "--json")
    assert result.exit_code == 0, result.stderr
    data = json.loads(result.stdout)
    (d,) = data["detections"]
    assert (d["task"], d["decision"]) == ("drinking", "similar")
    assert d["similarity"] == pytest.approx(0.7)
    assert data["detector"]["thresholds_from"] == "default"


def test_explain_shows_every_piece_of_eq2(cli, seeded):
    result = cli("detect", "--method", "paper", "-k", "cup", "--explain")
    assert result.exit_code == 0
    for header in ("J", "log-likelihood", "posterior", "s"):
        assert header in result.stdout
    assert "0.7000" in result.stdout and "0.3000" in result.stdout
    data = json.loads(cli("detect", "--method", "paper", "-k", "cup", "--explain", "--json").stdout)
    tasks = {t["task"]: t for t in data["detections"][0]["tasks"]}
    assert tasks["cleaning"]["posterior"] == pytest.approx(0.3)


def test_detections_are_recorded_unless_no_record(cli, seeded, tmp_path):
    cli("detect", "--method", "evidence", "-k", "cup, coffee")
    cli("detect", "--method", "evidence", "-k", "cup, coffee")
    cli("detect", "-k", "cup, coffee", "--no-record")
    with sqlite3.connect(tmp_path / "capa.db") as conn:
        rows = conn.execute("SELECT decision, method, kb_revision FROM detections").fetchall()
        n_obs = conn.execute("SELECT count(*) FROM observations WHERE kind = 'detect'").fetchone()[0]
    assert rows == [("known", "evidence", 1)] * 2
    assert n_obs == 1  # the same keywords are the same observation


def test_global_json_flag_works_too(cli, seeded):
    data = json.loads(cli("--json", "kb", "tasks").stdout)
    assert {r["task"]: r["total"] for r in data} == {"drinking": 7200, "cleaning": 2800}


def test_kb_show_prints_counts_and_p_w_given_t(cli, seeded):
    data = json.loads(cli("kb", "show", "drinking", "--top", "3", "--json").stdout)
    assert data["total"] == 7200
    assert data["keywords"][0] == {"keyword": "drink", "count": 1900, "p": pytest.approx(1900 / 7200)}
    assert len(data["keywords"]) == 3
    assert "0.2639" in cli("kb", "show", "drinking").stdout


def test_kb_export_round_trips_the_counts(cli, seeded, tmp_path):
    out = tmp_path / "akb.json"
    assert cli("kb", "export", "--out", str(out)).exit_code == 0
    data = json.loads(out.read_text())
    assert data["tasks"]["cleaning"]["counts"] == {"sponge": 1500, "person": 1200, "cup": 100}
    assert sum(data["tasks"]["drinking"]["counts"].values()) == 7200


def test_kb_info(cli, seeded):
    data = json.loads(cli("kb", "info", "--json").stdout)
    from capa.kb.migrate import head_revision

    assert data["tasks"] == 2 and data["revision"] == 1 and data["schema"] == head_revision()


def test_build_twice_counts_nothing_twice(cli, seeded):
    data = json.loads(cli("kb", "build", str(seeded), "--json", "--no-policy").stdout)
    assert (data["added"], data["skipped"], data["increments"]) == (0, 2, 0)


def test_synth_build_calibrate_detect(cli, tmp_path):
    train, cal, test = tmp_path / "train.jsonl", tmp_path / "cal.jsonl", tmp_path / "test.jsonl"
    assert cli("kb", "synth", "--out", str(train), "--per-task", "60").exit_code == 0
    assert (
        cli("kb", "synth", "--split", "stream", "--sample-seed", "1", "--size", "300", "--out", str(cal)).exit_code == 0
    )
    assert (
        cli("kb", "synth", "--split", "stream", "--sample-seed", "2", "--size", "300", "--out", str(test)).exit_code
        == 0
    )
    assert cli("kb", "build", str(train), "--no-policy").exit_code == 0
    fitted = json.loads(cli("kb", "calibrate", str(cal), "--json").stdout)
    assert fitted["after"]["decision_accuracy"] >= fitted["before"]["decision_accuracy"]
    data = json.loads(cli("detect", "-o", str(test), "--json", "--no-record").stdout)
    assert data["detector"]["thresholds_from"] == f"calibration #{fitted['calibration']}"
    assert data["detector"]["known_threshold"] == fitted["known"]
    assert data["accuracy"]["labelled"] == 300
    paper = json.loads(cli("detect", "-o", str(test), "--method", "paper", "--json", "--no-record").stdout)
    assert paper["detector"]["thresholds_from"] == "default"  # the calibration was for hypotheses
    assert data["accuracy"]["decision_accuracy"] > paper["accuracy"]["decision_accuracy"]
    assert "accuracy on 300 labelled" in cli("detect", "-o", str(test), "--no-record").stdout
    # A calibration for other parameters of the same method does not hide the one that fits.
    first = json.loads(cli("kb", "calibrate", str(cal), "--method", "paper", "--json").stdout)
    cli("kb", "calibrate", str(cal), "--method", "paper", "--alpha", "1", "--json")
    again = json.loads(cli("detect", "-o", str(test), "--method", "paper", "--json", "--no-record").stdout)
    assert again["detector"]["thresholds_from"] == f"calibration #{first['calibration']}"
    alpha = json.loads(
        cli("detect", "-o", str(test), "--method", "paper", "-p", "alpha=1", "--json", "--no-record").stdout
    )
    assert alpha["detector"]["thresholds_from"] == f"calibration #{first['calibration'] + 1}"
    listed = json.loads(cli("kb", "calibrate", "--list", "--json").stdout)
    # #1 is the build's self-calibration: the labelled #2 wins over it for the thresholds.
    assert [(r["id"], r["method"], r["kind"], r["params"].get("alpha"), r["in_use"]) for r in listed] == [
        (4, "paper", "labelled", 1.0, True),
        (3, "paper", "labelled", 0.0, True),
        (2, "hypotheses", "labelled", None, True),
        (1, "hypotheses", "self", None, True),
    ]
    cli("kb", "calibrate", str(cal), "--json")  # a newer hypotheses calibration replaces #2 in use
    listed = json.loads(cli("kb", "calibrate", "--list", "--json").stdout)
    assert [(r["id"], r["in_use"]) for r in listed] == [(5, True), (4, True), (3, True), (2, False), (1, True)]
    assert "in use" in cli("kb", "calibrate", "--list").stdout


def test_synth_is_deterministic(cli, tmp_path):
    a, b = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    cli("kb", "synth", "--split", "stream", "--seed", "5", "--out", str(a))
    cli("kb", "synth", "--split", "stream", "--seed", "5", "--out", str(b))
    assert a.read_text() == b.read_text() and a.read_text()


def one_error_line(result, code, fragment):
    assert result.exit_code == code, (result.stdout, result.stderr)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:"), result.stderr
    assert fragment in lines[0]
    assert "Traceback" not in result.stderr + result.stdout


@pytest.mark.parametrize(
    "args, code, fragment",
    [
        (["detect", "-k", ""], 2, "no keywords"),
        (["detect", "-k", "the, a, is"], 2, "no keywords"),
        (["detect"], 2, "exactly one of"),
        (["detect", "-k", "cup", "--method", "magic"], 2, "unknown method"),
        (["detect", "-k", "cup", "--alpha", "1"], 2, "does not apply"),
        (["detect", "-k", "cup", "--known-threshold", "0.5", "--similar-threshold", "0.7"], 2, "thresholds"),
        (["kb", "show", "flying"], 2, "no task named 'flying'"),
        (["kb", "build"], 2, "give JSONL files"),
        (["kb", "build", "missing.jsonl"], 2, "no such file"),
    ],
)
def test_bad_input_is_one_line_and_changes_nothing(cli, seeded, tmp_path, args, code, fragment):
    before = (tmp_path / "capa.db").stat().st_size, json.loads(cli("kb", "export").stdout)
    one_error_line(cli(*args), code, fragment)
    after = (tmp_path / "capa.db").stat().st_size, json.loads(cli("kb", "export").stdout)
    assert before[1] == after[1]


def test_only_unknown_words_is_unfamiliar_with_a_note(cli, seeded):
    result = cli("detect", "-k", "zebra, volcano")
    assert result.exit_code == 0
    assert "unfamiliar" in result.stdout and "none of these keywords" in result.stdout


def test_detect_on_an_empty_kb(cli):
    one_error_line(cli("detect", "-k", "cup"), 1, "no tasks yet")


def test_malformed_line_is_named_and_skipped_or_stops_with_strict(cli, tmp_path):
    src = tmp_path / "obs.jsonl"
    src.write_text('{"task": "a", "keywords": ["cup"]}\n{"task": "a", "keywords": [1, 2]}\n')
    result = cli("kb", "build", str(src), "--no-policy")
    assert result.exit_code == 0
    assert "obs.jsonl:2" in result.stderr and "warning" in result.stderr
    strict_src = tmp_path / "strict.jsonl"
    strict_src.write_text('{"task": "b", "keywords": ["cup"]}\n{oops\n')
    one_error_line(cli("kb", "build", "--strict", "--no-policy", str(strict_src)), 2, "strict.jsonl:2")
    assert "b" not in json.loads(cli("kb", "export").stdout)["tasks"]


def test_not_a_database_and_newer_schema(cli, tmp_path):
    junk = tmp_path / "junk.db"
    junk.write_bytes(b"\x00not sqlite" * 50)
    from typer.testing import CliRunner

    result = CliRunner().invoke(app, ["--db", str(junk), "kb", "info"])
    one_error_line(result, 1, "not a capa database")
    assert cli("kb", "info").exit_code == 0
    with sqlite3.connect(tmp_path / "capa.db") as conn:
        conn.execute("UPDATE capa_version SET version_num = 'ffff'")
    one_error_line(cli("kb", "info"), 1, "newer than this capa")


def test_db_from_environment(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    monkeypatch.setenv("CAPA_DB", str(tmp_path / "env.db"))
    result = CliRunner().invoke(app, ["kb", "info", "--json"])
    assert result.exit_code == 0
    assert json.loads(result.stdout)["database"].endswith("env.db")


def test_detect_on_frames_checks_the_kb_before_calling_any_model(cli, tmp_path):
    """An empty KB is said at once: the vision server here is dead, and is never asked."""
    import cv2
    import numpy as np

    image = tmp_path / "frame.jpg"
    cv2.imwrite(str(image), np.full((48, 64, 3), 128, np.uint8))
    result = cli("detect", str(image), "--vision-url", "http://127.0.0.1:9", "--text-backend", "stub")
    one_error_line(result, 1, "no tasks yet")


def test_a_typo_in_kb_synth_leaves_the_existing_file_as_it_was(cli, tmp_path):
    keep = tmp_path / "keep.jsonl"
    keep.write_text("precious\n")
    one_error_line(cli("kb", "synth", "--split", "foo", "--out", str(keep)), 2, "--split must be train or stream")
    assert keep.read_text() == "precious\n"
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".keep")] == []  # no temporary left


def test_a_failed_command_leaves_no_new_database_but_keeps_one_with_data(cli, db_url, tmp_path):
    path = Path(db_url.removeprefix("sqlite:///"))
    one_error_line(cli("adapt", str(tmp_path / "nonexistent_dir")), 2, "no such file or folder")
    assert not path.exists()
    built = cli(
        "kb", "build", str(write_jsonl(tmp_path / "a.jsonl", [{"task": "t", "keywords": ["cup"]}])), "--no-policy"
    )
    assert built.exit_code == 0
    one_error_line(cli("adapt", str(tmp_path / "nonexistent_dir")), 2, "no such file or folder")
    assert path.exists()


def test_help_shows_what_the_commands_promise(cli):
    group = cli("abatest", "--help").stdout
    assert "invsig" in group and "Example: capa abatest --learner dqn" in group and "resume RUN" in group
    assert "compare-IDS.png" in cli("abatest", "report", "--help").stdout


@pytest.mark.parametrize(
    "args, key",
    [
        (["kb", "synth", "--tasks", "2", "--per-task", "2"], "observations"),
        (["kb", "synth-videos", "--tasks", "1", "--clips", "1"], "clips"),
        (["kb", "export"], "tasks"),
    ],
)
def test_the_writing_commands_say_what_they_wrote_as_json(cli, tmp_path, args, key):
    target = tmp_path / ("videos" if "synth-videos" in args else "out.json")
    args = [*args, str(target)] if "synth-videos" in args else [*args, "--out", str(target)]
    result = cli(*args, "--json")
    assert result.exit_code == 0, result.stderr
    assert key in json.loads(result.stdout)


def test_a_keyword_file_given_to_detect_as_a_frame_points_to_observations(cli, tmp_path):
    path = write_jsonl(tmp_path / "train.jsonl", [{"task": "drinking", "keywords": ["cup"]}])
    assert cli("kb", "build", str(path), "--no-policy").exit_code == 0
    result = cli("detect", str(path))
    assert result.exit_code == 2
    assert result.stderr.strip().splitlines() == [
        f"error: {path} holds observation lines, not frames: `capa detect --observations {path}` reads it"
    ]


def test_serve_on_a_port_in_use_is_one_line_before_anything_is_printed(cli):
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        result = cli("serve", "--port", str(port))
    assert result.exit_code == 1 and "capa serve: http" not in result.stderr
    (line,) = result.stderr.strip().splitlines()
    assert line.startswith(f"error: cannot listen on 127.0.0.1:{port}:")


def test_a_failed_strict_build_of_a_new_database_leaves_no_file(cli, tmp_path):
    """Issue 30's first-run edge: the build stops before anything is written, so the database
    it would have made is not left behind empty."""
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"bogus": 1}\n')
    one_error_line(cli("kb", "build", "--strict", "--no-policy", str(bad)), 2, "bad.jsonl:1")
    assert not (tmp_path / "capa.db").exists()


def test_ctrl_c_in_kb_build_says_what_was_kept_and_a_rerun_completes(cli, tmp_path, monkeypatch):
    from capa.services import build

    src = tmp_path / "obs.jsonl"
    src.write_text("".join(f'{{"task": "t{i % 3}", "keywords": ["cup", "w{i}"]}}\n' for i in range(3 * build.BATCH)))
    real, calls = build._write, []

    def interrupted_after_one(*args, **kwargs):
        if calls:
            raise KeyboardInterrupt
        calls.append(1)
        real(*args, **kwargs)

    monkeypatch.setattr(build, "_write", interrupted_after_one)
    result = cli("kb", "build", "--no-policy", str(src))
    assert result.exit_code == 130 and "interrupted; what was already committed is kept" in result.stderr
    kept = json.loads(cli("kb", "info", "--json").stdout)
    assert kept["observations"] == build.BATCH  # the first batch's transaction, whole
    monkeypatch.setattr(build, "_write", real)
    assert cli("kb", "build", "--no-policy", str(src)).exit_code == 0
    assert json.loads(cli("kb", "info", "--json").stdout)["observations"] == 3 * build.BATCH

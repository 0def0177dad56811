"""The hostile cases issue 33 found, each a test (part 5): one `error:` line and a non-zero exit
where the job cannot go on, never a traceback; memory-sizing settings refused before allocation;
a knowledge base that can only be read opens for reading."""

from __future__ import annotations

import json
import os
import sqlite3
import struct
import subprocess
import sys
import zlib

import pytest
from conftest import write_jsonl
from typer.testing import CliRunner

from capa.cli import app

CAPA = [sys.executable, "-c", "from capa.cli import main; main()"]


def _png(width: int, height: int) -> bytes:
    """A PNG whose header claims width x height pixels (its data is a few bytes)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(b"\x00" * 10))
        + chunk(b"IEND", b"")
    )


@pytest.fixture
def built(tmp_path):
    """A small KB (one task named with a non-ASCII letter) and the `capa` invocations on it."""
    train = write_jsonl(
        tmp_path / "train.jsonl",
        [
            {"task": "drinking", "keywords": ["cup", "coffee"]},
            {"task": "walking", "keywords": ["street", "shoes"]},
            {"task": "café", "keywords": ["croissant"]},
        ],
    )
    db = tmp_path / "capa.db"
    runner = CliRunner()

    def capa(*args: str):
        return runner.invoke(app, ["--db", str(db), *args], prog_name="capa")

    assert capa("kb", "build", str(train), "--no-policy").exit_code == 0
    return capa, db, tmp_path


def _one_error(result, fragment: str, code: int | None = None) -> None:
    assert result.exit_code != 0 if code is None else result.exit_code == code, result.output
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    lines = result.stderr.strip().splitlines()
    assert [line for line in lines if line.startswith("error:")] == lines[-1:] and fragment in lines[-1], lines


def _run(args: list[str], **kw) -> subprocess.CompletedProcess:
    env = {**os.environ, **kw.pop("env", {})}
    return subprocess.run([*CAPA, *args], capture_output=True, text=True, env=env, timeout=120, **kw)


def test_a_database_url_with_a_port_that_is_not_a_number(built):
    capa, _, _ = built
    _one_error(capa("--db", "postgresql://user:secret@h:x/db", "kb", "info"), "is not a database URL")
    assert "secret" not in capa("--db", "postgresql://user:secret@h:x/db", "kb", "info").stderr


def test_an_image_whose_header_claims_65535_squared_pixels(built):
    capa, _, root = built
    (root / "huge.png").write_bytes(_png(65535, 65535))
    assert len(_png(65535, 65535)) < 100
    _one_error(capa("detect", str(root / "huge.png")), "no readable video or image")
    folder = root / "videos" / "drinking"
    folder.mkdir(parents=True)
    (folder / "huge.png").write_bytes(_png(65535, 65535))
    import cv2
    import numpy as np

    cv2.imwrite(str(folder / "fine.png"), np.full((48, 64, 3), 120, np.uint8))
    result = capa("ingest", str(root / "videos"), "--json")
    assert result.exit_code == 1 and "1 of 2 files failed" in result.stderr  # the folder goes on past the bad file
    files = {f["path"].rsplit("/", 1)[-1]: f for f in json.loads(result.stdout)["files"]}
    assert files["fine.png"]["status"] == "done" and files["huge.png"]["status"] == "failed"
    assert "header claims more than" in files["huge.png"]["error"]


@pytest.mark.parametrize(
    "learner, setting",
    [
        ("q", "theta_buckets=1000000000"),
        ("dqn", "hidden=100000000"),
        ("ac", "hidden=1000000000"),
        ("ppo", "n_steps=1000000000"),
    ],
)
def test_settings_that_size_memory_are_refused_before_allocation(built, learner, setting):
    capa, _, _ = built
    result = capa(
        "abatest", "--learner", learner, "--trials", "1", "--max-epochs", "2", "--success-window", "1", "--set", setting
    )
    _one_error(result, "of memory; this machine has", code=2)


def test_a_count_another_tool_stored_as_text_is_named(built):
    capa, db, _ = built
    raw = sqlite3.connect(db)
    raw.execute("UPDATE task_keywords SET count = 'abc' WHERE task_id = (SELECT id FROM tasks WHERE name = 'walking')")
    raw.commit()
    raw.close()
    _one_error(capa("kb", "export"), "not whole numbers")


@pytest.mark.parametrize("where", ["/dev/zero", "fifo"])
def test_a_stop_list_or_stream_that_never_ends_is_refused(built, where):
    capa, _, root = built
    if where == "fifo":
        where = str(root / "pipe.jsonl")  # a FIFO by a JSONL name: reading it would hang
        os.mkfifo(where)
    _one_error(capa("--stopwords", where, "--db", str(root / "new.db"), "kb", "info"), "not a regular file")
    if where != "/dev/zero":
        _one_error(capa("kb", "build", where), "not a regular file")
        _one_error(capa("adapt", where), "not a regular file")


def test_a_bom_on_the_first_line_is_not_bad_json(built):
    capa, _, root = built
    path = root / "bom.jsonl"
    path.write_bytes(b"\xef\xbb\xbf" + json.dumps({"task": "reading", "keywords": ["book"]}).encode() + b"\n")
    assert capa("kb", "build", str(path), "--no-policy", "--strict").exit_code == 0
    assert "reading" in capa("kb", "tasks").stdout


def test_a_line_too_long_to_be_an_observation_is_refused_at_once(built):
    capa, _, root = built
    path = root / "long.jsonl"
    words = " ".join(f"w{i}" for i in range(1_200_000))  # ~9.5 MB on one line
    path.write_text(json.dumps({"task": "x", "keywords": [words]}) + "\n")
    _one_error(capa("kb", "build", str(path), "--strict"), "one observation per line", code=2)


def test_an_error_never_echoes_a_100_kb_name(built):
    capa, _, _ = built
    result = capa("kb", "show", "x" * 100_000)
    assert result.exit_code != 0 and len(result.stderr) < 1000


def test_stdout_on_a_full_disk_is_one_line(built):
    _, db, _ = built
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full here")
    with open("/dev/full", "w") as full:
        result = subprocess.run(
            [*CAPA, "--db", str(db), "kb", "tasks"], stdout=full, stderr=subprocess.PIPE, text=True, timeout=120
        )
    assert result.returncode == 1 and "Traceback" not in result.stderr and "Exception ignored" not in result.stderr
    assert result.stderr.strip().splitlines() == ["error: No space left on device"]


def test_an_out_file_the_disk_cannot_hold_is_one_line_and_the_old_file_stays(built):
    """A file-size limit stands in for a full disk: the write fails with an OSError midway."""
    _, db, root = built
    out = root / "synth.jsonl"
    out.write_text("kept\n")
    limit = (
        "import resource, signal; signal.signal(signal.SIGXFSZ, signal.SIG_IGN); "
        "resource.setrlimit(resource.RLIMIT_FSIZE, (20000, 20000)); from capa.cli import main; main()"
    )
    result = subprocess.run(
        [sys.executable, "-c", limit, "--db", str(db), "kb", "synth", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 1 and "Traceback" not in result.stderr
    (line,) = result.stderr.strip().splitlines()
    assert line.startswith(f"error: cannot write {out}: File too large")
    assert out.read_text() == "kept\n" and [p.name for p in root.iterdir() if p.name.startswith(".synth")] == []


def test_a_terminal_that_cannot_show_a_letter_gets_it_escaped(built):
    _, db, _ = built
    result = _run(["--db", str(db), "kb", "tasks"], env={"PYTHONIOENCODING": "ascii"})
    assert result.returncode == 0, result.stderr
    assert "caf\\xe9" in result.stdout and "Traceback" not in result.stderr


def _as_a_reader(fn):
    """Run `fn` where the KB cannot be written: as root, in a child that became `nobody`."""
    if os.geteuid() != 0:
        return fn()
    read, write = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: never returns into pytest
        os.close(read)
        try:
            os.setgid(65534)
            os.setuid(65534)
            answer = json.dumps(fn())
        except BaseException as err:  # noqa: BLE001 - sent to the parent, which fails the test
            answer = json.dumps({"child failed": repr(err)})
        os.write(write, answer.encode())
        os._exit(0)
    os.close(write)
    chunks = []
    while chunk := os.read(read, 1 << 16):
        chunks.append(chunk)
    os.waitpid(pid, 0)
    return json.loads(b"".join(chunks))


def test_a_knowledge_base_that_can_only_be_read_opens_for_reading(built):
    import shutil
    import tempfile
    from pathlib import Path

    capa, db, _ = built
    shelf = Path(tempfile.mkdtemp(prefix="capa-readonly-"))  # outside pytest's folder, which only root may enter
    (shelf / "capa.db").write_bytes(db.read_bytes())  # closed cleanly: no -wal beside it
    expected = json.loads(capa("--db", str(shelf / "capa.db"), "kb", "tasks", "--json").stdout)
    detect = json.loads(capa("--db", str(shelf / "capa.db"), "detect", "--keywords", "cup, coffee", "--json").stdout)
    for extra in shelf.iterdir():
        if extra.name != "capa.db":
            extra.unlink()  # what the warm-up runs left (the counts snapshot, a -shm)
    os.chmod(shelf / "capa.db", 0o444)
    os.chmod(shelf, 0o555)
    try:

        def read_it():
            runner = CliRunner()
            url = ["--db", str(shelf / "capa.db")]
            tasks = runner.invoke(app, [*url, "kb", "tasks", "--json"])
            seen = runner.invoke(app, [*url, "detect", "--keywords", "cup, coffee", "--json"])
            build = runner.invoke(app, [*url, "kb", "build", str(shelf / "x.jsonl")])
            return {
                "tasks": [tasks.exit_code, tasks.stdout, tasks.stderr],
                "detect": [seen.exit_code, seen.stdout, seen.stderr],
                "build": [build.exit_code, build.stderr],
            }

        got = _as_a_reader(read_it)
    finally:
        os.chmod(shelf, 0o755)
        shutil.rmtree(shelf)
    assert "child failed" not in got, got
    assert got["tasks"][0] == 0 and json.loads(got["tasks"][1]) == expected, got["tasks"]
    assert got["detect"][0] == 0 and "not logged" in got["detect"][2], got["detect"]
    assert [r["decision"] for r in json.loads(got["detect"][1])["detections"]] == [
        r["decision"] for r in detect["detections"]
    ]
    assert got["build"][0] != 0 and "Traceback" not in got["build"][1]


def test_media_that_is_not_what_its_name_says_is_one_line_each_and_stores_no_observation(built):
    capa, db, root = built
    folder = root / "bad" / "drinking"
    folder.mkdir(parents=True)
    (folder / "notes.mp4").write_text("this is text, not a video\n" * 50)
    (folder / "empty.mp4").write_bytes(b"")
    (folder / "bomb.png").write_bytes(_png(100_000, 100_000))
    for name in ("notes.mp4", "empty.mp4", "bomb.png"):
        alone = capa("detect", str(folder / name))
        assert alone.exit_code != 0 and "Traceback" not in alone.output, name
        assert [line for line in alone.stderr.splitlines() if line.startswith(("warning:", "error:"))][-1].startswith(
            "error:"
        ), alone.stderr
    run = capa("ingest", str(root / "bad"), "--json")
    assert run.exit_code == 1 and "3 of 3 files failed" in run.stderr  # the exit code says so
    files = {f["path"].rsplit("/", 1)[-1]: f for f in json.loads(run.stdout)["files"]}
    assert {n: f["status"] for n, f in files.items()} == {
        "notes.mp4": "failed",
        "empty.mp4": "failed",
        "bomb.png": "failed",
    }
    raw = sqlite3.connect(db)
    stored = raw.execute("SELECT count(*) FROM observations WHERE kind = 'ingest'").fetchone()[0]
    raw.close()
    assert stored == 0

"""Files that are not capa's stay as they were (issue 33, part 3): a database is recognised as
capa's (or empty) before any pragma or DDL, and `--out` writes a regular file or a new name only."""

from __future__ import annotations

import hashlib
import os
import sqlite3

import pytest
from sqlalchemy import create_engine, text

from capa.core.errors import CapaError
from capa.kb.base import KnowledgeBase


def _snapshot(folder) -> dict[str, str]:
    """Every file in `folder` by name -> the sha256 of its bytes."""
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir()) if p.is_file()}


def _sqlite_file(path, *statements: str):
    raw = sqlite3.connect(path)
    for statement in statements:
        raw.execute(statement)
    raw.commit()
    raw.close()
    return path


@pytest.mark.parametrize(
    "statements",
    [
        ("CREATE TABLE tasks (id INTEGER, title TEXT)",),  # named as capa's, but another tool's (and empty)
        ("CREATE TABLE notes (id INTEGER PRIMARY KEY, body TEXT)", "INSERT INTO notes VALUES (1, 'mine')"),
        ("CREATE TABLE keywords (id INTEGER PRIMARY KEY, word VARCHAR(200) NOT NULL)",),  # capa's columns, half of them
    ],
    ids=["capa-named", "unrelated", "capa-like"],
)
def test_a_foreign_sqlite_file_is_refused_and_left_byte_for_byte(tmp_path, cli, statements):
    folder = tmp_path / "theirs"
    folder.mkdir()
    db = _sqlite_file(folder / "f.db", *statements)
    before = _snapshot(folder)
    result = cli("--db", str(db), "kb", "info")
    assert result.exit_code == 1 and "not a capa knowledge base" in result.stderr
    assert "Traceback" not in result.output and len(result.stderr.strip().splitlines()) == 1
    assert _snapshot(folder) == before  # no WAL switch, no -wal or -shm file, no table dropped or made
    raw = sqlite3.connect(db)
    assert raw.execute("PRAGMA journal_mode").fetchone() == ("delete",)
    raw.close()


def test_a_file_that_is_not_sqlite_is_refused_unchanged(tmp_path, cli):
    (tmp_path / "notes.txt").write_text("not a database\n" * 100)
    before = _snapshot(tmp_path)
    result = cli("--db", str(tmp_path / "notes.txt"), "kb", "tasks")
    assert result.exit_code == 1 and "not a SQLite file" in result.stderr
    assert _snapshot(tmp_path) == before


def test_new_empty_optuna_and_capa_files_open(tmp_path):
    (tmp_path / "empty.db").write_bytes(b"")
    KnowledgeBase(f"sqlite:///{tmp_path / 'empty.db'}").close()  # an empty file is capa's to fill
    KnowledgeBase(f"sqlite:///{tmp_path / 'new.db'}").close()
    KnowledgeBase(f"sqlite:///{tmp_path / 'new.db'}").close()  # and then it is capa's
    optuna = _sqlite_file(
        tmp_path / "study.db", "CREATE TABLE studies (study_id INTEGER PRIMARY KEY, study_name VARCHAR(512))"
    )
    KnowledgeBase(f"sqlite:///{optuna}").close()  # `capa tune` shares a file with Optuna


def test_postgresql_refuses_tables_named_as_capas_and_keeps_others(pg_url):
    engine = create_engine(pg_url)
    with engine.begin() as conn:
        conn.execute(text("CREATE TABLE invoices (id INTEGER PRIMARY KEY)"))
        conn.execute(text("INSERT INTO invoices VALUES (7)"))
    KnowledgeBase(pg_url).close()  # another application's tables beside capa's: fine
    with engine.connect() as conn:
        assert conn.execute(text("SELECT id FROM invoices")).scalar() == 7
    with engine.begin() as conn:
        conn.execute(text("DROP TABLE capa_version"))  # now capa's tables look like another tool's
    with pytest.raises(CapaError, match="capa did not make"):
        KnowledgeBase(pg_url)
    with engine.connect() as conn:  # and nothing was changed
        assert (
            conn.execute(text("SELECT count(*) FROM information_schema.tables WHERE table_name = 'tasks'")).scalar()
            == 1
        )
    engine.dispose()


def test_out_onto_a_fifo_is_refused_and_the_fifo_kept(tmp_path, cli):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    for args in (["kb", "synth", "--out", str(fifo)], ["kb", "export", "--out", str(fifo)]):
        result = cli(*args)
        assert result.exit_code != 0 and "not a regular file" in result.stderr, args
        assert fifo.is_fifo()


def test_out_through_a_link_writes_the_file_it_names_and_keeps_the_link(tmp_path, cli):
    target = tmp_path / "data" / "train.jsonl"
    target.parent.mkdir()
    target.write_text("old\n")
    link = tmp_path / "latest.jsonl"
    link.symlink_to(target)
    assert cli("kb", "synth", "--out", str(link)).exit_code == 0
    assert link.is_symlink() and target.read_text() != "old\n" and target.read_text().startswith("{")


def test_an_over_long_out_name_is_one_error_line(tmp_path, cli):
    result = cli("kb", "synth", "--out", str(tmp_path / ("x" * 300 + ".jsonl")))
    assert result.exit_code != 0 and "Traceback" not in result.output
    assert "File name too long" in result.stderr and len(result.stderr.strip().splitlines()) == 1

"""The counts matrix persisted between processes: used when it is current, rebuilt when not."""

import shutil

import numpy as np
import pytest

from capa.kb.base import KnowledgeBase
from capa.services import detection
from capa.services.build import build_from_jsonl
from capa.services.matrix_cache import cache_path
from tests.conftest import write_jsonl


@pytest.fixture
def built(tmp_path):
    url = f"sqlite:///{tmp_path / 'capa.db'}"
    train = write_jsonl(
        tmp_path / "t.jsonl",
        [{"task": "drinking", "keywords": ["cup", "sip"]}, {"task": "cleaning", "keywords": ["cloth", "wipe", "cup"]}],
    )
    with KnowledgeBase(url) as kb:
        build_from_jsonl(kb, [train])
    return url, tmp_path


def fresh_load(url, monkeypatch=None, sql_allowed=True):
    """load_matrix as a new process would; with sql_allowed=False, reading SQL fails the test."""
    if not sql_allowed:
        monkeypatch.setattr(detection, "counts_snapshot", lambda conn: pytest.fail("read SQL"))
    with KnowledgeBase(url) as kb:
        matrix = detection.load_matrix(kb)
    if not sql_allowed:
        monkeypatch.undo()
    return matrix


def same(a, b):
    return (
        a.task_names == b.task_names
        and a.vocab == b.vocab
        and a.revision == b.revision
        and np.array_equal(a.indptr, b.indptr)
        and np.array_equal(a.task_index, b.task_index)
        and np.array_equal(a.counts, b.counts)
        and np.array_equal(a.word_totals, b.word_totals)
        and np.array_equal(a.totals, b.totals)
        and np.array_equal(a.task_ids, b.task_ids)
    )


def test_a_cold_load_reads_the_snapshot_the_first_one_wrote(built, monkeypatch):
    url, tmp = built
    first = fresh_load(url)
    assert (tmp / "capa.db.counts.npz").is_file() and cache_path(url) == tmp / "capa.db.counts.npz"
    again = fresh_load(url, monkeypatch, sql_allowed=False)
    assert same(first, again)
    with KnowledgeBase(url) as kb:  # and it detects exactly as the SQL read does
        from capa.novelty.core import Batch
        from capa.novelty.methods import make_method

        sql = detection.CountsMatrix.from_snapshot(detection.counts_snapshot(kb.engine.connect()))
    method = make_method("hypotheses")
    for m in (sql, again):
        m.derived.clear()
    a, b = (method(m, Batch.encode(m, [["cup", "sip"], ["cloth", "zzz"]])) for m in (sql, again))
    assert np.allclose(a.decision, b.decision) and np.allclose(a.similarity, b.similarity)


def test_a_write_makes_the_snapshot_stale_and_it_is_rebuilt(built, monkeypatch):
    url, tmp = built
    fresh_load(url)
    more = write_jsonl(tmp / "more.jsonl", [{"task": "drinking", "keywords": ["mug"]}])
    with KnowledgeBase(url) as kb:
        build_from_jsonl(kb, [more])
    after = fresh_load(url)
    assert "mug" in after.vocab
    assert "mug" in fresh_load(url, monkeypatch, sql_allowed=False).vocab  # rewritten for the new state


@pytest.mark.parametrize("damage", [b"", b"not a zip", None])
def test_a_damaged_snapshot_is_rebuilt_silently(built, damage):
    url, tmp = built
    good = fresh_load(url)
    path = tmp / "capa.db.counts.npz"
    if damage is None:
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])  # cut in half
    else:
        path.write_bytes(damage)
    assert same(fresh_load(url), good)
    assert path.stat().st_size > 100  # written again, whole


def test_a_restored_backup_changed_again_never_reads_the_newer_snapshot(built, tmp_path):
    url, tmp = built
    shutil.copy(tmp / "capa.db", tmp / "backup.db")  # revision 1
    one = write_jsonl(tmp / "one.jsonl", [{"task": "drinking", "keywords": ["mug"]}])
    with KnowledgeBase(url) as kb:
        build_from_jsonl(kb, [one])  # revision 2
    assert "mug" in fresh_load(url).vocab  # snapshot of revision 2 written
    shutil.copy(tmp / "backup.db", tmp / "capa.db")
    other = write_jsonl(tmp / "other.jsonl", [{"task": "drinking", "keywords": ["kettle"]}])
    with KnowledgeBase(url) as kb:
        build_from_jsonl(kb, [other])  # revision 2 again, other counts
    matrix = fresh_load(url)
    assert matrix.revision == 2 and "kettle" in matrix.vocab and "mug" not in matrix.vocab


def test_memory_databases_persist_nothing_and_server_urls_use_the_cache_folder(monkeypatch, tmp_path):
    assert cache_path("sqlite://") is None
    monkeypatch.setenv("CAPA_CACHE_DIR", str(tmp_path))
    a = cache_path("postgresql+psycopg://capa:secret@db.example/capa")
    b = cache_path("postgresql+psycopg://capa:other@db.example/capa")
    assert a is not None and a.parent == tmp_path and a == b  # the password is not part of the key
    assert "secret" not in str(a)

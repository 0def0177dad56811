"""The counts an adapter keeps in memory never hide another process's write (issue 32: the
rebuilt matrix was labelled with a revision read after the commit, so a write that committed
in between looked read, for good)."""

from collections import Counter

from conftest import write_jsonl

from capa.adapt.akb import LiveAKB
from capa.kb import adapt_store
from capa.kb.base import KnowledgeBase
from capa.services.build import build_from_jsonl


def _word_total(matrix, word: str) -> float:
    column = matrix.vocab.get(word)
    return 0.0 if column is None else float(matrix.word_totals[column])


def _step(kb, akb, tid, words):
    """One adapter step as `Adapter.step` makes it: the lock, the counts as they are, a write."""
    akb.begin_step()
    with kb.begin() as conn:
        adapt_store.lock(conn)
        seen = akb.current(conn)
        akb.count(conn, tid, Counter(words))
        akb.finish(conn)
    akb.committed()
    return seen


def _now(kb, akb):
    with kb.begin() as conn:
        adapt_store.lock(conn)
        return akb.current(conn)


def test_a_write_between_two_steps_of_another_process_is_read(file_url, tmp_path):
    mine, other = KnowledgeBase(file_url), KnowledgeBase(file_url)
    try:
        lines = [
            {"task": t, "keywords": words}
            for t, words in (("drinking", ["cup", "sip"]), ("walking", ["legs", "stride"]))
        ]
        build_from_jsonl(mine, [write_jsonl(tmp_path / "train.jsonl", lines)])
        akb = LiveAKB(mine)
        before = _now(mine, akb)
        tid = int(before.task_ids[before.task_names.index("drinking")])
        with other.begin() as conn:  # another service counts "kettle" after this one last read
            adapt_store.count(conn, tid, Counter({"kettle": 3}))
        seen = _step(mine, akb, tid, {"cup": 1})  # this one's next step sees it, under the lock
        assert _word_total(seen, "kettle") == 3.0
        now = _now(mine, akb)
        assert _word_total(now, "kettle") == 3.0 and _word_total(now, "cup") == _word_total(before, "cup") + 1
        assert now.revision == mine.revision()
        # A step with nobody writing in between keeps the counts in memory, labelled exactly.
        _step(mine, akb, tid, {"sip": 2})
        assert akb.matrix is not None and akb.matrix.revision == mine.revision()
        kept = akb.matrix
        assert _now(mine, akb) is kept and _word_total(kept, "sip") == _word_total(now, "sip") + 2
    finally:
        mine.close()
        other.close()

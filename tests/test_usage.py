"""Which tasks use a word (capa.novelty.usage), worked by hand on two small KBs."""

from capa.novelty import usage
from capa.novelty.matrix import CountsMatrix

# Each task has words of its own and shares "room" (and B, C share "chair"): the tasks that
# have a word tell its use; the rate-based reading is not needed.
APART = {
    "A": {"room": 5, "cup": 4, "sip": 3},
    "B": {"room": 5, "cloth": 4, "chair": 1},
    "C": {"room": 5, "stairs": 4, "chair": 1},
}
# Every task has every word; they differ only in how often they show each: "room" is shown
# often by all, each activity word often by one task and rarely by the others.
SHARED = {
    "A": {"room": 6, "cup": 6, "cloth": 1, "stairs": 1},
    "B": {"room": 6, "cup": 1, "cloth": 6, "stairs": 1},
    "C": {"room": 6, "cup": 1, "cloth": 1, "stairs": 6},
}


def _users(table):
    m = CountsMatrix.from_dict(table)
    return m, {w: float(usage.users(m, usage.shares_vocabulary(m))[i]) for w, i in m.vocab.items()}


def test_tasks_with_words_of_their_own_use_the_words_they_have():
    m, users = _users(APART)
    # Words fewer than half the tasks (1.5) have: cup 4 + sip 3 + cloth 4 + stairs 4 = 15
    # occurrences. By rate (A's mean count 12 / 3 = 4, B's and C's 10 / 3): sip (3 < 4) and chair
    # (1 < 10 / 3) are used by none, so chair's 2 join: 17. 15 >= 0.5 x 17: not shared.
    assert not usage.shares_vocabulary(m)
    assert users == {"room": 3.0, "cup": 1.0, "sip": 1.0, "cloth": 1.0, "chair": 2.0, "stairs": 1.0}


def test_in_a_vocabulary_every_task_shares_a_task_uses_what_it_shows_at_its_mean_rate_or_more():
    m, users = _users(SHARED)
    # Had by fewer than half the tasks: no word (0 occurrences); by rate (each task's mean
    # count 14 / 4 = 3.5): cup, cloth and stairs are each used by one task (8 occurrences each).
    assert usage.shares_vocabulary(m)
    assert users == {"room": 3.0, "cup": 1.0, "cloth": 1.0, "stairs": 1.0}
    assert usage.users(m, True) is usage.users(m, True)  # computed once per KB snapshot
    assert list(usage.users(m, False)) == [3.0] * 4  # every task has every word

"""The batched numpy detectors equal a plain per-word loop over dicts, and batch == one by one."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from capa.novelty import evidence, paper
from capa.novelty.core import Batch
from capa.novelty.matrix import CountsMatrix

VOCAB = [f"w{i}" for i in range(12)]


def naive_paper(table, words, alpha=0.0, classic=False):
    """Eq. 1-6 written out with dicts and loops, as a reader of the seed would."""
    vocab = {w for counts in table.values() for w, c in counts.items() if c > 0}
    unique = list(dict.fromkeys(words))
    known = [w for w in unique if w in vocab]
    lik = {}
    for task, counts in table.items():
        n = sum(counts.values())
        p = 1.0
        for w in known:
            p *= (counts.get(w, 0) + alpha) / (n + alpha * len(vocab))
        lik[task] = p
    z = sum(lik.values())
    out = {}
    for task, counts in table.items():
        v_i = {w for w, c in counts.items() if c > 0}
        inter = len(set(unique) & v_i)
        denom = len(set(unique) | v_i) if classic else len(unique)
        out[task] = (inter / denom) * (lik[task] / z if z > 0 else 0.0)
    return out


tables = st.dictionaries(
    st.sampled_from(["a", "b", "c", "d"]),
    st.dictionaries(st.sampled_from(VOCAB), st.integers(1, 50), min_size=1, max_size=8),
    min_size=1,
    max_size=4,
)
observations = st.lists(st.sampled_from(VOCAB + ["new1", "new2"]), min_size=1, max_size=6)


@settings(max_examples=150, deadline=None)
@given(tables, observations, st.sampled_from([0.0, 0.5, 1.0]), st.booleans())
def test_paper_equals_the_naive_loop(table, words, alpha, classic):
    m = CountsMatrix.from_dict(table)
    s = paper.scores(m, Batch.encode(m, [words]), paper.PaperParams(alpha, "classic" if classic else "observation"))
    expected = naive_paper(table, words, alpha, classic)
    for i, task in enumerate(m.task_names):
        assert s.similarity[0, i] == pytest.approx(expected[task], rel=1e-9, abs=1e-12)


def naive_evidence(table, words, beta=0.7, mu_share=0.05):
    vocab = sorted({w for counts in table.values() for w in counts})
    totals = {t: sum(c.values()) for t, c in table.items()}
    word_total = {w: sum(c.get(w, 0) for c in table.values()) for w in vocab}
    grand = sum(word_total.values())
    p_bg = {w: (word_total[w] + 1) / (grand + len(vocab)) for w in vocab}
    mu = mu_share * max(sum(totals.values()) / len(totals), 1.0)
    unique = list(dict.fromkeys(words))
    known = [w for w in unique if w in p_bg]
    log_l = {t: sum(math.log((table[t].get(w, 0) + mu * p_bg[w]) / (totals[t] + mu)) for w in known) for t in table}
    top = max(log_l.values())
    z = sum(math.exp(v - top) for v in log_l.values())
    out = {}
    for t, counts in table.items():
        hits = sum(1 for w in unique if counts.get(w, 0) > 0)
        coverage = (hits + beta * (len(known) - hits)) / len(unique)
        out[t] = coverage * math.exp(log_l[t] - top) / z
    return out


@settings(max_examples=150, deadline=None)
@given(tables, observations)
def test_evidence_equals_its_formula_written_out(table, words):
    m = CountsMatrix.from_dict(table)
    s = evidence.scores(m, Batch.encode(m, [words]))
    expected = naive_evidence(table, words)
    for i, task in enumerate(m.task_names):
        assert s.similarity[0, i] == pytest.approx(expected[task], rel=1e-9, abs=1e-12)


@pytest.mark.parametrize("score", [paper.scores, evidence.scores])
def test_a_batch_equals_one_observation_at_a_time(score):
    rng = np.random.default_rng(7)
    table = {f"t{k}": {w: int(rng.integers(1, 30)) for w in rng.choice(VOCAB, 6, replace=False)} for k in range(5)}
    m = CountsMatrix.from_dict(table)
    obs = [list(rng.choice(VOCAB + ["zz"], int(rng.integers(1, 7)))) for _ in range(40)]
    together = score(m, Batch.encode(m, obs))
    for b, words in enumerate(obs):
        alone = score(m, Batch.encode(m, [words]))
        np.testing.assert_allclose(together.similarity[b], alone.similarity[0])
        np.testing.assert_allclose(together.posterior[b], alone.posterior[0])

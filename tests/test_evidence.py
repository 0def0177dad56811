"""Method `evidence`: worked numbers, and the failures of `paper` it is built to mend."""

import math

import numpy as np
import pytest

from capa.core.errors import InputError
from capa.novelty import evidence, paper
from capa.novelty.core import Batch, Thresholds, verdicts
from capa.novelty.matrix import CountsMatrix

TABLE = {
    "drinking": {"cup": 60, "coffee": 30, "person": 10},  # N = 100
    "cleaning": {"sponge": 50, "towel": 40, "person": 10},  # N = 100
}


def verdict(score, words, table=TABLE):
    m = CountsMatrix.from_dict(table)
    batch = Batch.encode(m, [words])
    s = score(m, batch)
    return verdicts(m, batch, s, Thresholds())[0], s


def test_smoothed_likelihood_by_hand():
    # C = 200, |V| = 5, p_bg(w) = (C_w + 1) / 205; mu = 0.05 * mean N = 5.
    # P(cup|drinking) = (60 + 5 * 61/205) / 105; P(cup|cleaning) = (0 + 5 * 61/205) / 105.
    _, s = verdict(evidence.scores, ["cup"])
    p_d = (60 + 5 * 61 / 205) / 105
    p_c = (5 * 61 / 205) / 105
    assert s.loglik[0, 0] == pytest.approx(math.log(p_d))
    assert s.posterior[0, 0] == pytest.approx(p_d / (p_d + p_c))


def test_coverage_gives_partial_credit_to_words_known_elsewhere():
    # W = {cup, coffee, sponge, tea}: for drinking, 2 own words, 1 known elsewhere (sponge),
    # 1 new (tea): coverage = (2 + 0.7 * 1) / 4 = 0.675.
    _, s = verdict(evidence.scores, ["cup", "coffee", "sponge", "tea"])
    assert s.jaccard[0, 0] == pytest.approx(0.675)
    assert s.jaccard[0, 1] == pytest.approx((1 + 0.7 * 2) / 4)


def test_one_hallucinated_word_loses_the_task_for_paper_but_not_for_evidence():
    words = ["cup", "coffee", "person", "cup", "towel"]  # towel: a stray word from cleaning
    p, _ = verdict(paper.scores, words)
    e, _ = verdict(evidence.scores, words)
    assert p.task is None and p.decision == "unfamiliar"  # both products are 0
    assert e.task == "drinking"
    assert e.similarity > 0.9  # (3 + 0.7) / 4 = 0.925 times a posterior near 1


def test_new_words_still_count_as_novelty():
    r, _ = verdict(evidence.scores, ["cup", "coffee", "tea", "kettle"])
    assert r.task == "drinking"
    assert r.decision == "unfamiliar"  # coverage 2/4
    r, _ = verdict(evidence.scores, ["cup", "coffee", "person", "tea"])
    assert r.decision == "similar"  # coverage 3/4


def test_only_unknown_words_and_empty_kb():
    r, _ = verdict(evidence.scores, ["tea", "kettle"])
    assert (r.task, r.decision, r.similarity) == (None, "unfamiliar", 0.0)
    m = CountsMatrix.from_dict({})
    s = evidence.scores(m, Batch.encode(m, [["cup"]]))
    assert s.similarity.shape == (1, 0)


def test_parameters_are_checked():
    with pytest.raises(InputError):
        evidence.EvidenceParams(beta=1.5)
    with pytest.raises(InputError):
        evidence.EvidenceParams(mu_share=0)


def test_posterior_is_normalised_over_many_tasks():
    rng = np.random.default_rng(3)
    table = {f"t{i}": {f"w{j}": int(rng.integers(1, 9)) for j in rng.choice(40, 10, replace=False)} for i in range(30)}
    m = CountsMatrix.from_dict(table)
    s = evidence.scores(m, Batch.encode(m, [[f"w{j}" for j in range(0, 40, 3)]]))
    assert s.posterior.sum() == pytest.approx(1.0)

"""Seed 000 Eq. 1-6 against numbers worked by hand from its Drinking table."""

import math

import numpy as np
import pytest

from capa.core.errors import InputError
from capa.kb.records import keyword_counts
from capa.novelty import paper
from capa.novelty.core import Batch, Thresholds, verdicts
from capa.novelty.matrix import CountsMatrix
from tests.conftest import CLEANING, DRINKING


def akb(**tasks):
    return CountsMatrix.from_dict({name: dict(keyword_counts(c)) for name, c in tasks.items()})


@pytest.fixture
def m():
    return akb(drinking=DRINKING, cleaning=CLEANING)


def run(m, words, **params):
    batch = Batch.encode(m, [words])
    scores = paper.scores(m, batch, paper.PaperParams(**params))
    result = verdicts(m, batch, scores, Thresholds())[0]
    col = {n: i for i, n in enumerate(m.task_names)}
    per_task = {
        name: {
            "J": scores.jaccard[0, i],
            "L": scores.loglik[0, i],
            "P": scores.posterior[0, i],
            "s": scores.similarity[0, i],
        }
        for name, i in col.items()
    }
    return result, per_task


def test_the_table_is_read_as_the_seed_gives_it(m):
    d = m.task_names.index("drinking")
    assert m.totals[d] == 7200  # 1900 + 1400 + 1200 + 800 + 600 + 600 + 300 + 200 + 100 + 100
    assert m.sizes[d] == 10
    assert m.n_words == 12  # Drinking's ten, plus sponge and person


def test_fig2_full_overlap_gives_posterior_0_7_and_a_transfer(m):
    # W = {cup}: J = 1 for both tasks (Eq. 3, |W ∩ V_i| / |W|).
    # Eq. 4: P(cup|Drinking) = 600/7200 = 1/12; P(cup|Cleaning) = 100/2800 = 1/28.
    # Eq. 5/6: P(Drinking|W) = (1/12) / (1/12 + 1/28) = 0.7 exactly.
    result, t = run(m, ["cup"])
    assert t["drinking"]["J"] == 1.0 and t["cleaning"]["J"] == 1.0
    assert t["drinking"]["L"] == pytest.approx(math.log(600 / 7200))
    assert t["drinking"]["P"] == pytest.approx(0.7)
    assert t["cleaning"]["P"] == pytest.approx(0.3)
    assert (result.task, result.decision) == ("drinking", "similar")
    assert result.similarity == pytest.approx(0.7)  # Eq. 2: s = J * P = 0.7


def test_words_only_one_task_has_make_it_known(m):
    # W = {coffee, cup}: Cleaning has no coffee, so its product is 0 (alpha = 0).
    # L_D = (1400/7200)(600/7200); P(D|W) = 1; J_D = 1; s = 1 >= 0.9.
    result, t = run(m, ["coffee", "cup"])
    assert t["drinking"]["L"] == pytest.approx(math.log(1400 / 7200 * 600 / 7200))
    assert t["cleaning"]["L"] == -math.inf
    assert t["drinking"]["P"] == 1.0 and t["cleaning"]["P"] == 0.0
    assert (result.task, result.decision, result.similarity) == ("drinking", "known", 1.0)


def test_a_new_word_lowers_j_but_not_the_product(m):
    # W = {cup, tea}: tea is in no task, so it is left out of Eq. 1 and P(D|W) stays 0.7,
    # but J_D = 1/2 and s_D = 0.35 < 0.6: unfamiliar.
    result, t = run(m, ["cup", "tea"])
    assert t["drinking"]["J"] == 0.5
    assert t["drinking"]["P"] == pytest.approx(0.7)
    assert result.similarity == pytest.approx(0.35)
    assert result.decision == "unfamiliar"
    assert result.new_words == ["tea"]


def test_classic_jaccard_divides_by_the_union(m):
    # |W ∪ V_D| = |{cup, tea} ∪ 10 Drinking words| = 11, so J_D = 1/11; Cleaning: 1/(2+3-1).
    _, t = run(m, ["cup", "tea"], jaccard="classic")
    assert t["drinking"]["J"] == pytest.approx(1 / 11)
    assert t["cleaning"]["J"] == pytest.approx(1 / 4)


def test_all_zero_likelihoods_are_unfamiliar_not_nan(m):
    # W = {coffee, person}: Drinking lacks person, Cleaning lacks coffee: both products are 0.
    result, t = run(m, ["coffee", "person"])
    assert t["drinking"]["P"] == 0.0 and t["cleaning"]["P"] == 0.0
    assert (result.task, result.decision, result.similarity) == (None, "unfamiliar", 0.0)


def test_additive_smoothing_alpha_1_by_hand(m):
    # alpha = 1, |V| = 12: P(w|T) = (c + 1) / (N + 12).
    # Drinking: coffee 1401/7212, cup 601/7212, person 1/7212.
    # Cleaning: coffee 1/2812, cup 101/2812, person 1201/2812.
    result, t = run(m, ["coffee", "cup", "person"], alpha=1.0)
    l_d = 1401 * 601 * 1 / 7212**3
    l_c = 1 * 101 * 1201 / 2812**3
    assert t["drinking"]["L"] == pytest.approx(math.log(l_d))
    assert t["drinking"]["P"] == pytest.approx(l_d / (l_d + l_c))  # = 0.29152...
    assert t["drinking"]["J"] == pytest.approx(2 / 3)
    assert t["cleaning"]["s"] == pytest.approx(2 / 3 * l_c / (l_d + l_c))  # = 0.47232...
    assert (result.task, result.decision) == ("cleaning", "unfamiliar")


def test_only_unknown_words_is_unfamiliar(m):
    result, t = run(m, ["tea", "kettle"])
    assert t["drinking"]["J"] == 0.0
    assert (result.task, result.decision) == (None, "unfamiliar")
    assert result.new_words == ["tea", "kettle"]


def test_log_space_survives_products_that_underflow():
    # 400 words at p = 1/400 each: the product is 400**-400, zero in floating point.
    words = [f"w{i}" for i in range(400)]
    m = akb(a={w: 1 for w in words}, b={w: 3 if i % 2 else 1 for i, w in enumerate(words)})
    batch = Batch.encode(m, [words])
    assert math.prod([1 / 400] * 400) == 0.0
    s = paper.scores(m, batch)
    assert np.isfinite(s.loglik).all()
    assert s.posterior.sum() == pytest.approx(1.0)
    assert s.posterior[0, 0] == pytest.approx(1.0)  # uniform counts fit a better than b


def test_thresholds_are_inclusive_at_0_9_and_0_6():
    decide = Thresholds().decide
    assert list(decide(np.array([0.9, 0.8999, 0.6, 0.5999]))) == ["known", "similar", "similar", "unfamiliar"]


def test_bad_parameters_are_input_errors():
    with pytest.raises(InputError):
        paper.PaperParams(alpha=-1)
    with pytest.raises(InputError):
        paper.PaperParams(jaccard="dice")
    with pytest.raises(InputError):
        Thresholds(known=0.5, similar=0.7)

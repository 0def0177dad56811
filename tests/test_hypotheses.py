"""Method `hypotheses`: each hypothesis's likelihood worked by hand on a two-task KB, and the
behaviour the issue asks for on an activity world."""

import json
import math

import numpy as np
import pytest

from capa.core.errors import InputError
from capa.kb.records import keyword_counts
from capa.novelty import hypotheses as H
from capa.novelty.core import Batch, Thresholds, verdicts
from capa.novelty.matrix import CountsMatrix
from capa.novelty.methods import make_method
from capa.services.build import build_from_jsonl
from capa.services.detection import ThresholdChoice, detect, resolve
from capa.synth.world import SynthConfig
from capa.synth.worlds import make_world

TABLE = {"A": {"cup": 3, "water": 1}, "B": {"cup": 1, "cloth": 3}}


def by_hand(words, params):
    """The module docstring's formulas, word by word, in plain Python."""
    counts = {w: sum(t.get(w, 0) for t in TABLE.values()) for w in ("cloth", "cup", "water")}
    grand, vocab = sum(counts.values()), len(counts)
    p_bg = {w: (c + 1) / (grand + vocab) for w, c in counts.items()}
    mu = params.mu_share * np.mean([sum(t.values()) for t in TABLE.values()])

    def p_task(t, w):
        return (TABLE[t].get(w, 0) + mu * p_bg[w]) / (sum(TABLE[t].values()) + mu)

    def loglik(t, a, b, u):
        # Relative to the background: divide each known word's probability by p_bg(w).
        out = 0.0
        for w in words:
            out += math.log((a * p_task(t, w) + b * p_bg[w]) / p_bg[w]) if w in p_bg else math.log(u)
        return out

    e, eta = params.eps, params.eta
    lams = np.linspace(params.lambda_min, params.lambda_max, 6)
    # spread: a new task's unseen share is averaged over centre +- spread (S: 3 points, U: 6)
    s = params.spread
    rhos = np.linspace(params.rho - s, params.rho + s, 3) if s else [params.rho]
    rhos_u = np.linspace(params.rho_u - s, params.rho_u + s, 6) if s else [params.rho_u]
    known = {t: loglik(t, 1 - e, e * (1 - eta), e * eta) for t in TABLE}
    similar = {
        t: math.log(
            np.mean([math.exp(loglik(t, lam, (1 - lam) * (1 - rho), (1 - lam) * rho)) for lam in lams for rho in rhos])
        )
        for t in TABLE
    }
    n_known = sum(w in p_bg for w in words)
    unfamiliar = math.log(np.mean([(1 - r) ** n_known * r ** (len(words) - n_known) for r in rhos_u]))
    # breadth: an unrelated task's known word w is drawn from p_bg(w) r(w) / Z, r(w) = (share of
    # tasks using w)^breadth, Z = sum of p_bg r: relative to p_bg, each known word adds log(r / Z).
    share = {w: sum(w in t for t in TABLE.values()) / len(TABLE) for w in p_bg}
    z = sum(p_bg[w] * share[w] ** params.breadth for w in p_bg)
    unfamiliar += sum(math.log(share[w] ** params.breadth / z) for w in words if w in p_bg)
    total = params.prior_known + params.prior_similar + params.prior_unfamiliar
    joint = {("K", t): params.prior_known / total / 2 * math.exp(known[t]) for t in TABLE}
    joint |= {("S", t): params.prior_similar / total / 2 * math.exp(similar[t]) for t in TABLE}
    joint[("U", None)] = params.prior_unfamiliar / total * math.exp(unfamiliar)
    z = sum(joint.values())
    return known, similar, unfamiliar, {h: p / z for h, p in joint.items()}


@pytest.mark.parametrize(("breadth", "spread"), [(0.0, 0.0), (1.0, 0.0), (0.0, 0.15), (1.0, 0.25)])
@pytest.mark.parametrize(
    "words", [["cup", "water"], ["cup", "water", "zzz"], ["cloth"], ["zzz", "yyy"], ["cup", "cloth", "water", "zzz"]]
)
def test_each_hypothesis_likelihood_and_the_posterior_match_the_hand_computation(words, breadth, spread):
    matrix = CountsMatrix.from_dict(TABLE)
    params = H.HypothesesParams(breadth=breadth, spread=spread)
    batch = Batch.encode(matrix, [words])
    known, similar, unfamiliar = H.likelihoods(matrix, batch, params)
    want_k, want_s, want_u, post = by_hand(words, params)
    for i, t in enumerate(matrix.task_names):
        assert known[0, i] == pytest.approx(want_k[t], rel=1e-9)
        assert similar[0, i] == pytest.approx(want_s[t], rel=1e-9)
    assert unfamiliar[0] == pytest.approx(want_u)
    got = H.posterior(matrix, batch, params)
    for i, t in enumerate(matrix.task_names):
        assert got.known[0, i] == pytest.approx(post[("K", t)])
        assert got.similar[0, i] == pytest.approx(post[("S", t)])
    assert got.unfamiliar[0] == pytest.approx(post[("U", None)])
    scores = H.scores(matrix, batch, params)
    best = max(TABLE, key=lambda t: post[("K", t)] + post[("S", t)])
    # s: each outcome over the best task and the tasks the frame is strong evidence for (a
    # Bayes factor of 20 or more against U), capped where the derived outcome outweighs.
    strong = math.log(params.evidence_odds)
    p_known = sum(post[("K", t)] for t in TABLE if t == best or want_k[t] - want_u >= strong)
    p_derived = sum(post[("S", t)] for t in TABLE if t == best or want_s[t] - want_u >= strong)
    s = p_known + params.similar_at * p_derived
    if p_derived > p_known or post[("S", best)] > post[("K", best)]:
        s = min(s, params.similar_at)
    assert scores.decision[0] == pytest.approx(s)
    assert scores.outcome_known[0] == pytest.approx(p_known)


def test_a_frame_surely_of_one_of_two_near_identical_tasks_is_known():
    """Two tasks that share every word but one: a frame without that word is evidence for
    both against U (Bayes factors far above 20), so P(known) is their sum, and it is known;
    the best task's own share (about half) would have called it new."""
    matrix = CountsMatrix.from_dict(
        {
            "stairs up": {"stairs": 40, "railing": 30, "step": 30, "landing": 20, "climb": 20, "up": 30},
            "stairs down": {"stairs": 40, "railing": 30, "step": 30, "landing": 20, "climb": 20, "down": 30},
            "cleaning": {"cloth": 40, "wipe": 30, "rag": 30, "table": 30},
        }
    )
    params = H.HypothesesParams()
    batch = Batch.encode(
        matrix, [["stairs", "railing", "step", "landing", "climb"], ["stairs", "up", "railing", "step", "landing"]]
    )
    got = H.scores(matrix, batch, params)
    known, similar, unrelated = H.likelihoods(matrix, batch, params)
    stairs = [matrix.task_names.index("stairs up"), matrix.task_names.index("stairs down")]
    assert (known[0, stairs] - unrelated[0] > np.log(20)).all()
    assert got.posterior[0, stairs].max() < 0.6  # split between the two
    assert got.outcome_known[0] == pytest.approx(got.posterior[0, stairs].sum(), rel=1e-9)
    assert got.decision[0] > H.DEFAULT_THRESHOLDS[0] > got.posterior[0].max() + params.similar_at * got.derived[0].max()
    assert got.decision[1] > H.DEFAULT_THRESHOLDS[0]  # and with the word that tells them apart


def test_unseen_words_move_belief_from_known_to_derived_to_unrelated():
    matrix = CountsMatrix.from_dict(
        {
            "A": {"cup": 30, "water": 10, "sip": 10},
            "B": {"cloth": 30, "wipe": 10, "rag": 10},
            "C": {"box": 30, "lift": 10, "arm": 10},
        }
    )
    rows = [
        ["cup", "water", "sip"],
        ["cup", "water", "sip", "new1", "new2"],
        ["new1", "new2", "new3", "new4"],
        ["cup", "cloth", "box", "arm", "wipe", "sip"],
    ]  # the last: known words, drawn from every task
    post = H.posterior(matrix, Batch.encode(matrix, rows), H.HypothesesParams())
    winners = [int(np.argmax([k.sum(), s.sum(), u])) for k, s, u in zip(post.known, post.similar, post.unfamiliar)]
    assert winners == [0, 1, 2, 2]


def test_a_word_every_task_has_equally_does_not_pick_a_task():
    table = {"A": {"person": 5, "cup": 5}, "B": {"person": 5, "cloth": 5}}
    matrix = CountsMatrix.from_dict(table)
    post = H.posterior(matrix, Batch.encode(matrix, [["person"]]), H.HypothesesParams())
    assert post.known[0, 0] == pytest.approx(post.known[0, 1])


def test_bad_shares_are_one_clear_error():
    for bad in (
        {"eps": 0.0},
        {"rho": 1.0},
        {"lambda_min": 0.9, "lambda_max": 0.5},
        {"prior_known": 0.0},
        {"change_odds": 0.5},
        {"mu_share": -1.0},
        {"eps": float("nan")},
        {"spread": 0.5},
        {"spread": -0.1},
    ):
        with pytest.raises(InputError):
            H.HypothesesParams(**bad)


@pytest.fixture(scope="module")
def activity(tmp_path_factory):
    from capa.kb.base import KnowledgeBase

    world = make_world(SynthConfig(world="activity", seed=7, train_per_task=60, stream_size=300))
    path = tmp_path_factory.mktemp("activity") / "train.jsonl"
    path.write_text("".join(json.dumps(x) + "\n" for x in world.lines("train")))
    kb = KnowledgeBase("sqlite://")
    build_from_jsonl(kb, [path])
    yield world, kb
    kb.close()


def _one(kb, words):
    method = make_method("hypotheses")
    found = detect(kb, method, [list(keyword_counts(words))], resolve(kb, method, None, None)[1])
    return found.results[0]


def test_confidence_grows_with_informative_words(activity):
    _, kb = activity
    s = [_one(kb, words).similarity for words in (["sip"], ["sip", "mouth"], ["sip", "mouth", "drink", "lip"])]
    assert s[0] < s[1] < s[2]
    assert _one(kb, ["sip", "mouth", "drink", "lip"]).decision == "known"


def test_one_word_or_scene_words_or_words_of_every_task_are_not_known(activity):
    _, kb = activity
    assert _one(kb, ["cup"]).decision != "known"  # one word is not certainty
    assert _one(kb, ["person"]).decision == "unfamiliar"
    assert _one(kb, ["person", "room"]).decision == "unfamiliar"
    assert _one(kb, ["cup", "box", "stairs", "sofa", "cloth", "arm", "walk"]).decision != "known"


def test_near_duplicate_tasks_are_told_apart_by_their_one_word(activity):
    _, kb = activity
    assert _one(kb, ["stairs", "up", "railing", "person"]).task == "stairs up"
    assert _one(kb, ["stairs", "down", "railing", "person"]).task == "stairs down"
    assert _one(kb, ["can", "open", "soda", "hand"]).task == "opening cans"
    assert _one(kb, ["can", "close", "soda", "hand"]).task == "closing cans"


def test_on_a_held_out_stream_every_class_is_mostly_right(activity):
    from capa.novelty.evaluate import accuracy, truth_of

    world, kb = activity
    lines = list(world.lines("stream", 5))
    method = make_method("hypotheses")
    found = detect(kb, method, [list(keyword_counts(x["keywords"])) for x in lines], resolve(kb, method, None, None)[1])
    acc = accuracy(found.results, [truth_of(x, {t.name for t in world.known}) for x in lines])
    assert acc["decision_accuracy"] > 0.9
    assert min(acc["recall"].values()) > 0.8
    seed_paper = detect(
        kb,
        make_method("paper"),
        [list(keyword_counts(x["keywords"])) for x in lines],
        ThresholdChoice(Thresholds(), "default"),
    )
    assert (
        accuracy(seed_paper.results, [truth_of(x, {t.name for t in world.known}) for x in lines])["decision_accuracy"]
        < acc["decision_accuracy"]
    )
    assert verdicts(found.matrix, found.batch, found.scores, Thresholds(1.0, 1.0))[0].decision != "known"


def test_default_thresholds_are_the_fitted_ones_and_say_so(kb):
    method = make_method("hypotheses")
    choice = resolve(kb, method, None, None)[1]
    assert (choice.thresholds.known, choice.thresholds.similar) == H.DEFAULT_THRESHOLDS
    assert choice.source == "fitted on held-out worlds"
    assert resolve(kb, make_method("paper"), None, None)[1].thresholds == Thresholds(0.9, 0.6)

import numpy as np
import pytest

from capa.novelty.core import Result
from capa.novelty.evaluate import Truth, accuracy, calibrate, truth_of


def test_grid_search_finds_the_separating_thresholds():
    best = np.array([0.99, 0.95, 0.80, 0.75, 0.50, 0.45, 0.10, 0.0])
    truth = ["known", "known", "known", "similar", "similar", "similar", "unfamiliar", "unfamiliar"]
    th, acc = calibrate(best, truth)
    assert acc == 1.0
    assert 0.75 < th.known <= 0.80
    assert 0.10 < th.similar <= 0.45


def test_ties_prefer_the_seed_thresholds():
    best = np.array([1.0, 0.0])
    th, acc = calibrate(best, ["known", "unfamiliar"])
    assert acc == 1.0
    assert (th.known, th.similar) == (0.9, 0.6)


def test_accuracy_counts_decisions_and_best_tasks():
    def r(task, decision):
        return Result([], [], task, 0 if task else None, 0.5, decision)

    results = [r("a", "known"), r("a", "similar"), r(None, "unfamiliar"), r("b", "known")]
    truths = [Truth("known", "a"), Truth("similar", "b"), Truth("unfamiliar", None), None]
    acc = accuracy(results, truths)
    assert acc["labelled"] == 3
    assert acc["decision_accuracy"] == pytest.approx(1.0)
    assert acc["task_accuracy"] == pytest.approx(0.5)
    assert acc["confusion"] == {"known->known": 1, "similar->similar": 1, "unfamiliar->unfamiliar": 1}


def test_truth_from_synth_lines_and_plain_labels():
    known = {"drinking"}
    assert truth_of({"kind": "similar", "task": "x variant", "similar_to": "drinking"}, known) == Truth(
        "similar", "drinking"
    )
    assert truth_of({"kind": "unfamiliar", "task": "u"}, known) == Truth("unfamiliar", None)
    assert truth_of({"task": "drinking"}, known) == Truth("known", "drinking")
    assert truth_of({"task": "other"}, known) is None

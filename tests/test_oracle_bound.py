"""benchmarks/oracle_bound.py's classifier, worked by hand."""

import argparse
import math
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))

from oracle_bound import NaiveBayes, seeds_of  # noqa: E402

FRAMES = [
    {"task": "a", "keywords": ["x", "y"]},
    {"task": "a", "keywords": ["x"]},
    {"task": "a", "keywords": ["x", "x"]},
    {"task": "b", "keywords": ["z"]},
]


def test_the_smoothed_presence_probabilities_and_prior():
    nb = NaiveBayes(FRAMES)
    assert nb.tasks == ["a", "b"]
    x, y, z = (nb.index[w] for w in "xyz")
    # a: x in 3 of 3 frames (a repeated word counts once), y in 1, z in 0; add-half smoothing.
    assert math.exp(nb.log_on[0, x]) == pytest.approx((3 + 0.5) / (3 + 1))
    assert math.exp(nb.log_on[0, y]) == pytest.approx((1 + 0.5) / (3 + 1))
    assert math.exp(nb.log_on[0, z]) == pytest.approx(0.5 / 4)
    assert math.exp(nb.log_on[1, z]) == pytest.approx(1.5 / 2)
    # The prior is the tasks' share of the frames; the base adds every word's absence.
    off_a = math.log(1 - 3.5 / 4) + math.log(1 - 1.5 / 4) + math.log(1 - 0.5 / 4)
    assert nb.base[0] == pytest.approx(math.log(3 / 4) + off_a)


def test_decides_by_presence_and_absence():
    nb = NaiveBayes(FRAMES)
    assert nb.task(["x"]) == "a"
    assert nb.task(["z"]) == "b"
    # An empty frame: a lacks x in only 1 of 8 (smoothed), b lacks it in 3 of 4, but a's prior
    # is three times b's: a's score log(3/4) + log(1/8) + log(5/8) + log(7/8) = -2.97 against
    # b's log(1/4) + log(3/4) + log(3/4) + log(1/4) = -3.35.
    assert nb.task([]) == "a"
    # Words nobody has seen are left out, not an error.
    assert nb.task(["z", "never-seen"]) == "b"


def test_seed_lists():
    assert seeds_of("0-2,5") == [0, 1, 2, 5]
    assert seeds_of("24") == [24]
    for bad in ("", "a", "5-2", "-1", "1-"):
        with pytest.raises(argparse.ArgumentTypeError):
            seeds_of(bad)

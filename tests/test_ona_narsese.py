"""What ONA is told: the three state encodings and the feedback against observations worked by
hand, the settings' checks, and the bytes of one step's single exchange."""

from __future__ import annotations

import re

import numpy as np
import pytest

from capa.core.errors import InputError
from capa.rl.learners import make_config, make_learner
from capa.rl.learners.ona import ONAConfig, narsese_text
from capa.rl.learners.ona_narsese import EDGES, FINE_EDGES, bucket, encode, feedback


def obs(theta: float, omega: float, x: float = 0.0, v: float = 0.0, phase: float | None = None) -> np.ndarray:
    values = [x, v, theta, omega] + ([] if phase is None else [phase])
    return np.array(values, np.float32)


def test_the_seeds_four_buckets():
    assert [bucket(v, (-0.02, 0.0, 0.02)) for v in (-0.1, -0.02, -0.01, 0.0, 0.02, 0.03)] == [0, 1, 1, 2, 2, 3]
    assert encode(obs(0.0, 0.02, x=0.5, v=-0.1)) == "<((x3 * v1) * (t2 * w3)) --> state>. :|:"
    assert encode(obs(0.0, 0.0, phase=1.0)) == "<(((x2 * v2) * (t2 * w2)) * p1) --> state>. :|:"
    assert encode(obs(0.0, 0.02, x=0.5, v=-0.1), "tw") == "<(t2 * w3) --> state>. :|:"
    assert encode(obs(0.0, 0.02, x=0.5, v=-0.1), "vtw") == "<((v1 * t2) * w3) --> state>. :|:"
    assert encode(obs(0.0, 0.02, x=0.5, v=-0.1), "t") == "<t2 --> state>. :|:"


@pytest.mark.parametrize(
    "theta, omega, line",
    [
        # theta edges -0.06 -0.02 -0.005 0 0.005 0.02 0.06; omega edges -0.5 -0.15 0 0.15 0.5
        (0.01, -0.2, "<(t5 * w1) --> state>. :|:"),  # 0.005 < 0.01 <= 0.02; -0.5 <= -0.2 < -0.15
        (0.0, 0.0, "<(t4 * w3) --> state>. :|:"),  # zero opens the first bucket above it, as the seed's
        (-0.004, 0.5, "<(t3 * w4) --> state>. :|:"),  # 0.5 is an edge: it belongs to the bucket on its zero side
        (-0.3, 2.0, "<(t0 * w5) --> state>. :|:"),  # beyond the outer edges
        (0.3, -2.0, "<(t7 * w0) --> state>. :|:"),
        (0.03, 0.3, "<(t6 * w4) --> state>. :|:"),
    ],
)
def test_the_finer_grid(theta, omega, line):
    assert encode(obs(theta, omega), encoding="fine") == line


def test_an_edge_belongs_to_the_bucket_on_its_zero_side():
    t, w = FINE_EDGES["t"], FINE_EDGES["w"]
    assert [bucket(v, t) for v in (-0.06, -0.02, -0.005, 0.0, 0.005, 0.02, 0.06)] == [1, 2, 3, 4, 4, 5, 6]
    assert [bucket(v, w) for v in (-0.5, -0.15, 0.0, 0.15, 0.5)] == [1, 2, 3, 3, 4]


def _seeds_intervals(value: float, edges: tuple[float, float, float]) -> int:
    """The seed's four ONA buckets as its text writes them: [-, e0[, [e0, e1[, [e1, e2], ]e2, -]."""
    lo, mid, hi = edges
    return 0 if value < lo else 1 if value < mid else 2 if value <= hi else 3


def test_bucketing_on_the_seeds_edges_is_the_seeds_intervals():
    values = np.concatenate([np.linspace(-0.05, 0.05, 101), [-0.02, 0.0, 0.02, -0.01, 0.01]])
    for k in "xvtw":
        assert [bucket(float(v), EDGES[k]) for v in values] == [_seeds_intervals(float(v), EDGES[k]) for v in values]
    assert len(FINE_EDGES["t"]) + 1 == 8 and len(FINE_EDGES["w"]) + 1 == 6


@pytest.mark.parametrize(
    "theta, omega, line",
    [
        (0.05, 0.3, "<(right * falling) --> pole>. :|:"),  # leaning right, moving right
        (0.05, -0.3, "<(right * rising) --> pole>. :|:"),  # leaning right, coming back
        (-0.05, -0.1, "<(left * falling) --> pole>. :|:"),
        (-0.05, 0.1, "<(left * rising) --> pole>. :|:"),
        (-0.05, 0.0, "<(left * falling) --> pole>. :|:"),  # still: gravity pulls it further over
        (0.05, 0.0, "<(right * falling) --> pole>. :|:"),
    ],
)
def test_the_relational_encoding(theta, omega, line):
    assert encode(obs(theta, omega, x=2.0, v=1.0), encoding="relational") == line  # the cart does not count


@pytest.mark.parametrize(
    "theta, omega, line",
    [
        (0.02, 0.3, "<((right * near) * falling) --> pole>. :|:"),  # the band the feedback rewards, inclusive
        (0.03, -0.3, "<((right * far) * rising) --> pole>. :|:"),
        (-0.01, 0.1, "<((left * near) * rising) --> pole>. :|:"),
        (-0.2, -0.1, "<((left * far) * falling) --> pole>. :|:"),
    ],
)
def test_the_banded_relational_encoding(theta, omega, line):
    assert encode(obs(theta, omega), encoding="banded") == line


def test_the_phase_signal_joins_every_encoding():
    assert encode(obs(-0.05, 0.1, phase=1.0), encoding="relational") == "<((left * rising) * p1) --> pole>. :|:"
    assert encode(obs(0.01, -0.2, phase=0.0), encoding="fine") == "<((t5 * w1) * p0) --> state>. :|:"


@pytest.mark.parametrize(
    "theta, terminated, kind, line",
    [
        (0.02, False, "balance", "good. :|:"),  # the centre buckets end at 0.02 rad, inclusive
        (-0.019, False, "balance", "good. :|:"),
        (0.03, False, "balance", "good. :|: %0%"),  # up, but not balanced
        (0.0, True, "balance", "good. :|: %0%"),  # the cart left the track
        (0.03, False, "alive", "good. :|:"),
        (0.2, True, "alive", "good. :|: %0%"),
    ],
)
def test_the_feedback(theta, terminated, kind, line):
    assert feedback(obs(theta, 0.0), terminated, kind) == line


@pytest.mark.parametrize(
    "setting, fragment",
    [
        ("feedback=reward", "choose from balance, alive"),
        ("state=xyz", "subset of the letters"),
        ("state=tt", "subset of the letters"),
        ("babbling=2", "babbling in [0, 1]"),
        ("encoding=grid", "choose from buckets, fine, relational, banded"),
        ("decision_threshold=1", "in [0, 1["),
    ],
)
def test_bad_settings(setting, fragment):
    key, value = setting.split("=")
    with pytest.raises(InputError, match=re.escape(fragment)):
        make_config("ona", {key: value})


def test_a_step_is_one_exchange_carrying_the_last_feedback_and_the_next_state(fake_ona, tmp_path):
    """ONA gets the lines it got from two exchanges a step (feedback, its cycles, state, goal,
    their cycles), in one write and one read."""
    learner = make_learner(
        "ona", ONAConfig(binary=fake_ona, cycles=5, feedback_cycles=3, encoding="relational"), 1, 4, 3, seed=0
    )
    nar = learner.nars[0]
    with open(tmp_path / "sent", "wb") as sent:
        nar.transcript = sent
        try:
            no = np.zeros(1, bool)
            first = obs(0.05, 0.3)[None]
            actions = learner.act(first)
            learner.observe(first, actions, np.ones(1), obs(0.01, -0.1)[None], no, no)
            written_after_observe = sent.tell()
            learner.act(obs(0.01, -0.1)[None])
        finally:
            learner.close()
    text = (tmp_path / "sent").read_text()
    assert text == (
        "<(right * falling) --> pole>. :|:\ngood! :|:\n5\n"
        "good. :|:\n3\n<(right * rising) --> pole>. :|:\ngood! :|:\n5\n"
    )
    assert written_after_observe == len("<(right * falling) --> pole>. :|:\ngood! :|:\n5\n")  # observe waits


def _steps(learner, n: int, transcript) -> None:
    learner.nars[0].transcript = transcript
    transcript.write(narsese_text(learner.nars[0].setup))
    rng = np.random.default_rng(0)
    no = np.zeros(1, bool)
    state = obs(0.01, -0.1)[None]
    for _ in range(n):
        actions = learner.act(state)
        nxt = obs(*rng.normal(0, 0.05, 2))[None]
        learner.observe(state, actions, np.ones(1), nxt, no, no)
        state = nxt


def test_a_gap_moves_onas_clock_past_the_step_with_no_cycles(fake_ona, tmp_path):
    """ONA's clock starts at 1. setup: 5 cycles -> 6; state, goal, 5 cycles, the operation the
    fake executes for the goal -> 14; feedback, 3 cycles -> 18, then the clock skips 10 -> 28;
    state, goal, 5 cycles, an operation -> 36."""
    learner = make_learner("ona", ONAConfig(binary=fake_ona, feedback_cycles=3, gap=10), 1, 4, 3, seed=0)
    with open(tmp_path / "sent", "wb") as sent:
        try:
            _steps(learner, 1, sent)
            assert learner.nars[0].time == 14
            learner.act(obs(0.0, 0.0)[None])
            assert learner.nars[0].time == 36
        finally:
            learner.close()
    assert "good. :|:\n3\n*currenttime=28\n<(t2 * w2)" in (tmp_path / "sent").read_text()


@pytest.mark.skipif(not __import__("os").environ.get("CAPA_ONA_BIN"), reason="CAPA_ONA_BIN is not set (no real ONA)")
@pytest.mark.parametrize("gap", [0, 7])
def test_capas_count_of_onas_clock_is_onas_own(tmp_path, gap):
    """The real NAR, fed what capa sent and `*stats`, reports the time capa counted."""
    import os
    import subprocess

    binary = os.environ["CAPA_ONA_BIN"]
    learner = make_learner("ona", ONAConfig(binary=binary, gap=gap), 1, 4, 3, seed=0)
    with open(tmp_path / "sent", "wb") as sent:
        try:
            _steps(learner, 30, sent)
            counted = learner.nars[0].time
        finally:
            learner.close()
    text = (tmp_path / "sent").read_text() + "*stats\n"
    out = subprocess.run([binary, "shell"], input=text, capture_output=True, text=True, timeout=120).stdout
    assert f"currentTime:\t\t\t{counted}\n" in out

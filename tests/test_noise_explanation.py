"""Noise as an explanation (issue 26, part 2): readings that got noisier are told from a
change of the dynamics; the detector widens for them and says when they are quiet again."""

import numpy as np

from capa.rl.agent import noise
from capa.rl.agent.detector import DetectorConfig, ErrorDetector


def _probe_errors(kind: str, n: int = 40, d: int = 4, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    if kind == "noise":  # e_t = n_t+1 - n_t: measurement noise through a near-identity model
        readings = rng.normal(0.0, 1.0, (n + 1, d))
        return 1e3 * (readings[1:] - readings[:-1])
    t = np.arange(n)[:, None]  # a dynamics change: errors that follow the (slowly moving) state
    return 1e3 * np.sin(0.1 * t + np.arange(d)) + rng.normal(0.0, 1.0, (n, d))


def test_measurement_noise_alternates_and_a_dynamics_change_persists():
    follows = np.ones(40, dtype=bool)
    follows[0] = False
    assert (noise.autocorrelation(_probe_errors("noise"), follows) < 0.0).all()  # about -1/2
    assert (noise.autocorrelation(_probe_errors("dynamics"), follows) > 0.9).all()
    assert (noise.autocorrelation(_probe_errors("noise"), np.zeros(40, dtype=bool)) == 1.0).all()  # too few pairs


def test_noise_rises_where_the_errors_are_large_and_do_not_persist():
    follows = np.ones(40, dtype=bool)
    follows[0] = False
    z = _probe_errors("noise")
    np.testing.assert_allclose(noise.rise(z, follows), (z**2).mean(axis=0))  # the probe's own mean square
    right = np.random.default_rng(1).normal(0.0, 1.0, (40, 4))  # errors a right model leaves
    assert (noise.rise(right, follows) == 1.0).all()
    assert (noise.rise(_probe_errors("dynamics"), follows) == 1.0).all()  # large, but they persist
    mixed = np.concatenate([z[:, :2], _probe_errors("dynamics")[:, 2:]], axis=1)
    assert (noise.rise(mixed, follows)[:2] > 1.0).all() and (noise.rise(mixed, follows)[2:] == 1.0).all()


def test_the_detector_widens_for_noise_and_says_when_it_is_gone():
    detector = ErrorDetector(DetectorConfig(window=5, calibration=50, margin=3.0), 1, 2)
    rng = np.random.default_rng(0)
    for _ in range(50):
        detector.update(rng.normal(0.0, 0.01, (1, 2)))
    quiet = detector.variance[0].copy()
    detector.raise_noise(0, np.array([1e4, 1.0]))
    np.testing.assert_allclose(detector.variance[0], quiet * [1e4, 1.0])
    for _ in range(20):  # still noisy: no alarm under the wide variance, not gone either
        assert not detector.update(rng.normal(0.0, [1.0, 0.01], (1, 2)))[0]
        assert not detector.fell[0]
    gone = []
    for _ in range(20):
        detector.update(rng.normal(0.0, 0.01, (1, 2)))
        gone.append(bool(detector.fell[0]))
    assert any(gone) and not gone[0]  # two quiet windows, then it says so
    detector.lower_noise(0)
    np.testing.assert_allclose(detector.variance[0], quiet)


def test_the_capa_learner_says_noise_rose_and_fell_and_changes_nothing_else():
    """Sensor noise appears mid-run and goes again: the learner explains it as noise on its
    readings (no map, no delay, no new context) and sees it go (issue 26: every trial had
    started a new context carrying a map that had not explained the probe)."""
    from capa.rl.envs import CartPoleABAVector
    from capa.rl.learners import make_config, make_learner
    from capa.rl.learners.base import step

    config = make_config("capa", {"warmup": "600", "calibration": "600", "learning_starts": "100"})
    learner = make_learner("capa", config, 2, 4, 2, seed=0)
    env = CartPoleABAVector(2, obs_noise=0.05)
    env.set_noisy(False)
    obs, _ = env.reset(seed=[3, 4])
    for k in range(2900):
        if k in (1800, 2800):
            env.set_noisy(k == 1800)
        obs, _, _, _, done = step(learner, env, obs)
        learner.end_epoch(done)
    for trial in (0, 1):
        mine = [e for e in learner.events if e["trial"] == trial and e["event"] not in ("alarm", "false alarm")]
        # (what a 600-step model does after 1 000 noisy steps of a changed policy is not the question)
        assert [(e["event"], e.get("noise")) for e in mine[:2]] == [("noise", "rose"), ("noise", "fell")], mine
        rose, fell = mine[:2]
        assert 1800 < rose["step"] <= 1800 + 40 and 2800 < fell["step"] <= 2800 + 40
        assert rose["sensors"] == "identity" and rose["delay"] == 0 and rose["perm"] == [0, 1]
        assert rose["context"] == 0 and min(rose["rise"]) > 4.0  # the same context, noisier readings

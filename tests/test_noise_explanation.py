"""Noise as an explanation (issue 26, part 2): readings that got noisier are told from a
change of the dynamics; the detector widens for them and says when they are quiet again."""

import numpy as np

from capa.rl.agent import noise
from capa.rl.agent.detector import DetectorConfig, ErrorDetector


def _probes(change: str, obs_noise: float = 0.0, envs: int = 16, steps: int = 2000, probe: int = 20, seed: int = 0):
    """A hand-written balancing controller (bang-bang, as a learnt cart-pole policy is) runs
    `steps` in the unchanged world; a quadratic forward model learns there and its error
    variances are measured; then `probe` transitions after `change` (and noise) begin. Yields
    per env what `noise.rise` weighs."""
    from capa.rl.agent.forward import ForwardModel, jacobians, predict_rows
    from capa.rl.envs import CartPoleABAVector

    rng = np.random.default_rng(seed)

    def act(obs):
        x, v, theta, omega = obs.T
        push = (theta + 0.4 * omega + 0.02 * x + 0.08 * v > 0).astype(np.int64)
        return np.where(rng.random(len(obs)) < 0.05, 1 - push, push)

    def run(env, obs, n):
        out = []
        for _ in range(n):
            a = act(obs)
            nxt, _, term, trunc, _ = env.step(a)
            out.append((obs, a, nxt, term | trunc))
            obs = nxt
        return out, obs

    env = CartPoleABAVector(envs, change=change, obs_noise=obs_noise)
    env.set_noisy(False)
    obs, _ = env.reset(seed=list(range(seed, seed + envs)))
    model = ForwardModel(envs, 4, 2)
    clean, obs = run(env, obs, steps)
    for o, a, nxt, done in clean:
        model.add(o, a, nxt, ~done)
    model.refit()
    squares = [np.where(done[:, None], np.nan, (nxt - model.predict(o, a)) ** 2) for o, a, nxt, done in clean[-500:]]
    variance = np.nanmean(np.stack(squares), axis=0)
    env.set_noisy(obs_noise > 0)
    env.set_changed(True, obs)
    after, _ = run(env, obs, probe)
    for t in range(envs):
        rows = [(o[t], a[t], nxt[t]) for o, a, nxt, done in after if not done[t]]
        o, nxt = (np.array([r[k] for r in rows], dtype=np.float64) for k in (0, 2))
        a = np.array([r[1] for r in rows], dtype=np.int64)
        follows = np.zeros(len(o), dtype=bool)
        follows[1:] = (o[1:] == nxt[:-1]).all(axis=1)
        weights = model.weights[t][a]
        yield {
            "errors": nxt - predict_rows(o, weights),
            "variance": variance[t],
            "jacobians": jacobians(o, weights),
            "labels": a,
            "follows": follows,
        }


def _explained(change: str, obs_noise: float = 0.0, **kw) -> int:
    return sum(bool((noise.rise(**p) > 1.0).any()) for p in _probes(change, obs_noise, **kw))


def test_noise_on_the_readings_explains_a_probe_and_changes_of_the_dynamics_do_not():
    """Noise appearing (0.01 to 0.1 on every reading) explains nearly every probe; a weaker
    push on one side, Coulomb friction, a heavier pole, a weaker push, tripled gravity, a
    rescaled reading do not - though under a bang-bang policy their errors alternate just as
    noise's do (issue 26: friction=0.47 and force_left=0.21 were both read as noise)."""
    for level in (0.01, 0.05, 0.1):
        assert _explained("push=1", level) >= 13, level  # of 16 (16 at this seed; white noise fails by chance)
    for change in (
        "force_left=0.2",
        "friction=0.47",
        "friction=0.1",
        "masspole=3",
        "push=0.97",
        "gravity=3",
        "scale=1:1.5",
        "force_left=0.2+bias=1:-0.11",
    ):
        assert _explained(change) == 0, change


def test_a_probe_too_short_cannot_tell_and_noise_names_the_readings_that_rose():
    probe = next(_probes("push=1", 0.05, envs=1, probe=12))
    assert not noise.telling(probe["follows"])  # 11 pairs: a short probe goes on
    assert (noise.rise(**probe) == 1.0).all()
    probe = next(_probes("push=1", 0.05, envs=2, probe=30))
    assert noise.telling(probe["follows"])
    m = (probe["errors"] ** 2 / probe["variance"]).mean(axis=0)
    np.testing.assert_allclose(noise.rise(**probe), m)  # each reading's own mean square, all risen
    quiet = dict(probe, errors=probe["errors"] * np.sqrt(probe["variance"] / m))  # as the model's own errors
    assert (noise.rise(**quiet) == 1.0).all()


def test_the_explaining_noise_of_alternating_errors_is_not_white():
    """Errors alternating with the actions, as a weaker push gives under bang-bang control,
    are explained only by a noise that alternates too."""
    follows = np.ones(20, dtype=bool)
    follows[0] = False
    errors = np.tile([[1.0], [-1.0]], (10, 1))
    explaining = noise.explaining_noise(errors, np.ones((20, 1, 1)), follows)
    assert noise.whiteness(explaining)[0] < -noise.WHITE
    white = np.random.default_rng(0).normal(size=(21, 1))
    assert (
        abs(noise.whiteness(noise.explaining_noise(white[1:] - white[:-1], np.ones((20, 1, 1)), follows))[0])
        < noise.WHITE
    )
    np.testing.assert_allclose(noise.by_action(errors, np.tile([0, 1], 10)), [1.0])  # the action explains all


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


def _capa_beside_noise(steps: int, switch):
    """Two capa trials on the cart-pole whose readings may carry noise 0.05 (off at first);
    `switch(k, learner, env)` before each step k. The learner and its config."""
    from capa.rl.envs import CartPoleABAVector
    from capa.rl.learners import make_config, make_learner
    from capa.rl.learners.base import step

    config = make_config("capa", {"warmup": "600", "calibration": "600", "learning_starts": "100"})
    learner = make_learner("capa", config, 2, 4, 2, seed=0)
    env = CartPoleABAVector(2, obs_noise=0.05)
    env.set_noisy(False)
    obs, _ = env.reset(seed=[3, 4])
    for k in range(steps):
        switch(k, learner, env)
        obs, _, _, _, done = step(learner, env, obs)
        learner.end_epoch(done)
    return learner, config


def test_the_capa_learner_says_noise_rose_and_fell_and_changes_nothing_else():
    """Sensor noise appears mid-run and goes again: the learner explains it as noise on its
    readings (no map, no delay, no new context) and sees it go (issue 26: every trial had
    started a new context carrying a map that had not explained the probe)."""

    def switch(k, learner, env):
        if k in (1800, 2800):
            env.set_noisy(k == 1800)

    held = []

    def switch_and_look(k, learner, env):
        switch(k, learner, env)
        if k == 2300:  # noisy: the context from before the noise is kept
            held.extend(learner.before_noise)

    learner, _ = _capa_beside_noise(2900, switch_and_look)
    assert all(ctx is not None for ctx in held) and learner.before_noise == [None, None]
    for trial in (0, 1):
        # (the planner acting under the noise decides nothing: `plan` events are left out)
        undecided = ("alarm", "false alarm", "plan")
        mine = [e for e in learner.events if e["trial"] == trial and e["event"] not in undecided]
        # (what a 600-step model does after 1 000 noisy steps of a changed policy is not the question)
        assert [(e["event"], e.get("noise")) for e in mine[:2]] == [("noise", "rose"), ("noise", "fell")], mine
        rose, fell = mine[:2]
        assert 1800 < rose["step"] <= 1800 + 40 and 2800 < fell["step"] <= 2800 + 40
        assert rose["sensors"] == "identity" and rose["delay"] == 0 and rose["perm"] == [0, 1]
        assert rose["context"] == 0 and min(rose["rise"]) > 4.0  # the same context, noisier readings


def test_the_noisy_transitions_the_alarm_came_on_are_unlearned():
    """Noise rises: the forward model forgets the transitions it learned in the detector's last
    window before the alarm, so its statistics are again ones it had before the noise (draw
    6607: one noisy transition learned moved the cart position's prediction 25-fold its quiet
    error, the quiet world after the noise then looked changed, and a bias fitted on the cart
    position was adopted; A2 took 259 epochs, DDQN 224)."""
    stats: dict[int, np.ndarray] = {}  # the model's statistics before step k

    def switch(k, learner, env):
        if k == 1800:  # step 1800 is the first noisy one
            env.set_noisy(True)
        stats[k] = learner.model.xtx.copy()

    learner, _ = _capa_beside_noise(1900, switch)
    for trial in (0, 1):
        rose = next(e for e in learner.events if e["trial"] == trial and e["event"] == "noise")
        assert rose["noise"] == "rose" and rose["step"] > 1800
        now = learner.model.xtx[trial]
        # (unlearned by subtraction: equal to rounding, not bit for bit)
        gap = {k: np.abs(xtx[trial] - now).max() / np.abs(now).max() for k, xtx in stats.items() if k <= 1801}
        closest = min(gap, key=gap.__getitem__)
        assert gap[closest] < 1e-12 and closest <= 1800  # as before the first noisy step
        assert gap[1801] > 1e-9  # which moved them
        assert np.array_equal(learner.library[trial][rose["context"]].xtx, now)


def test_a_short_probe_that_cannot_tell_noise_goes_on_to_full_length():
    """After a false alarm the next probe is 10 transitions, too few to tell noise from a
    change: it goes on to the full 20 before deciding, and then says noise."""
    from capa.rl.agent.decisions import MIN_PROBE

    def switch(k, learner, env):
        if k == 1800:
            learner.probe_len[:] = MIN_PROBE  # as after a false alarm
            env.set_noisy(True)

    learner, config = _capa_beside_noise(1900, switch)
    for trial in (0, 1):
        mine = [e for e in learner.events if e["trial"] == trial and e["step"] > 1800]
        alarm = next(e for e in mine if e["event"] == "alarm")
        rose = next(e for e in mine if e["event"] != "alarm")
        assert rose["event"] == "noise" and rose["noise"] == "rose", mine
        assert rose["step"] - alarm["step"] >= config.probe - 1  # the full probe, not MIN_PROBE


def test_when_noise_falls_a_policy_that_coped_before_it_is_put_back():
    """A policy that coped before the noise and went on learning from noisy readings (it stopped
    coping) is replaced by the one from before the noise once it falls; one that copes now is
    kept (draw 5281: noise-trained policies took 256 and 234 epochs to meet the rule in A2,
    DDQN 228 and 224)."""
    import torch

    learner, _ = _capa_beside_noise(700, lambda k, learner, env: None)
    params = [*learner.policy.online.parameters(), *learner.policy.target.parameters()]
    before = learner._snapshot(0)
    before.settled = True  # it coped when the noise rose
    for copes_now in (False, True):
        learner.before_noise[0] = before
        learner.detector.raise_noise(0, np.array([10.0, 1.0, 1.0, 1.0]))
        with torch.no_grad():  # learning from the noise moved it
            for p in params:
                p[0] += 0.5
        noisy = [p.detach()[0].clone() for p in params]
        learner.coping.settled[0] = copes_now
        learner._noise_fell(0)
        event = learner.events[-1]
        assert event["event"] == "noise" and event["noise"] == "fell"
        assert not learner.detector.quiet[0] and learner.before_noise[0] is None
        kept = before.policy if not copes_now else noisy
        for p, want in zip(params, kept):
            torch.testing.assert_close(p.detach()[0], want)
        assert ("policy" in event) is (not copes_now)
        assert learner.settled[0]  # put back as settled, or settled all along


def test_inverted_pushes_under_new_noise_are_relabelled_with_the_noise_risen():
    """The pushes invert as noise of 0.05 appears: the relabelling explains what the noise
    leaves, so the trial remaps with its readings' variances widened, rather than starting a
    new context that keeps the old labels (5 of 5 trials did, and none met B)."""
    rose = {}

    def switch(k, learner, env):
        if k == 1800:
            env.set_noisy(True)
            env.set_changed(True)
        if k == 1899:
            rose.update({t: bool(learner.detector.quiet[t]) for t in (0, 1)})

    learner, _ = _capa_beside_noise(1900, switch)
    for trial in (0, 1):
        mine = [e for e in learner.events if e["trial"] == trial and e["step"] > 1800 and e["event"] != "alarm"]
        first = mine[0]
        assert (first["event"], first["perm"], first.get("noise")) == ("remap", [1, 0], "rose"), mine
        assert min(first["rise"]) > 4.0 and rose[trial]  # the detector widened for the noise
        assert learner.before_noise[trial] is learner.library[trial][first["context"]]

"""The novelty-aware learner's parts: the forward model and the calibrated detector."""

import numpy as np
import pytest

from capa.rl.agent.detector import DetectorConfig, ErrorDetector
from capa.rl.agent.forward import ForwardModel, features
from capa.rl.envs import CartPoleABAVector


def test_features_are_constant_linear_and_pairwise_products():
    phi = features(np.array([[2.0, 3.0]]))
    assert phi.tolist() == [[1.0, 2.0, 3.0, 4.0, 6.0, 9.0]]


def test_forward_model_recovers_a_known_system_per_action_and_trial():
    rng = np.random.default_rng(0)
    model = ForwardModel(trials=2, obs_dim=2, n_actions=2)
    shift = np.array([[[0.1, 0.0], [-0.1, 0.0]], [[0.0, 0.5], [0.0, -0.5]]])  # trial x action
    for _ in range(200):
        obs = rng.normal(size=(2, 2))
        actions = rng.integers(2, size=2)
        nxt = obs + 0.5 * obs**2 + shift[np.arange(2), actions]
        model.add(obs, actions, nxt)
    model.refit()
    obs = np.array([[0.3, -0.2], [1.0, 0.5]])
    for a in (0, 1):
        actions = np.array([a, a])
        np.testing.assert_allclose(model.predict(obs, actions), obs + 0.5 * obs**2 + shift[:, a], atol=1e-6)


def test_forward_model_unlearns_its_recent_transitions_exactly():
    """`forget_recent` takes back the last `recent` transitions a trial learned (and no more):
    its statistics and fit are then those of a model that never saw them; after `set_stats`
    there is nothing of the new statistics to take back."""
    rng = np.random.default_rng(1)
    data = [(rng.normal(size=(2, 3)), rng.integers(2, size=2), rng.normal(size=(2, 3))) for _ in range(40)]
    full, short = ForwardModel(2, 3, 2, recent=5), ForwardModel(2, 3, 2, recent=5)
    for k, (obs, actions, nxt) in enumerate(data):
        full.add(obs, actions, nxt)
        short.add(obs, actions, nxt, mask=np.array([True, k < 35]))
    full.forget_recent(1)
    short.refit()
    np.testing.assert_allclose(full.xtx[1], short.xtx[1], atol=1e-9)
    np.testing.assert_allclose(full.xty[1], short.xty[1], atol=1e-9)
    np.testing.assert_allclose(full.weights[1], short.weights[1], atol=1e-9)
    assert full.xtx[0][:, 0, 0].sum() == 40  # the constant feature's sums count the transitions
    stats = (full.weights[0].copy(), full.xtx[0].copy(), full.xty[0].copy())
    full.set_stats(0, *stats)
    full.forget_recent(0)  # nothing learned since the statistics were set
    np.testing.assert_array_equal(full.xtx[0], stats[1])


def transitions(env, steps, rng, obs):
    out = []
    for _ in range(steps):
        actions = rng.integers(2, size=env.num_envs)
        nxt, _, term, trunc, info = env.step(actions)
        done = term | trunc
        final = np.where(done[:, None], info["final_obs"], nxt) if done.any() else nxt
        out.append((obs, actions, final))
        obs = nxt
    return out, obs


def fitted_model(env, steps, rng, obs):
    """A forward model fitted on `steps` random transitions of `env`; also the data."""
    model = ForwardModel(env.num_envs, 4, 2)
    data, obs = transitions(env, steps, rng, obs)
    for o, a, n in data:
        model.add(o, a, n)
    model.refit()
    return model, data, obs


def cartpole_errors(noise, inverted_after, steps=3000, seed=0):
    """Train a model on random cart-pole transitions, then feed the detector its errors; the
    forces invert after `inverted_after` further steps."""
    rng = np.random.default_rng(seed)
    env = CartPoleABAVector(4, obs_noise=noise)
    obs, _ = env.reset(seed=seed)
    model, _, obs = fitted_model(env, steps, rng, obs)
    detector = ErrorDetector(DetectorConfig(window=10, calibration=1500), 4, 4)
    alarms = []
    for k in range(1500 + 2 * inverted_after):
        if k == 1500 + inverted_after:
            env.set_changed(True)
        step, obs = transitions(env, 1, rng, obs)
        ((o, a, n),) = step
        alarms.append(detector.update(n - model.predict(o, a)))
    return np.array(alarms), detector


@pytest.mark.parametrize("noise", [0.0, 0.01])
def test_detector_stays_quiet_in_the_known_dynamics_and_fires_soon_after_an_inversion(noise):
    alarms, detector = cartpole_errors(noise, inverted_after=300)
    assert detector.calibrated.all()
    before, after = alarms[1500:1800], alarms[1800:]
    assert not before.any()  # no false alarm, noise or not
    first = [int(np.flatnonzero(after[:, t])[0]) for t in range(4)]
    assert max(first) <= 10  # within one window of the switch


def test_detector_recalibrates_when_asked():
    det = ErrorDetector(DetectorConfig(window=2, calibration=4), 1, 1)
    for e in (1.0, -1.0, 1.0, -1.0):
        assert not det.update(np.array([[e]])).any()
    assert det.calibrated.all() and det.threshold[0] == pytest.approx(3.0)  # margin 3 x moving mean 1
    det.reset_calibration(np.array([True]))
    assert not det.calibrated.any()


def _context_from(env_kwargs, steps=3000, seed=0):
    """A context whose model was learned on random cart-pole transitions."""
    from capa.rl.agent.contexts import Context

    rng = np.random.default_rng(seed)
    env = CartPoleABAVector(1, **env_kwargs)
    obs, _ = env.reset(seed=seed)
    model, data, _ = fitted_model(env, steps, rng, obs)
    errors = np.concatenate([n - model.predict(o, a) for o, a, n in data])
    return Context(
        weights=model.weights[0], xtx=model.xtx[0], xty=model.xty[0], variance=errors.var(axis=0) + 1e-12, threshold=1.0
    )


def _probe(env_kwargs, inverted, steps=20, seed=5):
    rng = np.random.default_rng(seed)
    env = CartPoleABAVector(1, **env_kwargs)
    obs, _ = env.reset(seed=seed)
    env.set_changed(inverted)
    data, _ = transitions(env, steps, rng, obs)
    return (np.concatenate(x) for x in zip(*data))


def test_explain_reloads_the_same_dynamics_and_remaps_relabelled_actions():
    from capa.rl.agent.contexts import all_permutations, explain

    perms = all_permutations(2)
    assert perms.tolist() == [[0, 1], [1, 0]]
    a1 = _context_from({})
    k, j, table = explain([a1], *_probe({}, inverted=False), perms)
    assert (k, j) == (0, 0) and table[0, 0] < table[0, 1] / 100  # A2 is A1: reload as it was
    k, j, table = explain([a1], *_probe({}, inverted=True), perms)
    assert (k, j) == (0, 1) and table[0, 1] < table[0, 0] / 100  # B is A1 with the actions swapped


def test_explain_picks_the_context_that_matches_among_several_and_no_permutation_fixes_gravity():
    from dataclasses import replace

    from capa.rl.agent.contexts import all_permutations, explain
    from capa.rl.envs.physics import PRESETS

    heavy = {"physics": replace(PRESETS["seed"], gravity=30.0)}
    contexts = [_context_from({}), _context_from(heavy)]
    k, j, _ = explain(contexts, *_probe(heavy, inverted=False), all_permutations(2))
    assert (k, j) == (1, 0)
    # Against the normal-gravity context alone, no relabelling of the actions explains it.
    _, _, table = explain(contexts[:1], *_probe(heavy, inverted=False), all_permutations(2))
    assert table.min() > 100 * explain(contexts[1:], *_probe(heavy, inverted=False), all_permutations(2))[2].min()


def capa_on_cartpole():
    """A capa learner of 2 trials that calibrates after 1 200 steps, its cart-poles and their
    first readings."""
    from capa.rl.learners import make_config, make_learner

    config = make_config("capa", {"warmup": "600", "calibration": "600", "learning_starts": "100"})
    learner = make_learner("capa", config, 2, 4, 2, seed=0)
    env = CartPoleABAVector(2)
    obs, _ = env.reset(seed=[3, 4])
    return learner, env, obs


def test_the_capa_learner_remaps_on_an_inversion_and_reloads_when_it_is_undone():
    from capa.rl.learners.base import step

    learner, env, obs = capa_on_cartpole()
    for k in range(4200):
        if k in (1800, 3000):
            env.set_changed(k == 1800)
        obs, _, _, _, done = step(learner, env, obs)
        learner.end_epoch(done)
    decisions = [(e["trial"], e["event"], e["step"]) for e in learner.events if e["event"] != "alarm"]
    for trial in (0, 1):
        mine = [(kind, step) for t, kind, step in decisions if t == trial and kind != "false alarm"]
        assert [kind for kind, _ in mine] == ["remap", "reload"], mine
        assert 1800 < mine[0][1] <= 1800 + 40 and 3000 < mine[1][1] <= 3000 + 40  # alarm + probe
    assert (learner.perm == [0, 1]).all()


def _flat(learner, trial):
    import torch

    return torch.cat([p.detach()[trial].flatten() for p in learner.policy.online.parameters()])


def test_a_settled_policy_stops_updating_and_resumes_when_it_fails():
    import torch

    from capa.rl.learners import make_config, make_learner

    config = make_config("capa", {"settle": "3", "learning_starts": "4", "train_every": "1"})
    learner = make_learner("capa", config, 2, 4, 2, seed=0)
    rng = np.random.default_rng(0)
    no = np.zeros(2, dtype=bool)

    def feed(steps, terminated=no, truncated=no):
        for _ in range(steps):
            obs = rng.normal(0, 0.05, (2, 4)).astype(np.float32)
            learner.act(obs)
            learner.observe(obs, np.zeros(2, dtype=np.int64), np.ones(2), obs, no, no)
        learner.observe(obs, np.zeros(2, dtype=np.int64), np.ones(2), obs, terminated, truncated)

    for _ in range(3):  # trial 0 runs to the time limit three times, trial 1 fails three times
        feed(5, terminated=np.array([False, True]), truncated=np.array([True, False]))
    assert learner.settled.tolist() == [True, False]
    before = [_flat(learner, t) for t in (0, 1)]
    feed(20)
    assert torch.equal(_flat(learner, 0), before[0])  # settled: untouched by 20 updates
    assert not torch.equal(_flat(learner, 1), before[1])
    feed(5, terminated=np.array([True, True]))  # one failure of three: still more than half good
    assert learner.settled[0]
    feed(5, terminated=np.array([True, True]))  # two of three failed: learn again
    assert not learner.settled[0]
    held = _flat(learner, 0)
    feed(20)
    assert not torch.equal(_flat(learner, 0), held)


def test_an_input_that_never_varied_is_held_for_the_policy_and_the_model():
    from capa.rl.learners import make_config, make_learner

    config = make_config("capa", {"warmup": "30", "calibration": "30", "er": "0", "er_min": "0"})
    learner = make_learner("capa", config, 1, 5, 2, seed=0)
    rng = np.random.default_rng(1)
    for _ in range(80):  # the fifth input is 0 all along, as invsig's phase bit in A1
        obs = np.append(rng.normal(0, 0.05, 4), 0.0).astype(np.float32)[None]
        learner.act(obs)
        learner.observe(obs, np.zeros(1, dtype=np.int64), np.ones(1), obs * 0.9, np.zeros(1, bool), np.zeros(1, bool))
    assert learner.held.tolist() == [[False, False, False, False, True]]
    obs = np.array([[0.01, 0.2, -0.03, 0.1, 0.0]], dtype=np.float32)
    signal = obs.copy()
    signal[0, 4] = 1.0  # an unseen value: the policy and the model see the held 0
    np.testing.assert_array_equal(learner._view(signal), obs)
    for _ in range(50):  # the policy acts the same whatever the held input shows
        obs = np.append(rng.normal(0, 0.1, 4), 0.0).astype(np.float32)[None]
        signal = obs.copy()
        signal[0, 4] = 1.0
        assert (learner.act(signal) == learner.act(obs)).all()
    # The model expects the held input to stay put: moving within an epoch is an error.
    seen = learner._view(obs)
    moved = seen + np.array([[0, 0, 0, 0, 1.0]], dtype=np.float32)
    error = moved - learner.model.predict(seen, np.zeros(1, dtype=np.int64))
    assert abs(error[0, 4] - 1.0) < 1e-6


def test_a_new_context_decided_while_the_policy_copes_is_declared_only_when_it_stops():
    from capa.rl.learners import make_config, make_learner

    learner = make_learner("capa", make_config("capa", {"settle": "3", "novelty_er": "0.3"}), 2, 4, 2, seed=0)
    learner.policy.er[:] = 0.05  # decayed, as after A1
    learner.coping.settled[:] = True
    learner.coping.outcomes[:] = True
    learner.coping.epochs[:] = 3
    for t in (0, 1):
        learner.coping.wait(t, {"trial": t, "step": 10, "event": "new", "context": 0})
    yes, no = np.ones(2, dtype=bool), np.zeros(2, dtype=bool)
    learner._track_outcomes(np.array([False, True]), np.array([True, False]))  # trial 1 fails once
    assert learner.events == []  # one failure in three epochs: still coping
    learner._track_outcomes(np.array([False, True]), np.array([True, False]))  # twice: it stopped coping
    assert [(e["trial"], e["event"]) for e in learner.events] == [(1, "new")]
    assert learner.novel[1] and learner.policy.er[1] >= 0.3  # its exploration raised
    assert learner.policy.er[0] == 0.05  # the one still coping: left alone
    learner._track_outcomes(no, yes)  # trial 0's third epoch since the decision, all at the limit
    assert [(e["trial"], e["event"]) for e in learner.events] == [(1, "new"), (0, "harmless")]
    assert learner.coping.pending == [None, None]


def test_a_change_recorded_harmless_is_reopened_when_the_trial_stops_coping():
    from capa.rl.agent.coping import Coping

    coping = Coping(1, settle=2)
    yes, no = np.ones(1, dtype=bool), np.zeros(1, dtype=bool)
    for _ in range(2):
        coping.end_epochs(no, yes, step=0)  # two epochs at the limit: settled
    assert coping.settled[0]
    coping.wait(0, {"trial": 0, "step": 5, "event": "new", "delay": 3})
    events = [coping.end_epochs(no, yes, step=s)[2] for s in (10, 20)]
    assert events == [[], [{"trial": 0, "step": 20, "event": "harmless", "delay": 3}]]
    coping.end_epochs(yes, no, step=30)  # one failure of two: still coping (half)
    failing, declared, events = coping.end_epochs(yes, no, step=40)  # two of two: it stopped
    assert failing[0] and declared[0]
    assert events == [{"trial": 0, "step": 40, "event": "new", "delay": 3, "reopened": True}]
    assert coping.harmless == [None]


def test_a_waiting_change_is_declared_when_its_policy_falls_one_epoch_in_ten():
    """The seed's rule (a mean of 195 steps over 100 epochs) cannot be met by a policy that
    falls one epoch in ten: a change that waits on it, recorded harmless after ten epochs with
    one fall, is reopened at its second fall, where a settled policy with nothing waiting is
    left alone until half its epochs fall."""
    from capa.rl.agent.coping import Coping

    coping = Coping(2, settle=10)
    yes, no = np.ones(2, dtype=bool), np.zeros(2, dtype=bool)
    for _ in range(9):
        coping.end_epochs(yes, no, step=0)  # they fall while they learn ...
    for _ in range(10):
        coping.end_epochs(no, yes, step=0)  # ... then run ten epochs to the limit: settled
    assert coping.settled.all()
    coping.wait(0, {"trial": 0, "step": 5, "event": "new"})
    declared, stopped = [], []
    for epoch in range(40):
        fell = np.full(2, epoch % 10 == 9)
        failing, now, events = coping.end_epochs(fell, ~fell, step=epoch)
        declared += [(epoch, e["event"], e.get("reopened", False)) for e in events]
        stopped.append(failing.tolist())
    assert declared == [(9, "harmless", False), (19, "new", True)]  # falls before it waited: not counted
    assert [s[1] for s in stopped] == [False] * 40 and coping.settled[1]


def test_a_policy_that_stops_coping_makes_the_trial_probe_as_an_alarm_would():
    """A change the detector cannot see (a model that learnt friction errs as much without it)
    still shows in the policy's epochs: a settled trial that stops coping probes, and the probe
    is decided like any other (here the world is unchanged: a false alarm)."""
    from capa.rl.learners import make_config, make_learner
    from capa.rl.learners.base import step

    config = make_config("capa", {"warmup": "300", "calibration": "300", "learning_starts": "100", "settle": "2"})
    learner = make_learner("capa", config, 2, 4, 2, seed=0)
    env = CartPoleABAVector(2)
    obs, _ = env.reset(seed=[3, 4])
    for _ in range(700):
        obs, _, _, _, done = step(learner, env, obs)
        learner.end_epoch(done)
    assert learner.detector.calibrated.all()
    learner.is_probing[:] = False
    learner.coping.settled[:] = True
    learner.coping.outcomes[:] = True
    learner.coping.epochs[:] = 2
    learner.events.clear()
    failed = np.array([True, False])
    learner._track_outcomes(failed, np.zeros(2, dtype=bool))
    learner._track_outcomes(failed, np.zeros(2, dtype=bool))  # trial 0: two failures of two
    assert learner.is_probing.tolist() == [True, False]
    assert learner.events == [{"trial": 0, "step": learner.steps, "event": "alarm", "cause": "not coping"}]
    for _ in range(30):
        obs, _, _, _, done = step(learner, env, obs)
    decided = [e for e in learner.events if e["event"] != "alarm"]
    assert [(e["trial"], e["event"]) for e in decided][:1] == [(0, "false alarm")]


def test_a_context_stored_while_its_policy_coped_is_left_alone_again_when_reloaded():
    """A2 after a long B: the reloaded A1 policy was trained on a replay full of B's
    transitions until it failed (draw 2026, force_right=0.127: A2 in 233-401 epochs against
    DDQN's 100). A context remembers that its policy coped, and reloaded it is settled again."""
    from capa.rl.learners import make_config, make_learner

    learner = make_learner("capa", make_config("capa", {"settle": "3"}), 2, 4, 2, seed=0)
    learner.coping.settled[:] = [True, False]
    assert [learner._snapshot(t).settled for t in (0, 1)] == [True, False]
    learner.coping.settled[0], learner.coping.outcomes[0] = False, False
    learner.coping.resettle(0)
    assert learner.settled.tolist() == [True, False] and learner.coping.outcomes[0].all()
    learner._track_outcomes(np.array([True, False]), np.array([False, True]))
    assert learner.settled[0]  # one failure of three: it still copes

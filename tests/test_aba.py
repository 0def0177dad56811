"""The ABA experiment: phase logic with a scripted controller, learners' updates, storage, CLI."""

import json
import re

import numpy as np
import pytest

from capa.core.errors import InputError
from capa.rl.aba import experiment as aba
from capa.rl.learners import LEARNERS, make_config, make_learner
from capa.rl.learners.base import LearnerDefaults, apply_overrides
from capa.rl.learners.q import QConfig


class Balancer(LearnerDefaults):
    """A hand-made controller: pushes toward the pole's fall, and reads the phase signal if
    there is one. It never learns, so phase logic can be checked in few epochs."""

    name = "balancer"

    def __init__(self, config, trials, obs_dim, n_actions, seed):
        self.uses_signal = obs_dim == 5
        self.ended = np.zeros(trials, dtype=int)

    def act(self, obs):
        push = (obs[:, 2] + 0.5 * obs[:, 3] > 0).astype(np.int64)
        if self.uses_signal:
            push = np.where(obs[:, 4] > 0.5, 1 - push, push)
        return push

    def observe(self, *args):
        pass

    def end_epoch(self, done):
        self.ended += done


@pytest.fixture
def balancer(monkeypatch):
    from dataclasses import dataclass

    @dataclass(frozen=True)
    class NoConfig:
        pass

    monkeypatch.setitem(LEARNERS, "balancer", (NoConfig, Balancer))
    return NoConfig()


def test_simple_switches_after_a_window_of_good_epochs_and_caps_a_phase_it_cannot_learn(balancer):
    # A 10-epoch window instead of the seed's 100 keeps the test short; the rule is the same.
    config = aba.ABAConfig(condition="simple", trials=3, max_epochs=14, success_window=10)
    result = aba.run("balancer", balancer, config)
    for log in result.trials:
        assert log.success[0] == 10 and len(log.steps[0]) == 10  # every epoch 200 steps
        assert all(s == 200 for s in log.steps[0])
        assert log.success[1] is None and len(log.steps[1]) == 14  # blind to the inversion: capped
        assert max(log.steps[1]) < 195
        assert log.success[2] == 10  # back in A, the same controller succeeds again
    # Steps count what each trial stepped until it finished: every one of them is in an epoch.
    assert result.steps == sum(sum(map(sum, log.steps)) for log in result.trials)


def test_invsig_shows_the_phase_so_the_controller_succeeds_in_b(balancer):
    result = aba.run(
        "balancer", balancer, aba.ABAConfig(condition="invsig", trials=2, max_epochs=14, success_window=10)
    )
    assert [log.success for log in result.trials] == [[10, 10, 10]] * 2


def test_fixedepoch_runs_fixed_lengths_and_records_when_the_rule_was_met(balancer):
    config = aba.ABAConfig(condition="fixedepoch", trials=2, a_epochs=12, b_epochs=6, success_window=10)
    result = aba.run("balancer", balancer, config)
    for log in result.trials:
        assert [len(s) for s in log.steps] == [12, 6, 12]
        assert log.success == [10, None, 10]


def test_q_update_by_hand():
    learner = make_learner("q", QConfig(lr=0.5, gamma=1.0), 2, 4, 2, seed=0)
    obs = np.zeros((2, 4), np.float32)
    nxt = np.array([[0, 0, 0.1, 0], [0, 0, 0.1, 0]], np.float32)
    s, s2 = learner.state(obs), learner.state(nxt)
    learner.q[:, s2[0], 1] = 4.0
    learner.observe(
        obs, np.array([0, 1]), np.array([1.0, -1.0]), nxt, np.array([False, True]), np.array([False, False])
    )
    assert learner.q[0, s[0], 0] == pytest.approx(0.5 * (1.0 + 4.0))  # alpha (r + max Q(s') - Q)
    assert learner.q[1, s[1], 1] == pytest.approx(0.5 * -1.0)  # no bootstrap past a failure
    learner.end_epoch(np.array([True, False]))
    assert learner.lr.tolist() == [0.5 * 0.999, 0.5] and learner.er.tolist() == [0.999, 1.0]


def test_q_buckets_follow_the_seed():
    learner = make_learner("q", QConfig(), 1, 4, 2, seed=0)
    edges = np.array([[-2.4, -20, -0.21, -6], [2.39, 19.9, 0.2099, 5.99], [9, 99, 9, 99]], np.float32)
    states = learner.state(edges)
    assert states[0] == 0 and states[1] == 6 * 6 * 12 * 6 - 1 == states[2]
    theta = np.array([[0, 0, t, 0] for t in np.linspace(-0.2, 0.2, 12)], np.float32)
    assert len(set(learner.state(theta))) == 12


def test_ddqn_trials_are_independent_and_seeded():
    def fingerprint(trials, seed):
        learner = make_learner("ddqn", make_config("ddqn", {"learning_starts": "4", "batch": "4"}), trials, 4, 2, seed)
        rng = np.random.default_rng(0)
        for _ in range(10):
            obs = rng.normal(size=(trials, 4)).astype(np.float32)
            learner.observe(obs, learner.act(obs), np.ones(trials), obs, np.zeros(trials, bool), np.zeros(trials, bool))
        return [w.detach().clone() for w in learner.online.weights]

    a, b = fingerprint(3, 1), fingerprint(3, 1)
    assert all((x == y).all() for x, y in zip(a, b))
    assert not all((x == y).all() for x, y in zip(a, fingerprint(3, 2)))


def _constant_q(net, values):
    """Every weight 0, the last bias `values`: Q(s) = values for every s."""
    import torch

    with torch.no_grad():
        for w, b in zip(net.weights, net.biases):
            w.zero_()
            b.zero_()
        net.biases[-1][:] = torch.tensor(values)[:, None]  # the output layer is (T, out, in)


def test_ddqn_target_is_valued_by_the_target_net_at_the_online_nets_choice():
    import torch

    learner = make_learner("ddqn", make_config("ddqn", {"gamma": "0.5"}), 1, 4, 2, seed=0)
    _constant_q(learner.online, [1.0, 2.0])  # online prefers action 1 ...
    _constant_q(learner.target, [5.0, 3.0])  # ... which the target values at 3 (max would be 5)
    next_obs = torch.zeros(1, 2, 4)
    target = learner.td_target(torch.tensor([[1.0, -1.0]]), next_obs, torch.tensor([[0.0, 1.0]]))
    assert target.tolist() == [[1.0 + 0.5 * 3.0, -1.0]]  # no bootstrap past a failure


def test_ddqn_target_network_follows_every_target_every_steps_by_tau():
    import torch

    learner = make_learner(
        "ddqn", make_config("ddqn", {"target_every": "3", "tau": "0.25", "learning_starts": "99"}), 1, 4, 2, seed=0
    )
    _constant_q(learner.online, [4.0, 8.0])
    _constant_q(learner.target, [0.0, 0.0])
    obs = np.zeros((1, 4), np.float32)
    for step in range(1, 7):
        learner.observe(obs, np.array([0]), np.ones(1), obs, np.zeros(1, bool), np.zeros(1, bool))
        if step == 2:
            assert learner.target.biases[-1].flatten().tolist() == [0.0, 0.0]  # not yet
    # Two updates by tau = 1/4: 0 -> 1/4 -> 1/4 + 3/4 * 1/4 = 7/16 of the way.
    torch.testing.assert_close(learner.target.biases[-1].flatten(), torch.tensor([4.0, 8.0]) * 7 / 16)


@pytest.mark.parametrize("activation", ["relu", "tanh"])
@pytest.mark.parametrize("subset", [False, True])
def test_stacked_mlp_backward_is_autograds(activation, subset):
    """The written-out backward pass (DDQN's update) against autograd on the same network."""
    import torch

    from capa.rl.nn.stacked import StackedMLP

    net = StackedMLP(5, [4, 16, 8, 3], [torch.Generator().manual_seed(t) for t in range(5)], getattr(torch, activation))
    trials = torch.tensor([0, 3, 4]) if subset else None
    rows = 3 if subset else 5
    gen = torch.Generator().manual_seed(1)
    x, grad_out = torch.randn(rows, 7, 4, generator=gen), torch.randn(rows, 7, 3, generator=gen)
    with torch.no_grad():
        written = net.backward(net.forward_keeping(x, trials), grad_out, trials)
    (net(x, trials) * grad_out).sum().backward()
    for p, g in zip(net.parameters(), written):
        want = p.grad if trials is None else p.grad[trials]
        torch.testing.assert_close(g, want, rtol=1e-5, atol=1e-6)
        if trials is not None:  # the other trials' rows get nothing
            assert (p.grad[[1, 2]] == 0).all()


@pytest.mark.parametrize("loss,clip", [("mse", "1000"), ("huber", "1000"), ("mse", "0.5")])
def test_ddqn_learn_steps_as_autograd_would(loss, clip):
    """One `learn` (written-out gradient, per-trial weights, clipping, Adam) against the same
    step through autograd's loss on an identical learner: the gradients, then the weights."""
    import torch
    import torch.nn.functional as F

    from capa.rl.nn.stacked import clip_grad_norm_per_trial

    config = make_config("ddqn", {"loss": loss, "max_grad_norm": clip})
    ours, theirs = (make_learner("ddqn", config, 3, 4, 2, seed=0) for _ in range(2))
    gen = torch.Generator().manual_seed(2)
    obs, next_obs = torch.randn(3, 8, 4, generator=gen) * 2, torch.randn(3, 8, 4, generator=gen)
    actions = torch.randint(2, (3, 8), generator=gen)
    rewards, terminal = torch.ones(3, 8) * 5, (torch.rand(3, 8, generator=gen) < 0.3).float()
    weight = torch.tensor([1.0, 0.0, 0.5])
    ours.learn(obs, actions, rewards, next_obs, terminal, weight=weight)

    q = theirs.online(obs).gather(2, actions[..., None]).squeeze(2)
    target = theirs.td_target(rewards, next_obs, terminal)
    error = F.smooth_l1_loss if loss == "huber" else F.mse_loss
    (error(q, target, reduction="none").mean(dim=1) * weight).sum().backward()
    clip_grad_norm_per_trial(theirs.online.parameters(), float(clip))
    theirs.optimizer.step()
    for a, b in zip(ours.online.parameters(), theirs.online.parameters()):
        torch.testing.assert_close(a.grad, b.grad, rtol=1e-5, atol=1e-6)  # Adam leaves them in place
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    assert not torch.equal(ours.online.weights[1], make_learner("ddqn", config, 3, 4, 2, seed=0).online.weights[1])


def test_same_seed_same_run():
    def go():
        r = aba.run("q", make_config("q", {}), aba.ABAConfig(trials=3, max_epochs=20, seed=5, success_window=10))
        return [log.steps for log in r.trials]

    assert go() == go()


def test_overrides_are_typed_and_checked():
    assert apply_overrides(QConfig(), {"lr": "0.5", "theta_buckets": "8"}).theta_buckets == 8
    with pytest.raises(InputError, match="not a setting"):
        apply_overrides(QConfig(), {"learning_rate": "1"})
    with pytest.raises(InputError, match="expected a float"):
        apply_overrides(QConfig(), {"lr": "fast"})


@pytest.mark.parametrize(
    "kwargs, fragment",
    [({"condition": "hard"}, "unknown condition"), ({"trials": 0}, "at least 1"), ({"max_epochs": -3}, "positive")],
)
def test_bad_configs(kwargs, fragment):
    with pytest.raises(InputError, match=fragment):
        aba.ABAConfig(**kwargs)


def test_cli_runs_stores_lists_and_reports(cli, tmp_path):
    result = cli(
        "abatest",
        "--learner",
        "q",
        "--trials",
        "2",
        "--max-epochs",
        "15",
        "--success-window",
        "10",
        "--out",
        str(tmp_path / "plots"),
    )
    assert result.exit_code == 0, result.stderr
    assert "run 1: q, simple, 2 trials" in result.stdout
    listed = json.loads(cli("abatest", "list", "--json").stdout)
    assert [(r["id"], r["learner"], r["trials"]) for r in listed] == [(1, "q", 2)]
    data = json.loads(cli("abatest", "report", "1", "--json").stdout)
    assert [p["phase"] for p in data["phases"]] == ["A1", "B", "A2"]
    png = tmp_path / "plots" / "run1-q-simple.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = (tmp_path / "plots" / "run1-q-simple.csv").read_text().splitlines()
    assert rows[0] == "trial,phase,epoch,steps" and len(rows) == 1 + 2 * 45


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["--learner", "sarsa"], "unknown learner 'sarsa'; choose from ac, capa, ddqn, dqn, ona, pg, ppo, q"),
        (["--condition", "hard"], "unknown condition"),
        (["--trials", "0"], "greater than or equal to 1"),
        (["--learner", "q", "--set", "lr=fast"], "expected a float"),
        (["--learner", "q", "--set", "speed=1"], "not a setting"),
        (["--learner", "q", "--set", "lr"], "key=value"),
        (["--learner", "dqn", "--set", "loss=l1"], "choose mse or huber"),
        (["--learner", "dqn", "--set", "tau=0"], "must be in (0, 1]"),
        (["--learner", "dqn", "--set", "batch=0"], "must be positive"),
        (["--learner", "capa", "--set", "plan_beam=0"], "keeps at least one sequence"),
    ],
)
def test_cli_bad_input_is_one_line_exit_2(cli, args, fragment):
    result = cli("abatest", *args)
    assert result.exit_code == 2, result.stderr
    (line,) = result.stderr.strip().splitlines()
    assert line.startswith("error:") and fragment in line


def test_summary_counts_unreached_trials_as_later_than_the_cap():
    from capa.rl.aba.report import censored_percentile, summary

    run = {
        "condition": "simple",
        "config": {"max_epochs": 500},
        "success": {"A1": [100, 200, 300, 400], "B": [50, None, None, None], "A2": [100, 150, 300, None]},
    }
    rows = {r["phase"]: r for r in summary(run)}
    # A1: numpy's linear quartiles of 100..400.
    assert (rows["A1"]["median"], rows["A1"]["q1"], rows["A1"]["q3"]) == (250.0, 175.0, 325.0)
    # B: one of four reached; its median is later than the cap, whatever the one that reached did.
    assert rows["B"]["median"] is None and rows["B"]["q1"] is None and rows["B"]["median_reached"] == 50
    assert rows["B"]["vs_A1"] is None and rows["B"]["cap"] == 500 and rows["B"]["success_rate"] == 0.25
    # A2: sorted 100, 150, 300, inf -> median 225 (between two reached), q3 falls next to inf.
    assert rows["A2"]["median"] == 225.0 and rows["A2"]["q1"] == 137.5 and rows["A2"]["q3"] is None
    assert rows["A2"]["vs_A1"] == 225.0 / 250.0
    assert censored_percentile(np.array([1.0, np.inf, np.inf]), 0) == 1.0


def test_report_of_a_missing_run(cli):
    result = cli("abatest", "report", "9")
    assert result.exit_code == 2 and "no ABA run 9" in result.stderr


def test_reinforce_update_by_hand():
    from capa.rl.learners.pg import PGConfig

    learner = make_learner("pg", PGConfig(lr=0.1, gamma=0.99), 1, 4, 2, seed=0)
    o1, o2 = np.array([[1, 0, 0, 0]], np.float32), np.array([[0, 2, 0, 0]], np.float32)
    learner.observe(o1, np.array([1]), np.array([1.0]), o2, np.array([False]), np.array([False]))
    learner.observe(o2, np.array([0]), np.array([-1.0]), o2, np.array([True]), np.array([False]))
    learner.end_epoch(np.array([True]))
    # Returns (0.01, -1) normalise to (+1, -1); with w = 0 both actions have p = 1/2, so
    # d log pi / d logits = onehot(a) - 1/2, and the update is lr * sum_k f_k (onehot - p) G_k.
    f1, f2 = np.array([1, 0, 0, 0, 1.0]), np.array([0, 2, 0, 0, 1.0])
    expected = 0.1 * (np.outer(f1, [-0.5, 0.5]) * 1 + np.outer(f2, [0.5, -0.5]) * -1)
    np.testing.assert_allclose(learner.w[0], expected, rtol=1e-6)
    assert learner.episodes == [[]]


def test_pg_actor_critic_estimator_update_by_hand():
    """Silver et al. (2014), Sec. 2.2: the actor steps along grad log pi(a|s) times the TD error."""
    from capa.rl.learners.pg import PGConfig

    learner = make_learner("pg", PGConfig(lr=0.1, gamma=0.9, estimator="actor_critic", critic_lr=0.5), 1, 4, 2, seed=0)
    o1, o2 = np.array([[1, 0, 0, 0]], np.float32), np.array([[0, 2, 0, 0]], np.float32)
    f1, f2 = np.array([1, 0, 0, 0, 1.0]), np.array([0, 2, 0, 0, 1.0])
    learner.observe(o1, np.array([1]), np.array([1.0]), o2, np.array([False]), np.array([False]))
    # V = 0 everywhere: delta = r = 1; v = 0.5 f1; p = (1/2, 1/2), so grad log pi = onehot(1) - p.
    np.testing.assert_allclose(learner.v[0], 0.5 * f1)
    w1 = 0.1 * np.outer(f1, [-0.5, 0.5])
    np.testing.assert_allclose(learner.w[0], w1)
    # From o2 (V(o2) = 0.5 * f1 . f2 = 0.5) to a failure: delta = -1 + 0 - 0.5, no value past it.
    p = np.exp(f2 @ w1) / np.exp(f2 @ w1).sum()
    learner.observe(o2, np.array([0]), np.array([-1.0]), o1, np.array([True]), np.array([False]))
    np.testing.assert_allclose(learner.v[0], 0.5 * f1 + 0.5 * -1.5 * f2)
    np.testing.assert_allclose(learner.w[0], w1 + 0.1 * -1.5 * np.outer(f2, np.array([1.0, 0.0]) - p), rtol=1e-6)
    learner.end_epoch(np.array([True]))  # nothing more at the end of an epoch
    np.testing.assert_allclose(learner.v[0], 0.5 * f1 + 0.5 * -1.5 * f2)


def test_q_and_ddqn_decay_per_step_when_asked():
    q = make_learner("q", QConfig(decay_every="step"), 2, 4, 2, seed=0)
    obs = np.zeros((2, 4), np.float32)
    for _ in range(3):
        q.observe(obs, np.array([0, 1]), np.ones(2), obs, np.zeros(2, bool), np.zeros(2, bool))
    assert q.er.tolist() == pytest.approx([0.999**3] * 2) and q.lr.tolist() == pytest.approx([0.999**3] * 2)
    q.end_epoch(np.array([True, True]))  # not again at the epoch's end
    assert q.er.tolist() == pytest.approx([0.999**3] * 2)
    with pytest.raises(InputError, match="decay_every"):
        QConfig(decay_every="week")
    from capa.rl.learners.ddqn import DDQNConfig

    ddqn = make_learner("ddqn", DDQNConfig(decay_every="step", er_decay=0.9, learning_starts=10_000), 2, 4, 2, seed=0)
    for _ in range(3):
        ddqn.observe(obs, np.array([0, 1]), np.ones(2), obs, np.zeros(2, bool), np.zeros(2, bool))
    assert ddqn.er.tolist() == pytest.approx([0.9**3] * 2)
    ddqn.end_epoch(np.array([True, True]))
    assert ddqn.er.tolist() == pytest.approx([0.9**3] * 2)


def test_actor_critic_learns_a_value_and_trials_stay_apart():
    from capa.rl.learners.ac import ACConfig

    learner = make_learner("ac", ACConfig(lr=0.01), 2, 4, 2, seed=3)
    obs = np.array([[0.1, 0, 0, 0], [0.1, 0, 0, 0]], np.float32)
    before = learner.critic.theta.copy()
    for _ in range(300):  # trial 0 always fails at once (V -> -1); trial 1 never acts (no update target change)
        learner.observe(
            obs, np.array([0, 0]), np.array([-1.0, 0.0]), obs, np.array([True, True]), np.array([False, False])
        )
    values = learner.value(obs)
    assert values[0] == pytest.approx(-1.0, abs=0.05) and values[1] == pytest.approx(0.0, abs=0.05)
    assert not (learner.critic.theta == before).all()


def _torch_nets(learner):
    """The learner's actor and critic parameters as torch leaves, in its layout."""
    import torch

    return [
        [torch.tensor(v.copy(), requires_grad=True) for v in net.split(net.theta)]
        for net in (learner.actor, learner.critic)
    ]


def _torch_forward(params, x):
    import torch

    w1, b1, w2, b2 = params
    h = torch.relu(torch.bmm(x[:, None, :], w1)[:, 0] + b1)
    return torch.bmm(w2, h[:, :, None])[:, :, 0] + b2


def test_actor_critic_gradients_and_adam_match_torch_autograd():
    """The written-out backward pass and Adam against torch's autograd and torch.optim.Adam on
    the same losses: delta^2 for the critic, -log pi(a|s) delta (delta held) for the actor."""
    import torch

    from capa.rl.learners.ac import ACConfig

    trials, gamma = 3, 0.99
    learner = make_learner("ac", ACConfig(lr=0.01, gamma=gamma), trials, 4, 2, seed=1)
    actor, critic = _torch_nets(learner)
    adam = torch.optim.Adam(actor + critic, lr=0.01)
    rng = np.random.default_rng(0)
    for k in range(5):
        obs, nxt = (rng.normal(size=(trials, 4)).astype(np.float32) for _ in range(2))
        actions, rewards = np.array([0, 1, k % 2]), np.array([1.0, 1.0, -1.0])
        terminated = np.array([False, k == 2, True])
        x, x2 = torch.from_numpy(obs), torch.from_numpy(nxt)
        value = _torch_forward(critic, x)[:, 0]
        with torch.no_grad():
            target = torch.tensor(rewards, dtype=torch.float32) + gamma * _torch_forward(critic, x2)[
                :, 0
            ] * torch.from_numpy((~terminated).astype(np.float32))
        delta = target - value
        chosen = torch.log_softmax(_torch_forward(actor, x), 1).gather(1, torch.from_numpy(actions)[:, None])[:, 0]
        adam.zero_grad()
        (delta.pow(2) - chosen * delta.detach()).sum().backward()
        if k % 2:
            learner.act(obs)  # observe then reuses act's forward pass of the actor
        learner.observe(obs, actions, rewards, nxt, terminated, np.zeros(trials, bool))
        expected = np.concatenate([p.grad.numpy().ravel() for p in actor + critic])
        np.testing.assert_allclose(learner.grad, expected, rtol=1e-4, atol=1e-6)
        adam.step()
        theta = np.concatenate([learner.actor.theta, learner.critic.theta])
        np.testing.assert_allclose(
            theta, np.concatenate([p.detach().numpy().ravel() for p in actor + critic]), rtol=1e-4, atol=1e-6
        )


def test_actor_critic_samples_its_softmax_policy():
    from capa.rl.learners.ac import ACConfig, softmax

    learner = make_learner("ac", ACConfig(), 2000, 4, 2, seed=5)
    learner.actor.theta *= 3  # policies from nearly always left to nearly always right
    obs = np.random.default_rng(1).normal(size=(2000, 4)).astype(np.float32)
    p_right = softmax(learner.actor.forward(obs)[1])[:, 1]
    assert p_right.std() > 0.2
    picks = np.mean([learner.act(obs) for _ in range(50)], axis=0)  # per trial: share of action 1
    assert abs(float((picks - p_right).mean())) < 0.01 and np.corrcoef(picks, p_right)[0, 1] > 0.9


def test_ppo_collects_a_rollout_then_updates_each_trial_reproducibly():
    def weights(seed):
        learner = make_learner("ppo", make_config("ppo", {"n_steps": "8", "minibatch": "4"}), 2, 4, 2, seed)
        before = learner.policy.weights[0].detach().clone()
        rng = np.random.default_rng(0)
        for k in range(8):
            obs = rng.normal(size=(2, 4)).astype(np.float32)
            actions = learner.act(obs)
            if k < 7:
                assert (learner.policy.weights[0] == before).all()  # nothing moves before the rollout is full
            learner.observe(obs, actions, np.ones(2), obs, np.array([k == 3, False]), np.zeros(2, bool))
        assert learner.k == 0 and not (learner.policy.weights[0] == before).all()
        return learner.policy.weights[0].detach().clone()

    assert (weights(1) == weights(1)).all() and not (weights(1) == weights(2)).all()


def test_ppo_values_every_next_state_though_most_come_from_the_next_act():
    """V(s') is taken from the next step's act where the epoch went on; the rollout must hold
    exactly V(s') of every transition's own s', ended epochs' last states included."""
    import torch

    from capa.rl.envs import CartPoleABAVector
    from capa.rl.learners.base import step

    learner = make_learner("ppo", make_config("ppo", {"n_steps": "64"}), 4, 4, 2, seed=0)
    finals, observe = [], learner.observe
    learner.observe = lambda obs, a, r, nxt, *rest: (finals.append(nxt.copy()), observe(obs, a, r, nxt, *rest))
    caught = {}
    learner.update = lambda: caught.update(values=learner.next_values.clone(), ended=learner.ended.clone())
    env = CartPoleABAVector(4)
    obs, _ = env.reset(seed=0)
    for _ in range(64):
        obs = step(learner, env, obs)[0]
    with torch.no_grad():
        want = learner.value(torch.from_numpy(np.stack(finals, axis=1)))[..., 0]
    assert caught["ended"].sum() >= 2  # some epochs ended inside the rollout
    torch.testing.assert_close(caught["values"], want, rtol=1e-6, atol=1e-6)


def test_ona_learner_speaks_the_protocol(fake_ona):
    from capa.rl.learners.ona import ONAConfig

    learner = make_learner("ona", ONAConfig(binary=fake_ona), 2, 4, 3, seed=0)
    obs = np.zeros((2, 4), np.float32)
    first = learner.act(obs)
    assert set(first) <= {0, 1}  # babbled ^left / ^right
    learner.observe(obs, first, np.ones(2), obs, np.array([False, False]), np.array([False, False]))
    assert (learner.act(obs) == first).all()  # the fake repeats what was rewarded in that state
    learner.close()


def test_ona_runs_through_the_aba_phases(fake_ona):
    result = aba.run(
        "ona", make_config("ona", {"binary": fake_ona}), aba.ABAConfig(trials=1, max_epochs=3, success_window=2)
    )
    assert [len(s) for s in result.trials[0].steps] == [3, 3, 3]


def test_a_dead_ona_process_is_a_clear_error(fake_ona):
    from capa.core.errors import CapaError
    from capa.rl.learners.ona import NAR, ONAConfig

    nar = NAR(fake_ona, ONAConfig())
    with pytest.raises(CapaError, match="ONA process died"):
        nar.send(["*crash"])


def test_cli_ona_without_a_binary_says_how_to_get_it(cli, monkeypatch):
    monkeypatch.delenv("CAPA_ONA_BIN", raising=False)
    result = cli("abatest", "--learner", "ona", "--trials", "1")
    assert result.exit_code == 2
    assert "build OpenNARS for Applications" in result.stderr and "--ona-bin" in result.stderr


def test_cli_ona_with_a_binary(cli, fake_ona):
    result = cli(
        "abatest",
        "--learner",
        "ona",
        "--trials",
        "1",
        "--max-epochs",
        "2",
        "--success-window",
        "2",
        "--ona-bin",
        fake_ona,
        "--json",
    )
    assert result.exit_code == 0, result.stderr
    assert json.loads(result.stdout)["learner"] == "ona"


@pytest.mark.skipif(not __import__("os").environ.get("CAPA_ONA_BIN"), reason="CAPA_ONA_BIN is not set (no real ONA)")
def test_against_the_real_ona_binary():
    import os

    result = aba.run(
        "ona",
        make_config("ona", {"binary": os.environ["CAPA_ONA_BIN"]}),
        aba.ABAConfig(trials=1, max_epochs=3, success_window=2),
    )
    assert [len(s) for s in result.trials[0].steps] == [3, 3, 3]


def test_cli_workers_run_learners_in_processes(cli):
    # pg's run takes longer than q's: the runs still come back in the order asked for.
    result = cli(
        "abatest",
        "--learner",
        "pg,q",
        "--trials",
        "2",
        "--max-epochs",
        "3",
        "--success-window",
        "2",
        "--workers",
        "2",
        "--json",
    )
    assert result.exit_code == 0, result.stderr
    assert [r["learner"] for r in json.loads(result.stdout)] == ["pg", "q"]


def test_report_of_several_runs_draws_them_on_one_scale(cli, tmp_path):
    for b in ("3", "6"):
        assert (
            cli(
                "abatest",
                "--learner",
                "q",
                "--condition",
                "fixedepoch",
                "--a-epochs",
                "4",
                "--b-epochs",
                b,
                "--trials",
                "2",
            ).exit_code
            == 0
        )
    result = cli("abatest", "report", "1", "2", "--out", str(tmp_path), "--json")
    assert result.exit_code == 0, result.stderr
    assert [r["run"] for r in json.loads(result.stdout)] == [1, 2]
    assert (tmp_path / "compare-1-2.png").read_bytes()[:4] == b"\x89PNG"


def test_progress_goes_to_stderr_as_lines_when_it_is_not_a_terminal(cli):
    result = cli("abatest", "--learner", "q", "--trials", "1", "--max-epochs", "30", "--success-window", "5")
    assert result.exit_code == 0, result.stderr
    lines = [line for line in result.stderr.splitlines() if line.startswith("q simple:")]
    assert lines and lines[-1].endswith("epochs")
    # "of at most" the cap (90) at first, shrinking as phases end before it; at the end done = total.
    totals = [int(re.search(r"of at most ([\d,]+) epochs", line).group(1).replace(",", "")) for line in lines]
    done = [int(re.search(r": ([\d,]+) of", line).group(1).replace(",", "")) for line in lines]
    assert totals[0] <= 90 and totals == sorted(totals, reverse=True) and done[-1] == totals[-1]


def test_the_per_trial_panel_shows_the_tables_censored_median_and_trials_at_the_cap():
    from capa.rl.aba import report

    run = {
        "condition": "simple",
        "trials": 4,
        "config": {"max_epochs": 300, "success_window": 100},
        "success": {"A1": [120, 150, None, 200], "B": [None, None, None, 250], "A2": [100, 110, 130, 140]},
    }
    a1, b, a2 = report.per_trial(run)
    table = {r["phase"]: r["median"] for r in report.summary(run)}
    assert a1["median"] == table["A1"] == 175.0  # not 150, the median of the three that met the rule
    assert list(a1["epochs"]) == [120, 150, 300, 200] and list(a1["met"]) == [True, True, False, True]
    assert b["median"] is table["B"] is None and b["median_y"] == 300  # more than half never met it
    assert a2["median"] == table["A2"] == 120.0


def test_noise_in_b_only_leaves_a_readings_exact_and_draws_alike():
    """The seed's abstract puts the noise in B: A1's readings are the state itself, B's are not,
    and the generators advance as they do with noise everywhere."""
    only_b = aba.start("q", make_config("q", {}), aba.ABAConfig(trials=3, noise=0.1, noise_phases="b"))
    everywhere = aba.start("q", make_config("q", {}), aba.ABAConfig(trials=3, noise=0.1))
    assert only_b.config.noise_phases == "B"
    np.testing.assert_array_equal(only_b.obs, only_b.env.state.astype(np.float32))
    assert not np.allclose(everywhere.obs, everywhere.env.state.astype(np.float32))
    only_b.env.set_noisy(np.array([False, True, False]))
    obs, _ = only_b.env._observe(), everywhere.env._observe()
    np.testing.assert_array_equal(obs[[0, 2]], only_b.env.state[[0, 2]].astype(np.float32))
    assert not np.allclose(obs[1], only_b.env.state[1])
    for env in (only_b.env, everywhere.env):
        env.step(np.zeros(3, dtype=np.int64))
    assert [r.bit_generator.state for r in only_b.env.rngs] == [r.bit_generator.state for r in everywhere.env.rngs]
    with pytest.raises(InputError, match="--noise-phases"):
        aba.ABAConfig(noise_phases="C")


@pytest.mark.parametrize("learner", ["ddqn", "capa"])
def test_retired_trials_stop_training_without_changing_the_live_ones(learner, monkeypatch):
    """DDQN computes only the live trials' networks once others have finished: every trial's
    epochs are the same as when finished trials go on being trained (trials finish at
    different times here: 9 to 40 epochs of A1)."""
    from capa.rl.learners.ddqn import DDQNLearner

    config = aba.ABAConfig(trials=4, max_epochs=40, success_window=5, success_steps=25.0, seed=3)
    settings = {"learning_starts": "50"} if learner == "ddqn" else {}
    compacted = aba.run(learner, make_config(learner, settings), config)
    finished_at = sorted(sum(len(s) for s in t.steps) for t in compacted.trials)
    assert finished_at[0] < finished_at[-1]  # some trials retire while others still learn
    monkeypatch.setattr(DDQNLearner, "retire", lambda self, trials: None)
    trained_on = aba.run(learner, make_config(learner, settings), config)
    assert [t.steps for t in compacted.trials] == [t.steps for t in trained_on.trials]
    assert [t.success for t in compacted.trials] == [t.success for t in trained_on.trials]

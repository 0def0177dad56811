"""Re-learning with the model (issue 17 part 3): imagined transitions, their reward and end
learned from experience, and policy updates on them for the trials in a new context only."""

import numpy as np
import torch

from capa.rl.agent.dyna import Imagination
from capa.rl.agent.forward import ForwardModel
from capa.rl.learners import make_config, make_learner


def test_the_envelope_of_surviving_readings_decides_the_end_and_rewards_are_learned_means():
    im = Imagination(trials=1, obs_dim=2)
    assert im.rewards().tolist() == [[1.0, -1.0]]  # nothing seen yet: survive +1, fail -1
    im.observe(np.array([[0.1, -1.0]]), np.array([1.0]), np.array([False]))
    im.observe(np.array([[-0.2, 2.0]]), np.array([1.0]), np.array([False]))
    im.observe(np.array([[0.9, 0.0]]), np.array([-5.0]), np.array([True]))  # ended: not in the envelope
    assert im.lo.tolist() == [[-0.2, -1.0]] and im.hi.tolist() == [[0.1, 2.0]]
    assert im.rewards().tolist() == [[1.0, -5.0]]
    model = ForwardModel(1, 2, 2)
    model.weights[0, 1, 0] = [0.5, 0.0]  # action 1 moves reading 0 by +0.5; action 0 stays
    obs = np.array([[[0.0, 0.0], [0.0, 0.0]]], dtype=np.float32)
    nxt, reward, terminal = im.imagine(model, obs, np.array([[0, 1]]))
    np.testing.assert_allclose(nxt, [[[0.0, 0.0], [0.5, 0.0]]])
    assert terminal.tolist() == [[0.0, 1.0]] and reward.tolist() == [[1.0, -5.0]]  # 0.5 > the 0.1 survived


def test_imagined_next_states_are_the_models_predictions():
    rng = np.random.default_rng(0)
    model = ForwardModel(2, 3, 2)
    model.weights = rng.normal(0, 0.1, model.weights.shape)
    im = Imagination(2, 3)
    im.observe(np.full((2, 3), -9.0), np.ones(2), np.zeros(2, dtype=bool))
    im.observe(np.full((2, 3), 9.0), np.ones(2), np.zeros(2, dtype=bool))
    obs = rng.normal(0, 0.5, (2, 4, 3)).astype(np.float32)
    actions = rng.integers(2, size=(2, 4))
    nxt, _, terminal = im.imagine(model, obs, actions)
    for t in range(2):
        for b in range(4):
            want = model.predict(np.repeat(obs[t, b][None], 2, axis=0), np.repeat(actions[t, b], 2))[t]
            np.testing.assert_allclose(nxt[t, b], want, rtol=1e-6)
    assert not terminal.any()


def _flat(learner, trial):
    return torch.cat([p.detach()[trial].flatten() for p in learner.policy.online.parameters()])


def test_a_dream_moves_only_the_trials_in_a_new_context():
    config = make_config("capa", {"learning_starts": "8", "train_every": "1", "dyna_after": "5"})
    learner = make_learner("capa", config, 3, 4, 2, seed=0)
    rng = np.random.default_rng(1)
    no = np.zeros(3, dtype=bool)
    obs = rng.normal(0, 0.05, (3, 4)).astype(np.float32)
    for _ in range(20):
        nxt = (obs + rng.normal(0, 0.01, (3, 4))).astype(np.float32)
        actions = learner.act(obs)
        learner.observe(obs, actions, np.ones(3), nxt, no, no)
        obs = nxt
    learner.model.refit()
    learner.novel[:] = [True, False, False]  # trial 0 started a new context; 1 and 2 did not
    learner.in_context[:] = 20
    before = [_flat(learner, t) for t in range(3)]
    learner._dream(learner.novel.copy())
    assert learner.dreamt.tolist() == [1, 0, 0]
    assert not torch.equal(_flat(learner, 0), before[0])
    assert torch.equal(_flat(learner, 1), before[1]) and torch.equal(_flat(learner, 2), before[2])


def test_dreams_happen_only_in_a_new_context_after_enough_real_steps():
    config = make_config("capa", {"learning_starts": "4", "train_every": "1", "dyna_after": "10", "dyna_updates": "2"})
    learner = make_learner("capa", config, 2, 4, 2, seed=0)
    rng = np.random.default_rng(2)
    no = np.zeros(2, dtype=bool)

    def feed(steps):
        obs = rng.normal(0, 0.05, (2, 4)).astype(np.float32)
        for _ in range(steps):
            learner.act(obs)
            nxt = (obs + rng.normal(0, 0.01, (2, 4))).astype(np.float32)
            learner.observe(obs, learner._labels, np.ones(2), nxt, no, no)
            obs = nxt

    feed(30)
    assert learner.dreamt.tolist() == [0, 0]  # known context: no dreaming
    learner.novel[1], learner.in_context[1] = True, 0
    feed(10)
    assert learner.dreamt.tolist() == [0, 0]  # not yet dyna_after real steps in the new context
    assert learner.in_context[1] == 10
    feed(5)
    assert learner.dreamt[0] == 0 and learner.dreamt[1] == 2 * 5  # two dreams per policy update

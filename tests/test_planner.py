"""Acting by the forward model where a new context's inherited policy does not cope
(`capa.rl.agent.planner`): the search, its judge, and where the learner uses it."""

import itertools

import numpy as np

from capa.rl.aba import report, sailon
from capa.rl.agent.forward import ForwardModel, predict_rows
from capa.rl.agent.planner import Centres, PlannerRecord, balance, plan
from capa.rl.agent.search import Explanation
from capa.rl.agent.sensors import Sensors
from capa.rl.envs.cartpole_aba import CartPoleABA
from capa.rl.learners import make_config, make_learner


def test_the_planner_steers_towards_the_middle_of_the_survived_envelope():
    # One reading, features [1, s, s^2]: action 0 moves it by -0.1, action 1 by +0.1.
    weights = np.zeros((1, 2, 3, 1))
    weights[0, 0, 0, 0], weights[0, 1, 0, 0] = -0.1, 0.1
    weights = np.repeat(weights, 3, axis=0)
    obs = np.array([[1.0], [-1.0], [1.0]])
    lo = np.array([[-2.0], [-2.0], [0.0]])
    hi = np.array([[2.0], [2.0], [4.0]])  # the third's middle is 2: from 1 it goes up
    assert plan(weights, obs, lo, hi, horizon=3, beam=64).tolist() == [0, 1, 1]


def test_a_held_reading_costs_nothing_and_an_unseen_envelope_is_no_goal():
    weights = np.zeros((1, 2, 6, 2))  # two readings; action 1 moves reading 0 by +0.1
    weights[0, 1, 0, 0] = 0.1
    obs = np.array([[-1.0, 5.0]])
    # reading 1 never varied (lo == hi) and sits far from it: only reading 0 decides
    assert plan(weights, obs, np.array([[-2.0, 0.0]]), np.array([[2.0, 0.0]]), 2, 64).tolist() == [1]
    assert plan(weights, obs, np.full((1, 2), np.inf), np.full((1, 2), -np.inf), 2, 64).tolist() == [0]  # all equal


def _brute_force(weights, obs, lo, hi, horizon):
    """Every action sequence rolled out one by one: the first action of the cheapest."""
    middle, half = (lo + hi) / 2, (hi - lo) / 2
    best = []
    for n in range(len(obs)):
        costs = {}
        for seq in itertools.product(range(weights.shape[1]), repeat=horizon):
            s, cost = obs[n : n + 1].astype(np.float64), 0.0
            for a in seq:
                s = predict_rows(s, weights[n, a][None])
                cost += float((((s - middle[n]) / half[n]) ** 2).sum())
            costs[seq] = cost
        best.append(min(costs, key=costs.get)[0])
    return best


def test_the_tree_search_is_every_sequence_rolled_out_when_the_beam_holds_them_all():
    rng = np.random.default_rng(3)
    weights = rng.normal(0, 0.05, (6, 2, 15, 4))
    obs = rng.normal(0, 0.3, (6, 4))
    lo, hi = np.full((6, 4), -1.0), np.full((6, 4), 1.0)
    assert plan(weights, obs, lo, hi, horizon=5, beam=64).tolist() == _brute_force(weights, obs, lo, hi, 5)
    three = rng.normal(0, 0.01, (4, 3, 15, 4))  # three actions (ONA's zero push)
    assert plan(three, obs[:4], lo[:4], hi[:4], 3, 64).tolist() == _brute_force(three, obs[:4], lo[:4], hi[:4], 3)


def _random_transitions(env, n, rng):
    out, (obs, _) = [], env.reset(seed=int(rng.integers(1 << 30)))
    for _ in range(n):
        action = int(rng.integers(2))
        nxt, _, terminated, truncated, _ = env.step(action)
        out.append((obs, action, nxt, terminated))
        obs = nxt
        if terminated or truncated:
            obs, _ = env.reset(seed=int(rng.integers(1 << 30)))
    return out


def test_a_model_of_400_random_pushes_balances_a_pole_under_changes_the_policy_never_saw():
    # The envelope as a learner's A1 leaves it: readings survived over 20 000 steps (the cart's
    # within about a metre). From 5 000 random steps the cart's was half as wide, and its cost
    # outweighed the pole's: the long pole fell in 72-167 steps.
    rng = np.random.default_rng(0)
    survived = np.array([n for _, _, n, end in _random_transitions(CartPoleABA(), 20_000, rng) if not end])
    lo, hi = survived.min(axis=0)[None], survived.max(axis=0)[None]
    for change in ("gravity=3.3", "length=2.3", "force_right=0.13"):
        env = CartPoleABA(change=change, changed=True)
        model = ForwardModel(1, 4, 2)
        for obs, action, nxt, _ in _random_transitions(env, 400, rng):
            model.add(obs[None], np.array([action]), nxt[None])
        model.refit()
        lengths = []
        for epoch in range(5):
            obs, _ = env.reset(seed=100 + epoch)
            steps = 0
            for steps in range(1, 201):  # noqa: B007 - the epoch's length is what the loop leaves
                obs, _, terminated, _, _ = env.step(int(plan(model.weights, obs[None], lo, hi, 12, 64)[0]))
                if terminated:
                    break
            lengths.append(steps)
        assert np.mean(lengths) >= 170, (change, lengths)  # random pushes: about 20 steps


def _linear_cart_pole(offset: float, push: tuple[float, float]) -> np.ndarray:
    """Weights (1, 2, 15, 4) of a linearised cart-pole read with the angle `offset` rad high:
    x' = x + 0.02 v, v' = v + 0.02 (F - 0.7 theta), theta' = theta + 0.02 w,
    w' = w + 0.02 (15.8 theta - 1.5 F), theta the true angle (reading - offset), F = push[a]."""
    weights = np.zeros((1, 2, 15, 4))
    for a, force in enumerate(push):
        w = weights[0, a]
        w[2, 0] = w[4, 2] = 0.02  # features: 0 the constant, 1-4 the readings x, v, theta, w
        w[0, 1], w[3, 1] = 0.02 * (force + 0.7 * offset), -0.02 * 0.7
        w[0, 3], w[3, 3] = 0.02 * (-15.8 * offset - 1.5 * force), 0.02 * 15.8
    return weights


def test_the_balance_point_is_the_true_upright_at_rest_in_the_readings_as_read():
    # By hand: at rest (v = w = 0) the pushes must cancel, p F0 + (1 - p) F1 = 0, so with F =
    # -10 and +5 the mixture is 1/3 left; then theta - offset = 0, whatever the readings' middle.
    weights = _linear_cart_pole(offset=0.123, push=(-10.0, 5.0))
    lo, hi = np.array([[-1.0, -1.5, -0.2, -2.0]]), np.array([[1.4, 1.5, 0.2, 2.0]])
    centre = balance(weights, np.zeros((1, 4)), lo, hi)[0]
    # the cart's position is nothing's cause: it stays at the envelope's middle
    assert np.allclose(centre, [0.2, 0.0, 0.123, 0.0], atol=1e-9)
    # a held reading keeps its value, and only the varied ones move
    held_lo, held_hi = lo.copy(), hi.copy()
    held_lo[0, 0] = held_hi[0, 0] = 0.7
    assert np.allclose(balance(weights, np.array([[0.7, 0, 0, 0]]), held_lo, held_hi)[0], [0.7, 0, 0.123, 0])


def test_where_no_mixture_holds_the_state_still_the_middle_is_the_centre():
    weights = _linear_cart_pole(offset=0.0, push=(4.0, 5.0))  # both push right: no rest anywhere
    lo, hi = np.array([[-1.0, -1.5, -0.2, -2.0]]), np.array([[1.4, 1.5, 0.2, 2.0]])
    assert np.allclose(balance(weights, np.zeros((1, 4)), lo, hi), (lo + hi) / 2)
    far = _linear_cart_pole(offset=0.9, push=(-10.0, 10.0))  # upright 0.9 rad up: beyond 2 half-widths
    assert np.allclose(balance(far, np.zeros((1, 4)), lo, hi), (lo + hi) / 2)


def test_the_centres_are_found_again_only_when_a_model_changes():
    weights = np.repeat(_linear_cart_pole(offset=0.05, push=(-10.0, 10.0)), 2, axis=0)
    lo, hi = np.full((2, 4), -1.0), np.full((2, 4), 1.0)
    centres, rows = Centres(weights.shape), np.arange(2)
    assert np.allclose(centres.get(rows, weights, np.zeros((2, 4)), lo, hi)[:, 2], 0.05)
    centres.value[1, 2] = 9.0  # marked: a second call with the same weights must not search again
    assert centres.get(rows, weights, np.zeros((2, 4)), lo, hi)[1, 2] == 9.0
    weights[1] = _linear_cart_pole(offset=-0.1, push=(-10.0, 10.0))[0]
    assert np.allclose(centres.get(rows, weights, np.zeros((2, 4)), lo, hi)[:, 2], [0.05, -0.1])


def test_a_planner_centred_on_the_balance_point_copes_with_an_offset_no_probe_corrected():
    # The angle read 0.123 rad high beside friction: the case of draw 7136 whose offset the
    # search could not find. Centred on the envelope's middle the planner leans the pole and the
    # cart runs off the track (56 steps an epoch); on the model's balance point it balances.
    rng = np.random.default_rng(0)
    survived = np.array([n for _, _, n, end in _random_transitions(CartPoleABA(), 20_000, rng) if not end])
    lo, hi = survived.min(axis=0)[None], survived.max(axis=0)[None]
    env = CartPoleABA(change="offset=0.123+friction=0.123", changed=True)
    model = ForwardModel(1, 4, 2)
    for obs, action, nxt, _ in _random_transitions(env, 400, rng):
        model.add(obs[None], np.array([action]), nxt[None])
    model.refit()
    centre = balance(model.weights, np.zeros((1, 4)), lo, hi)
    assert abs(centre[0, 2] - 0.123) < 0.01
    means = []
    for target in (None, centre):
        lengths = []
        for epoch in range(3):
            obs, _ = env.reset(seed=100 + epoch)
            steps = 0
            for steps in range(1, 201):  # noqa: B007 - the epoch's length is what the loop leaves
                obs, _, terminated, _, _ = env.step(int(plan(model.weights, obs[None], lo, hi, 12, 64, target)[0]))
                if terminated:
                    break
            lengths.append(steps)
        means.append(np.mean(lengths))
    assert means[0] < 100 and means[1] >= 190, means


def test_a_planner_that_does_not_cope_is_dropped_after_its_judged_epochs():
    record = PlannerRecord(trials=3, judge=4)
    planned = np.array([True, True, False])
    done = np.ones(3, dtype=bool)
    outcomes = [[True, False, True], [True, False, False], [False, False, False], [True, False, True]]
    dropped = [record.end_epochs(planned, done, np.array(full)).tolist() for full in outcomes]
    # trial 0 ran 3 of 4 to the limit: kept; trial 1 none: dropped at its 4th; trial 2 never planned
    assert dropped == [[False] * 3] * 3 + [[False, True, False]]
    assert record.dropped.tolist() == [False, True, False]
    record.end_epochs(planned, done, np.zeros(3, dtype=bool))  # judged once: a 5th epoch decides nothing
    assert record.dropped.tolist() == [False, True, False]
    record.reset(1)
    assert record.dropped.tolist() == [False, False, False] and record.epochs[1] == 0


def test_a_new_context_whose_policy_fails_plans_and_a_reload_stops_it():
    config = make_config("capa", {"plan_after": "30"})
    learner = make_learner("capa", config, 2, 4, 2, seed=0)
    rng = np.random.default_rng(4)
    no = np.zeros(2, dtype=bool)

    def feed(steps):
        obs = rng.normal(0, 0.05, (2, 4)).astype(np.float32)
        for _ in range(steps):
            actions = learner.act(obs)
            nxt = (obs + rng.normal(0, 0.01, (2, 4)) + 0.01 * (actions[:, None] - 0.5)).astype(np.float32)
            learner.observe(obs, actions, np.ones(2), nxt, no, no)
            obs = nxt
        return obs

    feed(50)
    learner.library[0].append(learner._snapshot(0))  # context 0: what trial 0 knew
    learner.context[0] = 0
    learner._start_new(0, Explanation(0, 0, Sensors.identity(4), 1.0))  # its policy does not cope
    assert learner.planning.tolist() == [True, False]
    obs = feed(200)
    learner.model.refit()
    seen = learner._read(obs)
    lo, hi = learner.imagination.lo[:1], learner.imagination.hi[:1]
    centre = balance(learner.model.weights[:1], seen[:1], lo, hi)
    planned = plan(learner.model.weights[:1], seen[:1], lo, hi, 12, 64, centre)
    assert learner._planned().tolist() == [True, False]
    assert any(e["event"] == "plan" and e["trial"] == 0 for e in learner.events)
    assert not any(e["event"] == "plan" and e["trial"] == 1 for e in learner.events)
    actions = learner.act(obs)
    assert actions[0] == planned[0]
    learner._adopt(0, Explanation(0, 0, Sensors.identity(4), 1.0))  # back to the context that did not plan
    assert learner.planning.tolist() == [False, False]


def test_the_planners_events_are_no_decision_and_the_report_says_what_they_mean():
    events = [
        {"step": 401, "event": "alarm"},
        {"step": 405, "event": "plan", "planner": "acts"},  # a reloaded context that plans
        {"step": 421, "event": "new"},
        {"step": 700, "event": "plan", "planner": "dropped"},
    ]
    run = {
        "reports_events": True,
        "trials": 1,
        "events": [events],
        "epoch_steps": {"A1": [[200, 200]], "B": [[100, 100, 200, 200]], "A2": [[]]},
        "start_step": {"A1": [0], "B": [400], "A2": [None]},
    }
    assert sailon.trial_detection(run, 0, "B")["decision"] == "new"
    said = [(d["decision"], d["explanation"]) for d in report.decisions(run)]
    assert said == [
        ("plan", "acting by the planner"),
        ("new", "a new context, its policy from context None"),
        ("plan", "the planner did not cope: the policy acts"),
    ]


def _slow_change_in_trial_0():
    """Two settled trials; trial 0 starts a context for a change while its policy copes (a slow change's)."""
    learner = make_learner("capa", make_config("capa", {}), 2, 4, 2, seed=0)
    learner.library[0].append(learner._snapshot(0))
    learner.context[0] = 0
    learner.coping.resettle(0)
    learner.coping.resettle(1)
    learner._start_new(0, Explanation(0, 0, Sensors.identity(4), 1.0))  # a slow change, the policy coping
    return learner


def test_a_made_context_plans_once_its_policy_stops_coping_and_the_first_context_never_does():
    learner = _slow_change_in_trial_0()
    assert learner.planning.tolist() == [False, False] and learner.made.tolist() == [True, False]
    falls = np.ones(2, dtype=bool)
    for _ in range(10):  # both policies fall every epoch from now
        learner._track_outcomes(falls, ~falls)
    assert learner.planning.tolist() == [True, False]
    assert learner._snapshot(0).made and learner._snapshot(0).planned and not learner._snapshot(1).made


def test_a_made_context_is_held_to_two_falls_in_twenty_epochs_the_first_to_half():
    learner = _slow_change_in_trial_0()
    fell, full = np.ones(2, dtype=bool), np.zeros(2, dtype=bool)
    for epoch in range(20):  # both fall one epoch in ten: 181-194 steps a mean, never the rule
        one = fell if epoch % 10 == 9 else full
        learner._track_outcomes(one, ~one)
        if epoch == 9:
            assert learner.settled.tolist() == [True, True]  # one fall: both still cope
    assert learner.settled.tolist() == [False, True]  # the made context's second fall: it does not
    assert learner.planning.tolist() == [True, False]


def test_a_policy_that_does_not_cope_under_noise_hands_over_to_the_planner_until_the_noise_falls():
    learner = make_learner("capa", make_config("capa", {}), 3, 4, 2, seed=0)
    learner.coping.resettle(2)  # trial 2 copes under the noise: its policy acts
    for t in (0, 2):
        learner.detector.raise_noise(t, np.full(4, 9.0))
    fell = np.array([True, True, False])
    learner._track_outcomes(fell, ~fell)  # trial 1 does not cope either, but in a quiet world
    assert learner.planning.tolist() == [True, False, False]
    assert not learner._snapshot(0).planned  # a context stored now does not plan when it is reloaded
    learner._noise_fell(0)
    assert learner.planning.tolist() == [False, False, False]
    learner._track_outcomes(fell, ~fell)
    assert learner.planning.tolist() == [False, False, False]  # quiet again: the policy's to cope
    # Under the noise a settled policy that falls twice in twenty epochs hands over, and still
    # copes by the half bar (its weights stay as they were; one of draw 7136's fell 3 epochs in
    # 10 for 290 epochs, settled)
    full = np.zeros(3, dtype=bool)
    learner._track_outcomes(np.array([False, False, True]), full)
    assert learner.settled[2] and not learner.planning[2]
    learner._track_outcomes(np.array([False, False, True]), full)
    assert learner.settled[2] and learner.planning[2]

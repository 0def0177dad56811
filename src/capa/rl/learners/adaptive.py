"""`capa`: a novelty-aware learner - it predicts, notices when its predictions fail, and
reloads or relabels what it knew before learning anew (issue 6; seed 001's closing list).

Per trial it keeps a forward model of the environment (`ForwardModel`, learned from its own
transitions) and a policy (a double DQN, `DDQNConfig`'s defaults), acting in its own action
labels u; the environment gets pi[u], pi a permutation (the identity at first).
- The detector (`ErrorDetector`) is calibrated on the model's own errors after `warmup` steps,
  so noise the agent has lived with raises no alarm.
- On an alarm the trial probes: `probe` more transitions, the policy acting as before. Then every
  stored context - and the current one - is scored on them under every permutation of the
  actions. If the best predicts within its own calibrated threshold, or `explain_ratio` times
  better than the mapping that failed, the trial switches to it (A2 is A1 again: reload; B is
  A1 with its actions relabelled: remap) and keeps learning there. A gain or bias fitted to
  the probe is adopted only once it predicts the `probe` transitions after it as well. If the
  best is what the agent already had and within `tolerance` times its threshold, the alarm
  was false and the threshold widens to the probe's surprise.
- Otherwise a new context starts: the old one is stored, the model learns from nothing, the
  detector recalibrates, the policy starts from the best-explaining context's (read through a
  one-reading correction that cut the surprise `explain_ratio`-fold on the probe and the
  transitions after it: a sensor fault beside a dynamics change), and exploration
  is raised to `novelty_er` (off by default) - at once if the policy is failing, else when it
  starts to. Where the inherited policy does not cope there, the trial acts by looking ahead
  with the new context's model (`agent.planner`) while the policy learns from what it does.
- Noise on the readings is its own explanation (`agent.noise`): the detector widens for it and
  the model stops learning from noisy readings, and unlearns those the alarm came on (its last
  `window` transitions); a policy that does not cope under the noise hands over to the planner,
  which steers by that quiet model until the noise falls; when it falls, a policy that coped
  before it and has stopped coping since is put back as it was when the noise rose. Noise that
  comes with a relabelling (or rewiring, or delay) is that explanation with its readings noisier.
- A policy that keeps succeeding is left alone: once a trial's last `settle` epochs all ran to
  the time limit its policy stops updating, and starts again when fewer than half of its last
  `settle` epochs did (a DDQN that goes on fitting a solved task drifts away from it; what
  works is kept, as a context is, rather than overwritten).
- Inputs that never varied while the agent first learned are held at the value they had, for
  the policy and the forward model's features: nothing can have been learned from them, and a
  value never seen would make a network's output, or a regression's extrapolation, arbitrary
  (a phase signal, a sensor that was constant). The model still predicts that they stay as
  they are, so one that moves within an epoch is an error like any other.
Nothing here knows that the change is an inversion, or when it comes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING

import numpy as np
import torch

from capa.core.errors import InputError
from capa.rl.agent.contexts import Context, all_permutations
from capa.rl.agent.coping import Coping
from capa.rl.agent.decisions import Decisions
from capa.rl.agent.delay import NONE, ActionHistory
from capa.rl.agent.detector import DetectorConfig, ErrorDetector
from capa.rl.agent.dyna import Imagination
from capa.rl.agent.forward import ForwardModel
from capa.rl.agent.planner import Centres, PlannerRecord, plan
from capa.rl.agent.search import MAX_DELAY, Explanation
from capa.rl.agent.sensors import Sensors
from capa.rl.learners.base import LearnerDefaults
from capa.rl.learners.ddqn import DDQNConfig, DDQNLearner
from capa.rl.learners.streams import DREAM, TrialStreams
from capa.rl.nn.stacked import gather_rows

if TYPE_CHECKING:
    pass


@dataclass(frozen=True)
class AdaptiveConfig(DDQNConfig):
    warmup: int = 2_000  # steps the forward model learns before the detector calibrates
    calibration: int = 2_000  # steps of the model's errors the threshold is fitted on
    window: int = 10  # steps in the detector's moving mean
    margin: float = 3.0  # threshold = margin x the largest moving mean in calibration
    probe: int = 20  # transitions gathered after an alarm before deciding
    refit_every: int = 100  # steps between refits of the forward model
    # Least exploration rate when a new context starts and its policy does not cope; 0: the
    # policy's own schedule goes on, as DDQN's does. Lower did better at every rate tried: on
    # force_left=0.3 (10 trials, with dreams) B met the rule in 9/10 at 0.1, 7/10 at 0.2, 6/10
    # at 0.5; without dreams, on eight cases whose trials start new contexts, 0 against 0.1
    # never met B in fewer trials and had 2 harmful responses against 4 (docs/reproduction.md,
    # "No raised exploration").
    novelty_er: float = 0.0
    # A stored context explains the probe if it predicts it within its own threshold, or this
    # many times better than the current context and mapping that raised the alarm (a probe
    # after a change visits states the calibration never saw, where any model errs more).
    explain_ratio: float = 0.1
    settle: int = 10  # epochs: all at the time limit -> updates pause; under half -> resume
    # ... and while a change decided then waits, or was recorded harmless, this many falls in
    # the last 2 x settle epochs: the policy cannot live with it (coping.py says why)
    falls: int = 2
    # The context that raised the alarm is still the best explanation, but even after learning
    # from the probe it is this many times over its threshold on it: the world changed in a
    # way nothing stored explains (a new context).
    tolerance: float = 3.0
    # Re-learning with the model in a new context (capa.rl.agent.dyna): after this many real
    # transitions there, each policy update is followed by `dyna_updates` on imagined ones.
    # Off by default: one-step dreams, nearly all of them survived, inflate the value of the
    # action the real stream punishes; on draw 5281's force_right=0.164 three of ten trials'
    # policies collapsed to 8-step epochs 150-250 epochs into B; B met the rule in 2/10 with
    # one dream per update and 9/10 without (docs/reproduction.md, "Dyna off").
    dyna_after: int = 200
    dyna_updates: int = 0
    # Where a new context's inherited policy does not cope, or stops coping later (held to
    # `falls` in 2 x settle epochs there), the trial acts by looking ahead
    # `plan_horizon` steps with the context's forward model (capa.rl.agent.planner), once the
    # model has learned from `plan_after` transitions there; 0: the policy acts, as before.
    plan_horizon: int = 12
    plan_after: int = 200
    plan_beam: int = 64  # prefixes the planner's search keeps at each step ahead

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.plan_beam < 1:
            raise InputError(f"--set plan_beam={self.plan_beam}: the planner keeps at least one sequence")


class AdaptiveLearner(Decisions, LearnerDefaults):
    name = "capa"
    reports_events = True
    config: AdaptiveConfig

    def __init__(self, config: AdaptiveConfig, trials: int, obs_dim: int, n_actions: int, seeds: Sequence[int]) -> None:
        c = self.config = config
        self.trials, self.n_actions = trials, n_actions
        ddqn = {f.name: getattr(c, f.name) for f in fields(DDQNConfig)}
        self.policy = DDQNLearner(DDQNConfig(**ddqn), trials, obs_dim, n_actions, seeds)
        self.dreaming = TrialStreams(seeds, DREAM)  # only a dreaming trial draws from its stream
        self.model = ForwardModel(trials, obs_dim, n_actions, recent=c.window)
        self.imagination = Imagination(trials, obs_dim)
        self.dreamt = np.zeros(trials, dtype=np.int64)  # policy updates on imagined transitions
        # Whether the policy copes; a new context decided while it did waits there (`Coping`).
        self.coping = Coping(trials, c.settle, c.falls)
        self.detector = ErrorDetector(
            DetectorConfig(window=c.window, calibration=c.calibration, margin=c.margin), trials, obs_dim
        )
        self.perms = all_permutations(n_actions)
        self.perm = np.tile(np.arange(n_actions), (trials, 1))  # label u -> env action
        self.library: list[list[Context]] = [[] for _ in range(trials)]
        self.context = np.full(trials, -1)  # index into library, -1: not stored yet
        self.in_context = np.zeros(trials, dtype=np.int64)  # steps in the current context
        self.probing: list[list[tuple]] = [[] for _ in range(trials)]
        self.is_probing = np.zeros(trials, dtype=bool)
        self.probe_len = np.full(trials, c.probe)  # shorter after a false alarm
        # A sensor correction fitted on a probe, waiting to be scored on the transitions after it.
        self.fitted: list[tuple[Explanation, int] | None] = [None] * trials
        # The context as it was when noise rose on its readings, until the noise falls.
        self.before_noise: list[Context | None] = [None] * trials
        self.events: list[dict] = []  # alarms and decisions, for the report
        self.steps = 0
        self._labels = np.zeros(trials, dtype=np.int64)
        self.novel = np.zeros(trials, dtype=bool)  # in a new context whose policy has not settled
        self.made = np.zeros(trials, dtype=bool)  # in a context made when nothing stored explained a change
        self.planning = np.zeros(trials, dtype=bool)  # ... whose inherited policy did not cope there
        self.plan_acted = np.zeros(trials, dtype=bool)  # the planner chose the last action
        self.plans = PlannerRecord(trials, c.settle)
        self.centres = Centres(self.model.weights.shape)  # where the planner steers each trial
        self.obs_lo = np.full((trials, obs_dim), np.inf)  # ranges the policy's inputs had
        self.obs_hi = np.full((trials, obs_dim), -np.inf)
        self.held = np.zeros((trials, obs_dim), dtype=bool)  # fixed once the first calibration ends
        self.held_value = np.zeros((trials, obs_dim), dtype=np.float32)
        self._held_fixed = np.zeros(trials, dtype=bool)
        # Per trial, the sensor map from the env's readings to the current context's coordinates.
        self.sensors = [Sensors.identity(obs_dim)] * trials
        self._s_order = np.tile(np.arange(obs_dim), (trials, 1))
        self._s_gain = np.ones((trials, obs_dim), dtype=np.float32)
        self._s_bias = np.zeros((trials, obs_dim), dtype=np.float32)
        self._rewired = False  # some trial's map is not the identity
        self.delay = np.zeros(trials, dtype=np.int64)  # steps each trial's actions take effect late
        self.history = ActionHistory(trials, MAX_DELAY)

    @property
    def settled(self) -> np.ndarray:
        """Trials whose policy copes (its updates paused)."""
        return self.coping.settled

    def _read(self, obs: np.ndarray) -> np.ndarray:
        """The readings in each trial's context coordinates (its sensor map applied)."""
        if not self._rewired:
            return obs
        return (np.take_along_axis(obs, self._s_order, axis=1) * self._s_gain + self._s_bias).astype(obs.dtype)

    def _set_sensors(self, t: int, sensors: Sensors) -> None:
        self.sensors[t] = sensors
        self._s_order[t], self._s_gain[t], self._s_bias[t] = sensors.order, sensors.gain, sensors.bias
        self._rewired = not all(s.is_identity for s in self.sensors)

    def _view(self, obs: np.ndarray) -> np.ndarray:
        """What the policy sees: inputs it never saw vary held at the value they had."""
        return np.where(self.held, self.held_value, obs) if self._held_fixed.any() else obs

    def act(self, obs: np.ndarray) -> np.ndarray:
        seen = self._view(self._read(obs))
        if self.delay.any():  # the action acts on the state `delay` steps ahead
            seen = self.history.ahead(self.model, seen, self.delay)
        self._labels = self.policy.act(seen)
        ready = self._planned()
        for t in np.flatnonzero(ready & ~self.plan_acted):
            self.events.append({"trial": int(t), "step": self.steps, "event": "plan", "planner": "acts"})
        self.plan_acted = ready
        if ready.any():
            c, rows = self.config, np.flatnonzero(ready)
            weights, lo, hi = self.model.weights[rows], self.imagination.lo[rows], self.imagination.hi[rows]
            centre = self.centres.get(rows, weights, seen[rows], lo, hi)
            self._labels[rows] = plan(weights, seen[rows], lo, hi, c.plan_horizon, c.plan_beam, centre)
        self.history.push(self._labels)
        return self.perm[np.arange(self.trials), self._labels]

    def _planned(self) -> np.ndarray:
        """Trials that act by the planner: in a context that plans, whose model has learned from
        `plan_after` transitions there and from twice as many per action as it has features."""
        if not self.config.plan_horizon or not self.planning.any():
            return np.zeros(self.trials, dtype=bool)
        learned = self.model.xtx[:, :, 0, 0].min(axis=1)  # the constant feature's sum: transitions
        return self.planning & (self.in_context >= self.config.plan_after) & (learned >= 2 * self.model.xtx.shape[-1])

    def observe(
        self,
        raw_obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        raw_next: np.ndarray,
        terminated: np.ndarray,
        truncated: np.ndarray,
    ) -> None:
        c = self.config
        # What moved the state: the label sent `delay` steps ago (none yet early in an epoch).
        applied = self.history.applied(self.delay) if self.delay.any() else self._labels
        acted = applied != NONE
        labels = np.where(acted, applied, self._labels)
        self.steps += 1
        obs, next_obs = self._read(raw_obs), self._read(raw_next)
        self._track_inputs(obs)
        seen, seen_after = self._view(obs), self._view(next_obs)
        self.imagination.observe(seen_after, rewards, terminated)
        self._policy_observe(seen, labels, rewards, seen_after, terminated, truncated)
        self._track_outcomes(terminated, truncated)
        # The model predicts the change of every input from the inputs that vary: a held input
        # is expected to stay as it was, and the error shows it if it moves within an epoch.
        seen_next = seen + (next_obs - obs)
        errors = seen_next - self.model.predict(seen, labels)
        learning = ~self.is_probing
        # Readings known to be noisier teach the model nothing (noise in a regression's inputs
        # bends its fit, and the noise's end could then not be seen): it waits for them to quiet.
        self.model.add(seen, labels, seen_next, learning & acted & ~self.detector.quiet)
        self.in_context[learning] += 1
        refit = learning & (self.in_context % c.refit_every == 0)
        self.model.refit(refit)
        ready = learning & (self.in_context > c.warmup)
        alarms = self.detector.update(errors, ready & acted)
        for t in np.flatnonzero(alarms):
            self.is_probing[t] = True
            self.events.append({"trial": int(t), "step": self.steps, "event": "alarm"})
        for t in np.flatnonzero(self.detector.fell & ~self.is_probing):
            self._noise_fell(int(t))
        for t in np.flatnonzero(self.is_probing):
            self.probing[t].append((raw_obs[t].copy(), int(actions[t]), raw_next[t].copy()))
            if len(self.probing[t]) >= self.probe_len[t]:
                self._decide(int(t))
        self.history.reset(terminated | truncated)

    def _noise_fell(self, t: int) -> None:
        """The readings fit their quiet variances again: the noise that rose is gone, and the
        world is the one the trial knew before it. A policy that coped then and has stopped
        coping since (it went on learning from noisy readings) is put back as it was when the
        noise rose: on draw 5281 two trials' noise-trained policies took 256 and 234 epochs to
        meet the rule in A2 (DDQN 228 and 224); put back, every trial met it at the window."""
        self.detector.lower_noise(t)
        before, self.before_noise[t] = self.before_noise[t], None
        if not self.made[t]:  # it planned for the noise, if at all: the policy acts again
            self.planning[t] = False
            self.plans.reset(t)
        event = {"trial": t, "step": self.steps, "event": "noise", "noise": "fell", "context": int(self.context[t])}
        if before is not None and before.settled and not self.settled[t]:
            self._load(t, before)
            self.coping.resettle(t)
            event["policy"] = "from before the noise"
        self.events += [{"trial": t, "step": self.steps, "event": "alarm"}, event]

    def _track_inputs(self, obs: np.ndarray) -> None:
        learning = ~self._held_fixed
        if learning.any():
            self.obs_lo[learning] = np.minimum(self.obs_lo[learning], obs[learning])
            self.obs_hi[learning] = np.maximum(self.obs_hi[learning], obs[learning])
            fix = learning & self.detector.calibrated
            if fix.any():  # the first context is known: what never varied in it stays held
                self.held[fix] = self.obs_hi[fix] == self.obs_lo[fix]
                self.held_value[fix] = self.obs_lo[fix]
                self._held_fixed |= fix

    def _track_outcomes(self, terminated: np.ndarray, truncated: np.ndarray) -> None:
        if not (terminated | truncated).any():
            return
        failing, declared, events = self.coping.end_epochs(terminated, truncated, self.steps, strict=self.made)
        self.events += events
        for t in np.flatnonzero(self.plans.end_epochs(self.plan_acted, terminated | truncated, truncated)):
            self.planning[t] = False
            self.events.append({"trial": int(t), "step": self.steps, "event": "plan", "planner": "dropped"})
        # Explore more where a new context's inherited policy stopped coping, or a change that
        # waited on the policy is declared now.
        explore = (failing & self.novel) | declared
        self.policy.er[explore] = np.maximum(self.policy.er[explore], self.config.novelty_er)
        # The planner acts where a made context's policy stops coping: whether the change was
        # declared so (it waited on the policy), or came on slowly and its policy copes no more.
        # And where noise rose and the policy does not cope with it - not settled when an epoch
        # ends, or settled but fallen in `falls` of its last 2 x settle epochs (under noise of
        # 0.06 one of draw 7136's settled policies fell 3-4 epochs in ten for 290 epochs) -
        # the model, which learns nothing from noisy readings, still knows the world under it.
        # (Holding such a policy to `falls` as coping does in a made context - it stops coping,
        # learns, and probes - took draw 7136's noise of 0.091 from B 9/10 to 2/10.)
        shaky = ~self.settled | (self.coping.falls_remembered() >= self.config.falls)
        noisy = self.detector.quiet & (terminated | truncated) & shaky
        self.planning |= (((failing | declared) & self.made) | noisy) & ~self.plans.dropped
        self.novel = (self.novel | declared) & ~self.settled
        # A policy that stopped coping is a sign of change the detector may not see (a model
        # that learnt friction errs as much without it): the trial probes as after an alarm,
        # so a stored context that explains the world now is found (A2 after a small change).
        look = failing & ~self.is_probing & self.detector.calibrated & (self.in_context > self.config.warmup)
        for t in np.flatnonzero(look):
            self.is_probing[t] = True
            self.events.append({"trial": int(t), "step": self.steps, "event": "alarm", "cause": "not coping"})

    def _policy_observe(
        self,
        obs: np.ndarray,
        labels: np.ndarray,
        rewards: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray,
        truncated: np.ndarray,
    ) -> None:
        """The inner policy learns from the transition; settled trials' weights stay as they were."""
        p, pc = self.policy, self.policy.config
        s = p.steps + 1
        changes = (s >= pc.learning_starts and s % pc.train_every == 0) or s % pc.target_every == 0
        rows = np.flatnonzero(self.settled) if changes else np.zeros(0, dtype=np.int64)
        if len(rows):
            params = [*p.online.parameters(), *p.target.parameters()]
            index = torch.from_numpy(np.asarray(rows, dtype=np.int64))
            kept = [q.detach()[index].clone() for q in params]
        p.observe(obs, labels, rewards, next_obs, terminated, truncated)
        if s >= pc.learning_starts and s % pc.train_every == 0:
            dreaming = self.novel & ~self.settled & ~self.is_probing & (self.in_context >= self.config.dyna_after)
            for _ in range(self.config.dyna_updates if dreaming.any() else 0):
                self._dream(dreaming)
        if len(rows):
            with torch.no_grad():
                for q, k in zip(params, kept):
                    q[index] = k

    def _dream(self, rows: np.ndarray) -> None:
        """One policy update on imagined transitions for the trials in `rows`: states visited in
        the current context, random actions, the forward model's next states. Other trials'
        weights are put back (their gradient is zero, but Adam's momentum would move them)."""
        p = self.policy
        shape = (self.trials, p.config.batch)
        recent = np.clip(np.minimum(self.in_context, p.size), 1, None)
        who = np.flatnonzero(rows)
        back = np.ones(shape, dtype=np.int64)  # the others' rows are computed, weighted 0
        back[who] = 1 + self.dreaming.integers(recent[who], p.config.batch, rows=who)
        obs = p.transitions(gather_rows(p.replay, torch.from_numpy((p.cursor - back) % p.config.buffer), p._rows))[0]
        chosen = np.zeros(shape, dtype=np.int64)
        chosen[who] = self.dreaming.integers(self.n_actions, p.config.batch, rows=who)
        actions = torch.from_numpy(chosen)
        nxt, reward, terminal = self.imagination.imagine(self.model, obs.numpy(), actions.numpy())
        params = list(p.online.parameters())
        others = torch.from_numpy(np.flatnonzero(~rows))
        kept = [q.detach()[others].clone() for q in params]
        p.learn(
            obs,
            actions,
            torch.from_numpy(reward),
            torch.from_numpy(nxt),
            torch.from_numpy(terminal),
            weight=torch.from_numpy(rows.astype(np.float32)),
        )
        with torch.no_grad():
            for q, k in zip(params, kept):
                q[others] = k
        self.dreamt += rows

    def retire(self, trials: np.ndarray) -> None:
        self.policy.retire(trials)  # finished trials' policies are no longer trained

    def end_epoch(self, done: np.ndarray) -> None:
        self.policy.end_epoch(done)

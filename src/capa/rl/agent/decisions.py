"""What the capa learner decides after a probe (`Decisions._decide`), and the contexts it
keeps: a mixin of `capa.rl.learners.adaptive.AdaptiveLearner`, which holds the state named
below (its docstring says what each decision means)."""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING, Protocol

import numpy as np
import torch

from capa.rl.agent import noise
from capa.rl.agent.contexts import Context, absorbed_surprise
from capa.rl.agent.forward import jacobians, predict_rows
from capa.rl.agent.search import MAX_ALTERED, Explanation, Probe, complexity, refine, search
from capa.rl.agent.sensors import readings, surprises

if TYPE_CHECKING:
    from capa.rl.agent.coping import Coping
    from capa.rl.agent.detector import ErrorDetector
    from capa.rl.agent.forward import ForwardModel
    from capa.rl.agent.planner import PlannerRecord
    from capa.rl.agent.sensors import Hold, Sensors
    from capa.rl.learners.ddqn import DDQNLearner

MIN_PROBE = 10  # transitions: the shortest probe, after a false alarm
NOISY_CANDIDATES = 24  # simplest explanations of a probe tried with noise on the readings
NOISY_GAIN = 0.5  # ... one of which must halve the mean squared error of some reading
NOISY_SLACK = 1.5  # ... and raise none's more than this (noise erring alike either way)


class DecisionSettings(Protocol):
    """The settings a decision reads (`capa.rl.learners.adaptive.AdaptiveConfig` documents them)."""

    @property
    def probe(self) -> int: ...
    @property
    def explain_ratio(self) -> float: ...
    @property
    def tolerance(self) -> float: ...
    @property
    def novelty_er(self) -> float: ...


class Decisions:
    config: DecisionSettings
    trials: int
    steps: int
    policy: DDQNLearner
    model: ForwardModel
    detector: ErrorDetector
    coping: Coping
    perms: np.ndarray
    perm: np.ndarray
    library: list[list[Context]]
    context: np.ndarray
    in_context: np.ndarray
    probing: list[list[tuple]]
    is_probing: np.ndarray
    probe_len: np.ndarray
    fitted: list[tuple[Explanation, int] | None]
    before_noise: list[Context | None]
    events: list[dict]
    novel: np.ndarray
    made: np.ndarray
    planning: np.ndarray
    plans: PlannerRecord
    held: np.ndarray
    held_value: np.ndarray
    _held_fixed: np.ndarray
    sensors: list[Sensors]
    delay: np.ndarray

    @property
    def settled(self) -> np.ndarray:
        raise NotImplementedError

    def _set_sensors(self, t: int, sensors: Sensors) -> None:
        raise NotImplementedError

    def _snapshot(self, t: int) -> Context:
        params = [*self.policy.online.parameters(), *self.policy.target.parameters()]
        return Context(
            weights=self.model.weights[t].copy(),
            xtx=self.model.xtx[t].copy(),
            xty=self.model.xty[t].copy(),
            variance=self.detector.variance[t].copy(),
            threshold=float(self.detector.threshold[t]),
            policy=[p.detach()[t].clone() for p in params],
            settled=bool(self.settled[t]),
            made=bool(self.made[t]),
            planned=bool(self.planning[t] and self.made[t]),  # planning for noise ends with it
        )

    def _load(self, t: int, ctx: Context) -> None:
        self.model.set_stats(t, ctx.weights, ctx.xtx, ctx.xty)
        self.made[t], self.planning[t] = ctx.made, ctx.planned
        self.plans.reset(t)
        params = [*self.policy.online.parameters(), *self.policy.target.parameters()]
        with torch.no_grad():
            for p, saved in zip(params, ctx.policy):
                p[t].copy_(saved)

    def _decide(self, t: int) -> None:
        """Explain the probe: the raw readings (o, a, o') under every stored context, action
        relabelling, rewiring of the suspect sensors and action delay (`search.search`), then
        with a fitted gain and bias per suspect reading (`search.refine`) if none explains them."""
        probe = Probe(*(np.array(x) for x in zip(*self.probing[t])))
        self.probing[t], self.is_probing[t] = [], False
        pending, self.fitted[t] = self.fitted[t], None
        current = self._snapshot(t)
        if self.context[t] < 0:
            self.library[t].append(current)
            self.context[t] = len(self.library[t]) - 1
        else:
            self.library[t][self.context[t]] = current
        library, c = self.library[t], self.config
        gradual = False
        rise: np.ndarray | None = None  # how much noisier the readings got, if noise is (part of) the explanation
        hold = (self.held[t], self.held_value[t].astype(np.float64)) if self._held_fixed[t] else None
        free = ~self.held[t] if self._held_fixed[t] else np.ones(self.held.shape[1], dtype=bool)
        mapping = int(np.flatnonzero((self.perms == self.perm[t]).all(axis=1))[0])
        obs, labels, next_obs = probe.part(self.perm[t], probe.scorable(int(self.delay[t])))
        failing = float(surprises(current.weights, current.variance, labels, obs, next_obs, [self.sensors[t]], hold)[0])
        now = Explanation(int(self.context[t]), mapping, self.sensors[t], failing, int(self.delay[t]))
        best, others, dims = search(library, probe, self.perms, now, free, hold, keep=1 / c.explain_ratio)

        def explains(e: Explanation) -> bool:
            return e.surprise <= library[e.context].threshold or e.surprise <= c.explain_ratio * failing

        def same(e: Explanation) -> bool:
            return e.key() == now.key()

        seen, seen_next = (r[0] for r in readings([self.sensors[t]], obs, next_obs, hold))
        absorbed = absorbed_surprise(current, seen, labels, seen_next, self.model.ridge)
        if same(best) and absorbed <= c.tolerance * self.detector.threshold[t]:
            # What the agent had still explains the probe best, and once it learns from the
            # probe, well: a false alarm (exploration reached states the calibration never
            # saw). The threshold rises to the probe's surprise, if it was above (not a
            # recalibration, which a change arriving meanwhile would poison), within a cap; the
            # next probe is shorter. Dismissed alarms that keep coming add up (the detector's
            # CUSUM): once they do, in a trial whose policy had settled, it is a change that
            # came on slowly, and a new context learns the dynamics as they are now.
            kind = "false alarm"
            self.probe_len[t] = max(c.probe // 2, MIN_PROBE)
            if self.detector.dismiss(t, best.surprise) and self.settled[t]:
                kind = "new"
                gradual = True
                self._start_new(t, now)
        else:
            # A one-reading correction that explains most of the change but not all of it: a
            # sensor fault beside a change of the dynamics, which a new context reads through.
            partial: Explanation | None = None
            if not explains(best):
                # A fitted correction must predict the probe within the context's own threshold
                # (a fit can always lower a surprise by some factor), and then the transitions
                # that follow, which it was not fitted on: a short probe of a changed gravity
                # is fitted by a bias on the pole's angle, of one sign on one probe and of the
                # other on the next, and a policy shown angles shifted so is harmed. A partial
                # one must cut the surprise `explain_ratio`-fold on both, and alter one reading:
                # two gains, on the angle and its rate, imitate a longer pole (x2.3 cut the
                # surprise 30- to 400-fold on constructed probes, where one reading's correction
                # cut a pure dynamics change's 3.5-fold at most: a bias on the angle, gravity x3.3).
                enough = library[best.context].threshold

                def partly(fit: Explanation, surprise: float, failed: float) -> bool:
                    return _readings_changed(fit.sensors, now.sensors) == 1 and surprise <= c.explain_ratio * failed

                if pending is not None:
                    fit, fitted_on = pending
                    after = probe.after(fitted_on)
                    fresh = self._surprise(library, fit, after, hold)
                    if fresh <= enough:
                        best = replace(fit, surprise=fresh)
                    elif partly(fit, fresh, self._surprise(library, now, after, hold)):
                        partial = replace(fit, surprise=fresh)
                else:
                    args = (library, probe, self.perms, [best, *others], dims, enough, hold)
                    single = refine(*args, free=free, altered=(1,))
                    found = single
                    if single is not None and single.surprise > enough:
                        found = refine(*args, free=free, altered=(MAX_ALTERED,), start=single)
                        if found is None or found.surprise > enough:  # none explains it: one reading's may in part
                            found = single if partly(single, single.surprise, failing) else None
                    if found is not None and not same(found):
                        self.fitted[t] = (found, len(probe.obs))
                        self._probe_on(t, probe, len(probe.obs) + c.probe)
                        return
            explained = not same(best) and explains(best)
            errors = None if explained else self._errors(library, now, probe, hold)
            if errors is not None and not noise.telling(errors["follows"]) and len(probe.obs) < c.probe:
                # Nothing explains a short probe, and it is too short to tell noise from a
                # change: it goes on to full length (its transitions kept) before deciding.
                self._probe_on(t, probe, c.probe)
                return
            if errors is None:
                kind = self._adopt(t, best)
            elif partial is None and ((rise_now := noise.rise(**errors)) > 1.0).any() and absorbed > failing / 2:
                # Nothing explains the probe, noise on the readings would (`agent.noise`: the
                # current explanation, its readings noisier), and learning from the probe does
                # not explain it either (a model extrapolating into new states would absorb
                # them): the noise rose.
                kind, rise = "noise", rise_now
                current = self._unlearn_noisy(t)
                if not self.detector.quiet[t]:
                    self.before_noise[t] = current
                self.detector.raise_noise(t, rise)
                best = now
            elif partial is None and (noisy := self._noisy(library, [best, *others], now, errors, probe, hold)):
                # Another explanation leaves errors that noise on the readings explains: a
                # relabelling (or reload) with the readings noisier at once. Inverted pushes under
                # noise of 0.05: the noise dwarfs what the relabelling explains, every trial
                # started a new context keeping the old labels, and none met B.
                self._unlearn_noisy(t)
                best, rise = noisy
                kind = self._adopt(t, best)
                if not self.detector.quiet[t]:
                    self.before_noise[t] = library[best.context]
                self.detector.raise_noise(t, rise)
            else:
                kind = "new"
                # The most similar context's policy, but no relabelling, rewiring or delay that
                # failed to explain the probe: those of the explanation the agent had.
                adopted = (
                    partial
                    or (best if best.surprise <= c.explain_ratio * failing else None)
                    or replace(now, context=best.context, surprise=best.surprise)
                )
                self._start_new(t, adopted)
                best = adopted
        if kind != "false alarm":
            self.probe_len[t] = c.probe
        if kind != "false alarm" and rise is None:
            self.before_noise[t] = None  # another context now: what the noise interrupted is not it
        event = {
            "trial": t,
            "step": self.steps,
            "event": kind,
            "context": best.context,
            "perm": self.perms[best.perm].tolist(),
            "sensors": best.sensors.describe(),
            "delay": best.delay,
            "surprise": best.surprise,
        }
        if gradual:
            event["gradual"] = True
        if rise is not None:
            risen = np.flatnonzero(rise > 1.0)
            event |= {"noise": "rose", "readings": risen.tolist(), "rise": rise[risen].tolist()}
        if kind != "false alarm":
            self.coping.supersede(t)
        if kind == "new" and self.settled[t] and not gradual:
            self.coping.wait(t, event)  # declared if the policy stops coping
        else:
            self.events.append(event)

    def _noisy(
        self,
        library: list[Context],
        candidates: list[Explanation],
        now: Explanation,
        failed: dict,
        probe: Probe,
        hold: Hold,
    ) -> tuple[Explanation, np.ndarray] | None:
        """The simplest of the probe's explanations (other than `now`, whose errors are `failed`:
        `_errors`) whose errors noise on the readings explains (`noise.rise`), with the rise;
        None if none's do. Noise on a reading whose quiet error is ~0 swamps every surprise, so
        the candidates are taken by how much they change, then by surprise (taken by surprise,
        inverted pushes were read as inverted pushes with the cart position and the angle
        swapped, those two readings' equal noise hiding the swap); one must err
        less than `now` on some reading (by NOISY_GAIN) and more on none (by NOISY_SLACK): a
        delay of 1 under tripled gravity erred 10 000-fold more, and its errors passed for noise."""
        before = (failed["errors"].astype(np.float64) ** 2).mean(axis=0)
        # Every stored context under every relabelling, with the sensor map and delay the agent
        # has: the search keeps a few maps per relabelling by surprise, which noise decides.
        plain = [
            replace(e, surprise=self._surprise(library, e, probe, hold))
            for e in (
                Explanation(k, j, now.sensors, 0.0, now.delay)
                for k in range(len(library))
                for j in range(len(self.perms))
            )
        ]
        unique = {e.key(): e for e in [*plain, *candidates]}
        ranked = sorted(unique.values(), key=lambda e: (complexity(e, self.perms), e.surprise))
        for e in ranked[:NOISY_CANDIDATES]:
            if e.key() == now.key():
                continue
            errors = self._errors(library, e, probe, hold)
            ratio = (errors["errors"].astype(np.float64) ** 2).mean(axis=0) / np.maximum(before, 1e-300)
            if ratio.max() > NOISY_SLACK or ratio.min() > NOISY_GAIN:
                continue
            rise = noise.rise(**errors)
            if (rise > 1.0).any():
                return e, rise
        return None

    def _adopt(self, t: int, best: Explanation) -> str:
        """Trial t switches to a stored context that explains the probe: "reload" as it was, or
        "remap" through a relabelling, sensor map or delay."""
        ctx = self.library[t][best.context]
        self._load(t, ctx)
        if ctx.settled:
            self.coping.resettle(t)
        self.detector.load(t, ctx.variance, ctx.threshold)
        self.context[t], self.perm[t] = best.context, self.perms[best.perm]
        self._set_sensors(t, best.sensors)
        self.delay[t] = best.delay
        return "remap" if complexity(best, self.perms) else "reload"

    def _unlearn_noisy(self, t: int) -> Context:
        """The model learned the transitions the alarm came on, noisy ones: unlearned, or the
        world after the noise would look changed (one such transition moved the cart position's
        prediction 25-fold its quiet error's standard deviation). The context is stored again."""
        self.model.forget_recent(t)
        current = self.library[t][self.context[t]] = self._snapshot(t)
        return current

    def _probe_on(self, t: int, probe: Probe, length: int) -> None:
        """Trial t goes on probing, its probe's transitions kept, to `length` transitions."""
        self.probing[t], self.is_probing[t] = list(zip(probe.obs, probe.env_actions, probe.next_obs)), True
        self.probe_len[t] = length

    def _surprise(self, library: list[Context], e: Explanation, probe: Probe, hold: Hold) -> float:
        """Explanation `e`'s surprise on `probe` (infinite if it scores nothing there)."""
        obs, labels, nxt = probe.part(self.perms[e.perm], probe.scorable(e.delay))
        if not len(obs):
            return float("inf")
        ctx = library[e.context]
        return float(surprises(ctx.weights, ctx.variance, labels, obs, nxt, [e.sensors], hold)[0])

    def _errors(self, library: list[Context], e: Explanation, probe: Probe, hold: Hold) -> dict:
        """Explanation `e` on the probe's transitions it scores: its errors, its context's error
        variances, its model's Jacobians there, the actions' labels and which transitions
        continue the one scored before (what `noise.rise` weighs)."""
        ctx = library[e.context]
        obs, labels, nxt = probe.part(self.perms[e.perm], e.delay)
        rows = probe.rows(e.delay)
        follows = np.zeros(len(rows), dtype=bool)
        follows[1:] = probe.follows()[rows[1:]] & (np.diff(rows) == 1)
        seen, seen_next = (r[0] for r in readings([e.sensors], obs.astype(np.float64), nxt.astype(np.float64), hold))
        weights = ctx.weights[labels]
        return {
            "errors": seen_next - predict_rows(seen, weights),
            "variance": ctx.variance,
            "jacobians": jacobians(seen, weights),
            "labels": labels,
            "follows": follows,
        }

    def _start_new(self, t: int, best: Explanation) -> None:
        """Nothing stored explains the change: a new context, its policy from the most similar."""
        self._load(t, self.library[t][best.context])
        self.model.clear(t)
        self.detector.reset_calibration(np.arange(self.trials) == t)
        self.context[t], self.perm[t] = -1, self.perms[best.perm]
        self._set_sensors(t, best.sensors)
        self.delay[t] = best.delay
        self.in_context[t] = 0
        # Explore more only where the policy does not cope: one that keeps succeeding in the
        # new situation (a weaker push it can live with) is left alone until it fails.
        self.novel[t] = self.made[t] = True
        self.planning[t] = not self.settled[t]
        if self.settled[t]:
            self.coping.recount(t)  # its falls from here on say whether it lives with the change
        else:
            self.policy.er[t] = max(self.policy.er[t], self.config.novelty_er)


def _readings_changed(a: Sensors, b: Sensors) -> int:
    """How many readings two sensor maps read differently."""
    return sum(x != y for x, y in zip(zip(a.order, a.gain, a.bias), zip(b.order, b.gain, b.bias)))

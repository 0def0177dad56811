"""Whether each trial's policy copes, and the changes that wait on it.

A trial has settled once its last `settle` epochs all ran to the time limit, and stops coping
when fewer than half of them did. A new context decided while the policy coped waits
(`wait`): it is declared once the policy stops coping, and after `settle` more epochs in which
it kept coping it is recorded as harmless (a 5 % weaker push is no novelty to report). A change
recorded harmless is reopened - declared after all - if the trial stops coping later.

While a change waits or is recorded harmless - or, for the learner, anywhere in a context made
for a change it decided (a slow change's, a declared one's) - the question is whether the
policy can live with it, and the seed's rule (a mean of 195 of 200 steps over 100 epochs)
allows about one fall in twenty epochs: so there it stops coping once it falls in `falls` of
its last 2 x `settle` epochs. Left alone while it fell one epoch in ten, a policy never meets
the rule (gravity x2.5 with a pole 5 times heavier: 181-194 steps a mean for 240 epochs, where
DDQN met it in 116). Elsewhere - the first context, reloaded or not - half stays the bar: a
policy learning from every fall learns from noisy falls, and from B's first falls before the
change is decided (docs/reproduction.md, "not kept").
"""

from __future__ import annotations

import numpy as np


class Coping:
    def __init__(self, trials: int, settle: int, falls: int = 2) -> None:
        self.settle, self.falls = settle, falls
        self.outcomes = np.zeros((trials, 2 * settle), dtype=bool)  # last epochs: ran to the limit?
        self.epochs = np.zeros(trials, dtype=np.int64)
        self.settled = np.zeros(trials, dtype=bool)
        self.pending: list[dict | None] = [None] * trials  # a new context waiting to be declared
        self.pending_epochs = np.zeros(trials, dtype=np.int64)
        self.harmless: list[dict | None] = [None] * trials  # recorded harmless; reopened if it stops coping

    def resettle(self, t: int) -> None:
        """Trial t's policy is one that coped (a reloaded context's): settled, as if its last
        `settle` epochs had all run to the limit."""
        self.settled[t], self.outcomes[t] = True, True
        self.epochs[t] = max(int(self.epochs[t]), self.settle)

    def wait(self, t: int, event: dict) -> None:
        """A change decided while trial t's policy coped waits on it; falls count from now."""
        self.pending[t], self.pending_epochs[t] = event, 0
        self.recount(t)

    def recount(self, t: int) -> None:
        """Trial t's falls count from now (a change was decided: those before were of another
        world). Only for a settled policy: a ring of outcomes all at the limit would settle one
        that is still learning at its next good epoch."""
        self.outcomes[t] = True

    def falls_remembered(self) -> np.ndarray:
        """(T,) epochs among each trial's last 2 x `settle` that did not run to the limit
        (since its falls last counted from anew)."""
        return (~self.outcomes).sum(axis=1)

    def supersede(self, t: int) -> None:
        """A later change was decided: what waited, or was harmless, is no longer the question."""
        self.pending[t] = self.harmless[t] = None

    def end_epochs(
        self, terminated: np.ndarray, truncated: np.ndarray, step: int, strict: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, list[dict]]:
        """The epochs that just ended: (trials that stopped coping, trials whose waiting or
        harmless change is declared now, the events to record). `strict`: trials held to the
        `falls` bar besides those whose change waits or is harmless (in a context made for a
        change that was decided, whatever came of the wait)."""
        done = terminated | truncated
        declared = np.zeros(len(done), dtype=bool)
        events: list[dict] = []
        rows = np.flatnonzero(done)
        memory = self.outcomes.shape[1]
        self.outcomes[rows, self.epochs[rows] % memory] = truncated[rows]
        self.epochs[rows] += 1
        last = (self.epochs[:, None] - 1 - np.arange(self.settle)[None, :]) % memory
        good = np.take_along_axis(self.outcomes, last, axis=1).mean(axis=1)
        self.settled |= done & (self.epochs >= self.settle) & (good == 1.0)
        judged = np.array([p is not None or h is not None for p, h in zip(self.pending, self.harmless)])
        if strict is not None:
            judged |= strict
        falls = self.falls_remembered()
        failing = self.settled & done & ((good < 0.5) | (judged & (falls >= self.falls)))
        self.settled &= ~failing
        for t in np.flatnonzero(failing):
            event = self.harmless[t]
            if event is not None:  # "harmless" was wrong: the policy coped for a while, then failed
                self.harmless[t] = None
                events.append({**event, "event": "new", "reopened": True, "step": step})
                declared[t] = True
        for t in rows:
            event = self.pending[t]
            if event is None:
                continue
            self.pending_epochs[t] += 1
            if failing[t] or not self.settled[t]:
                events.append({**event, "step": step})
                self.pending[t] = None
                declared[t] = True
            elif self.pending_epochs[t] >= self.settle:
                events.append({**event, "event": "harmless", "step": step})
                self.pending[t], self.harmless[t] = None, event
        return failing, declared, events

"""Acting when each action takes effect some steps late (an explained action delay).

The env applies, at step t, the action sent at t - d. Two things follow for an agent that knows
d (`capa.rl.agent.search` finds it):
- what moved the state at step t is the action sent d steps ago: the policy and the forward
  model learn from (s_t, that action, s_t+1), the task as it was before the delay;
- the action sent now acts on the state d steps ahead: the policy is asked about that state,
  which the forward model predicts from s_t and the d actions already on their way.
An epoch starts with no action on the way (the env applies none for its first d steps); those
transitions teach nothing about any action and are left out of the model and the detector.
"""

from __future__ import annotations

import numpy as np

from capa.rl.agent.forward import ForwardModel

NONE = -1  # no action sent yet this epoch


class ActionHistory:
    def __init__(self, trials: int, depth: int) -> None:
        self.sent = np.full((trials, depth + 1), NONE, dtype=np.int64)  # column j: sent j steps before the last

    def push(self, labels: np.ndarray) -> None:
        """Record this step's labels (after choosing them)."""
        self.sent[:, 1:] = self.sent[:, :-1]
        self.sent[:, 0] = labels

    def applied(self, delay: np.ndarray) -> np.ndarray:
        """After `push`: per trial, the label that acts this step (NONE if none yet)."""
        return self.sent[np.arange(len(delay)), delay]

    def reset(self, done: np.ndarray) -> None:
        self.sent[done] = NONE

    def ahead(self, model: ForwardModel, seen: np.ndarray, delay: np.ndarray) -> np.ndarray:
        """Before `push`: the state each delayed trial will be in when its next action acts,
        predicted through the actions on their way (a trial with one missing stays at `seen`)."""
        state = seen.astype(np.float64)
        rows = np.arange(len(seen))
        known = delay > 0
        for step in range(int(delay.max())):
            moving = delay > step
            label = self.sent[rows, np.clip(delay - 1 - step, 0, None)]
            known &= ~moving | (label != NONE)
            state = np.where((moving & known)[:, None], model.predict(state, np.maximum(label, 0)), state)
        return np.where(known[:, None], state, seen).astype(seen.dtype)

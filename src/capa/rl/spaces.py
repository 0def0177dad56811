"""What `capa tune` searches: per learner, the settings the seed leaves open, and Table 1's.

Seed 001 says each learner was "tuned such that the task could be reliably performed"; its
Table 1 gives the rates and discounts it chose, so by default only what it leaves open is
searched (`table1=True` adds Table 1's). Each range is wide enough for a sensible setting and
no wider; a user's `--range` may narrow a range, never leave it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

from capa.core.errors import InputError

if TYPE_CHECKING:
    from optuna.trial import Trial


@dataclass(frozen=True)
class Param:
    name: str
    low: float = 0.0
    high: float = 0.0
    log: bool = False
    integer: bool = False
    choices: tuple[str, ...] = ()  # categorical when given
    at_most: str | None = None  # a parameter picked before this one whose value bounds it (a floor below its start)

    def suggest(self, trial: Trial, picked: dict[str, str] | None = None) -> str:
        """The value an Optuna trial picks, as `--set` takes it; `picked`: the values picked
        before it in this trial (an `at_most` bound reads its own there)."""
        if self.choices:
            return str(trial.suggest_categorical(self.name, list(self.choices)))
        if self.integer:
            return str(trial.suggest_int(self.name, int(self.low), int(self.high), log=self.log))
        high = self.high
        if self.at_most is not None and picked and self.at_most in picked:
            high = max(self.low, min(high, float(picked[self.at_most])))
        return repr(trial.suggest_float(self.name, self.low, high, log=self.log))

    def describe(self) -> str:
        if self.choices:
            return " | ".join(self.choices)
        kind = "int " if self.integer else ""
        return f"{kind}{self.low:g} to {self.high:g}{' (log)' if self.log else ''}"

    def narrowed(self, text: str) -> Param:
        """This range narrowed to `text` ("LOW:HIGH", or "a,b" for choices); outside it: InputError."""
        if self.choices:
            picked = tuple(c.strip() for c in text.split(",") if c.strip())
            if not picked or any(c not in self.choices for c in picked):
                raise InputError(f"--range {self.name}={text}: choose from {', '.join(self.choices)}")
            return replace(self, choices=picked)
        low_text, sep, high_text = text.partition(":")
        try:
            low, high = float(low_text), float(high_text)
        except ValueError:
            raise InputError(
                f"--range {self.name}={text}: expected LOW:HIGH, e.g. {self.low:g}:{self.high:g}"
            ) from None
        if not sep or not (math.isfinite(low) and math.isfinite(high)) or low > high:
            raise InputError(f"--range {self.name}={text}: expected LOW:HIGH with LOW <= HIGH")
        if low < self.low or high > self.high:
            raise InputError(f"--range {self.name}={text}: outside the search space {self.describe()}")
        if self.integer and (low != int(low) or high != int(high)):
            raise InputError(f"--range {self.name}={text}: whole numbers")
        return replace(self, low=low, high=high)


def suggest_all(params: tuple[Param, ...], trial: Trial) -> dict[str, str]:
    """Every parameter's value for one trial, in order (a bound reads the values before it)."""
    picked: dict[str, str] = {}
    for p in params:
        picked[p.name] = p.suggest(trial, picked)
    return picked


DECAY_EVERY = Param("decay_every", choices=("epoch", "step"))

OPEN: dict[str, tuple[Param, ...]] = {
    "q": (DECAY_EVERY,),
    "pg": (Param("normalise", choices=("true", "false")), Param("critic_lr", 1e-4, 1.0, log=True)),
    "ddqn": (
        Param("hidden", choices=("32", "64", "128")),
        Param("buffer", 1_000, 100_000, log=True, integer=True),
        Param("batch", choices=("32", "64", "128")),
        Param("learning_starts", 100, 2_000, integer=True),
        Param("train_every", 1, 8, integer=True),
        Param("target_every", 50, 1_000, log=True, integer=True),
        Param("loss", choices=("mse", "huber")),
        Param("max_grad_norm", 1.0, 100.0, log=True),
        DECAY_EVERY,
    ),
    "ac": (Param("hidden", choices=("32", "64", "128", "256")),),
    "ppo": (
        Param("policy_lr", 1e-5, 1e-2, log=True),
        Param("value_lr", 1e-5, 1e-2, log=True),
        Param("clip", 0.1, 0.3),
        Param("gamma", 0.9, 0.999),
        Param("gae_lambda", 0.8, 1.0),
        Param("ent_coef", 0.0, 0.1),
        Param("n_steps", 64, 1024, log=True, integer=True),
        Param("update_epochs", 1, 10, integer=True),
    ),
    "ona": (
        Param("babbling", 0.0, 0.5),
        Param("cycles", 0, 20, integer=True),
        Param("state", choices=("tw", "xvtw", "vtw", "t")),
        Param("feedback", choices=("balance", "alive")),
    ),
    # seed 000 tuned its task-set PPO with Optuna: these are the settings it reports
    "taskset": (
        Param("policy_lr", 1e-5, 1e-2, log=True),
        Param("value_lr", 1e-6, 1e-2, log=True),
        Param("clip", 0.1, 0.3),
        Param("gamma", 0.8, 0.999),
        Param("gae_lambda", 0.8, 1.0),
        Param("ent_coef", 0.0, 0.1),
        Param("hidden", choices=("32", "64", "128")),
    ),
}
OPEN["capa"] = OPEN["ddqn"]

TABLE1: dict[str, tuple[Param, ...]] = {
    # A decay's floor never above its start (a floor above it would raise the rate at once).
    "q": (
        Param("lr", 0.05, 1.0, log=True),
        Param("lr_decay", 0.99, 0.9999),
        Param("lr_min", 0.01, 0.5, log=True, at_most="lr"),
        Param("er", 0.1, 1.0),
        Param("er_decay", 0.99, 0.9999),
        Param("er_min", 0.001, 0.2, log=True, at_most="er"),
        Param("gamma", 0.9, 1.0),
    ),
    "pg": (Param("lr", 0.001, 0.5, log=True), Param("gamma", 0.9, 0.999)),
    "ddqn": (
        Param("lr", 1e-4, 1e-2, log=True),
        Param("er_decay", 0.9, 0.999),
        Param("er_min", 0.001, 0.1, log=True),
        Param("gamma", 0.9, 0.999),
    ),
    "ac": (Param("lr", 1e-4, 1e-2, log=True), Param("gamma", 0.9, 0.999)),
}
TABLE1["capa"] = TABLE1["ddqn"]


def space(learner: str, table1: bool = False, ranges: dict[str, str] | None = None) -> tuple[Param, ...]:
    """The parameters to search for `learner`, narrowed by `ranges` ({name: "LOW:HIGH" or "a,b"})."""
    if learner not in OPEN:
        raise InputError(f"capa tune has no search space for {learner}; it has {', '.join(sorted(OPEN))}")
    params = {p.name: p for p in (*OPEN[learner], *(TABLE1.get(learner, ()) if table1 else ()))}
    for name, text in (ranges or {}).items():
        if name not in params:
            hint = " (one of Table 1's: add --table1)" if any(p.name == name for p in TABLE1.get(learner, ())) else ""
            raise InputError(f"--range {name}: not searched for {learner}{hint}; searched: {', '.join(params)}")
        params[name] = params[name].narrowed(text)
    return tuple(params.values())

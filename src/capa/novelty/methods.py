"""The detectors by name, with their parameters: what `--method` chooses from."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

from capa.core.errors import InputError
from capa.core.registry import Registry
from capa.novelty import DEFAULT_METHOD, METHOD_NAMES, evidence, hypotheses, paper
from capa.novelty.core import Batch, Scores, Thresholds
from capa.novelty.matrix import CountsMatrix


@dataclass(frozen=True)
class Method:
    name: str
    params: Any
    score: Callable[[CountsMatrix, Batch, Any], Scores]

    def __call__(self, matrix: CountsMatrix, batch: Batch) -> Scores:
        return self.score(matrix, batch, self.params)

    def default_thresholds(self) -> tuple[Thresholds, str]:
        """The method's own thresholds and where they come from; the seed's 0.9 / 0.6 otherwise."""
        known, similar = getattr(self.params, "thresholds", (0.9, 0.6))
        return Thresholds(known, similar), getattr(self.params, "thresholds_from", "default")

    def alone(self) -> Method:
        """This detector judging each observation by itself, never pooled with the batch's others."""
        if getattr(self.params, "pool", 0):
            return dataclasses.replace(self, params=dataclasses.replace(self.params, pool=0.0))
        return self

    def describe(self) -> dict:
        return {"method": self.name, **asdict(self.params)}


METHODS: Registry[tuple[type, Callable[[CountsMatrix, Batch, Any], Scores]]] = Registry(
    "method",
    {
        "paper": (paper.PaperParams, paper.scores),
        "evidence": (evidence.EvidenceParams, evidence.scores),
        "hypotheses": (hypotheses.HypothesesParams, hypotheses.scores),
    },
)
assert tuple(METHODS) == METHOD_NAMES and DEFAULT_METHOD in METHODS


def make_method(name: str, **options: Any) -> Method:
    """The method `name`, given only the options it takes (others, left as None, are ignored)."""
    name = METHODS.canonical(name)
    params_cls, score = METHODS[name]
    fields = {f.name: f.type for f in dataclasses.fields(params_cls)}
    given = {k: v for k, v in options.items() if v is not None}
    foreign = [k for k in given if k not in fields]
    if foreign:
        raise InputError(
            f"{', '.join(foreign)} does not apply to method {name!r} (its parameters: {', '.join(fields)})"
        )
    for key, value in given.items():
        if fields[key] in ("float", float):
            if isinstance(value, str) or isinstance(value, bool):
                raise InputError(f"{key} must be a number (got {value!r})")
            given[key] = float(value)
        elif fields[key] in ("str", str) and not isinstance(value, str):
            raise InputError(f"{key} must be a word (got {value!r})")
    return Method(name, params_cls(**given), score)

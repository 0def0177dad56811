"""Accuracy of detections against ground truth, and threshold calibration on held-out data."""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from capa.novelty.core import DECISIONS_ORDER, KNOWN, SIMILAR, UNFAMILIAR, Result, Thresholds


@dataclass(frozen=True)
class Truth:
    """What an observation really is: its decision and, unless unfamiliar, the task to pick."""

    decision: str
    task: str | None


def truth_of(line: dict, known_tasks: set[str]) -> Truth | None:
    """Ground truth from a JSONL line: `kind`/`similar_to` if given (synth), else its `task`."""
    kind = line.get("kind")
    if kind in DECISIONS_ORDER:
        task = line.get("task") if kind == KNOWN else line.get("similar_to")
        return Truth(kind, task if kind != UNFAMILIAR else None)
    task = line.get("task")
    if task and task in known_tasks:
        return Truth(KNOWN, task)
    return None


def accuracy(results: Sequence[Result | None], truths: Sequence[Truth | None]) -> dict:
    """Decision and task accuracy over the observations that have both a result and a truth."""
    pairs = [(r, t) for r, t in zip(results, truths) if t is not None and r is not None]
    if not pairs:
        return {}
    confusion = Counter((t.decision, r.decision) for r, t in pairs)
    with_task = [(r, t) for r, t in pairs if t.task is not None]

    def share(hits: Sequence[bool]) -> float | None:
        return sum(hits) / len(hits) if hits else None

    return {
        "labelled": len(pairs),
        "decision_accuracy": sum(r.decision == t.decision for r, t in pairs) / len(pairs),
        # Of each true class, the share decided as that class.
        "recall": {c: share([r.decision == c for r, t in pairs if t.decision == c]) for c in DECISIONS_ORDER},
        "task_accuracy": share([r.task == t.task for r, t in with_task]),
        # The right task for a known observation; the right parent for a similar one.
        "known_task_accuracy": share([r.task == t.task for r, t in with_task if t.decision == KNOWN]),
        "parent_accuracy": share([r.task == t.task for r, t in with_task if t.decision == SIMILAR]),
        "confusion": {f"{a}->{b}": n for (a, b), n in sorted(confusion.items())},
    }


def calibrate(
    best: np.ndarray,
    decisions_true: Sequence[str],
    step: float = 0.01,
    weights: np.ndarray | None = None,
    known_above: float = 0.0,
) -> tuple[Thresholds, float]:
    """Thresholds (known >= similar) that maximise decision accuracy, by exhaustive grid search.

    `best` is each observation's decision scalar (0 where no task matched); `weights` weigh
    the observations (default: equal); the known threshold is kept above `known_above`.
    Accuracy for every pair at once: known above k, similar in [s, k), unfamiliar below s.
    """
    truth = np.asarray(decisions_true)
    w = np.ones(len(truth)) if weights is None else np.asarray(weights, dtype=np.float64)
    grid = np.round(np.arange(step, 1.0 + step / 2, step), 10)
    ge = (best[None, :] >= grid[:, None]).astype(np.float64)  # (G, n)
    known_ge = ge @ (w * (truth == KNOWN))
    similar_ge = ge @ (w * (truth == SIMILAR))
    unfamiliar_lt = (1.0 - ge) @ (w * (truth == UNFAMILIAR))
    # correct[k, s] = known_ge[k] + similar_ge[s] - similar_ge[k] + unfamiliar_lt[s], for s <= k
    correct = known_ge[:, None] - similar_ge[:, None] + similar_ge[None, :] + unfamiliar_lt[None, :]
    allowed = (grid[None, :] <= grid[:, None]) & (grid[:, None] > known_above)
    correct = np.where(allowed, correct, -1.0)
    # Among equal scores prefer the pair nearest the seed's 0.9 / 0.6: stable, least surprising.
    distance = np.abs(grid[:, None] - 0.9) + np.abs(grid[None, :] - 0.6)
    order = np.lexsort((distance.ravel(), -np.round(correct.ravel(), 12)))
    ki, si = np.unravel_index(order[0], correct.shape)
    return Thresholds(float(grid[ki]), float(grid[si])), float(correct[ki, si]) / max(float(w.sum()), 1e-300)

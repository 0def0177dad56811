"""Self-calibration of `hypotheses` from the KB's own observations, with no novelty labels.

A detector's thresholds and its model of new tasks depend on the vocabulary: how many of
a known frame's words the KB has never seen, how many an unrelated task brings, how much
of its words a derived task shares with its parent. The KB holds the answer for its own
world, so this module asks it, by simulation from its labelled observations:

1. Each task's observations are split: a held-out share (`held_out`) is scored, the rest
   are the counts it is scored against. Held-out frames of a task in the counts are
   **known** frames.
2. Each of up to `max_tasks` tasks H is in turn removed from the counts: its frames are
   **unfamiliar** (unless H overlaps a remaining task, when they are **similar** to it:
   H's twin, as stairs down is to stairs up; such a frame differs from the twin's in a word
   or two, so calling it known - acting as the twin - counts as right too).
3. **Similar** frames are made by mixing: a share lambda (uniform on `parent_share`, the
   whole range a derived task may have) of a known frame's words that mark its task out,
   the rest from a frame of H, which the counts have never seen as such. They come as
   `derived_groups` derived tasks, each with one parent, one lambda and new words of its own.

From these frames the model's shares are estimated directly (eps, eta from the known
frames' strays and unseen words; rho_u from the unfamiliar frames' unseen words, and rho,
a derived task's own words, as new as an unrelated task's), the parent-share prior
(lambda_min, lambda_max) and `breadth` are chosen from a small grid, and the thresholds are
fitted, all by the decision accuracy on the simulated frames weighted by the method's prior
over the three outcomes. The fitted model pools a batch's frames of one new
task (`POOL_SHARED`), and is judged so: each fold's frames are scored as one batch, where the
frames of each simulated new task pool with each other's. Scored alone, the grid's points
were near ties (weighted accuracy within 0.003 of each other) whose pooled accuracy on a
stream differed by up to 0.25. Everything is seeded: same KB, same fit.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from itertools import product

import numpy as np

from capa.core.errors import CapaError
from capa.novelty import usage
from capa.novelty.core import KNOWN, SIMILAR, UNFAMILIAR, Batch
from capa.novelty.evaluate import calibrate
from capa.novelty.hypotheses import HypothesesParams, scores
from capa.novelty.matrix import CountsMatrix

# A task holds out a fifth of its frames: below 10 that is one frame, and a fit resting on one
# frame a task is noise (a 4-task KB of 6 frames a task fitted its known threshold at 0.97 from
# four distinct frames, above a still of one of those tasks).
MIN_OBSERVATIONS = 10


class CannotFit(CapaError):
    """The KB is too small to calibrate itself: the packaged defaults stay."""


@dataclass(frozen=True)
class SelfCalConfig:
    held_out: float = 0.2  # share of each task's observations scored, not counted
    max_per_task: int = 20  # held-out frames per task, at most
    max_tasks: int = 12  # tasks removed in turn to play unfamiliar tasks
    frames_per_task: int = 120  # simulated frames per removed task, in the prior's proportions
    parent_share: tuple[float, float] = (0.1, 0.7)  # lambda of the simulated derived frames
    overlap: float = 0.5  # a removed task overlapping a remaining one (cosine of marked words) above this is its twin
    renamed: tuple[float, float] = (0.7, 1.0)  # share of a removed task's activity words made new, per frame
    derived_groups: int = 6  # simulated derived tasks per removed task, each with one parent and one lambda
    seed: int = 0


@dataclass(frozen=True)
class SelfCalibration:
    params: HypothesesParams
    known: float
    similar: float
    accuracy: float  # weighted decision accuracy on the simulated frames
    recall: dict[str, float]
    provenance: dict

    def as_dict(self) -> dict:
        fitted = {k: v for k, v in asdict(self.params).items() if k in FITTED}
        return {
            "known": self.known,
            "similar": self.similar,
            "params": fitted,
            "accuracy": self.accuracy,
            "recall": self.recall,
            "provenance": self.provenance,
        }


FITTED = ("eps", "eta", "rho", "rho_u", "lambda_min", "lambda_max", "breadth", "pool", "spread", "by_rate")
# A self-fitted model pools a batch's frames that share this many unseen words (`pooling`),
# and is fitted pooled: each removed task's simulated frames are scored as one batch, as a
# stream is, its unrelated frames one new task and each group of derived frames another.
POOL_SHARED = 2.0
LAMBDA_GRID = ((0.05, 0.5), (0.1, 0.7), (0.15, 0.85), (0.3, 0.85), (0.5, 0.85))
BREADTH_GRID = (0.0, 0.5, 1.0)
# A new task's unseen share is integrated over rho_u +- SPREAD rather than taken at the
# simulation's estimate, which is one world's guess: held-out activity worlds 5-14 0.936 ->
# 0.980, family 0-39 0.972 -> 0.979 (docs/novelty.md, "A new task's unseen share,
# integrated"). Chosen by the simulation from {0, 0.15} it was not taken where it helps
# (activity 0-4): the simulated unfamiliar tasks' unseen share is rho_u by construction.
SPREAD = 0.15


@dataclass
class _Fold:
    matrix: CountsMatrix
    words: list[list[str]]
    truth: list[str]
    tasks: list[str | None]  # a known frame's task, else None
    twins: list[bool]  # a frame of a removed task's twin: similar, and known is right too
    new_task: list[int]  # which simulated new task made the frame: -1 known, 0 the removed task, g > 0 derived
    by_rate: bool  # the KB's tasks share their vocabulary: use is read by rate (`usage`)


def _matrix(tables: dict[str, dict[str, int]], drop: str | None) -> CountsMatrix:
    return CountsMatrix.from_dict({t: c for t, c in tables.items() if t != drop})


def _marking(matrix: CountsMatrix, by_rate: bool) -> dict[str, float]:
    """Per word, the share of tasks that use it (`usage`): near 1 for scene words every task
    shows."""
    share = usage.users(matrix, by_rate) / matrix.n_tasks
    return {w: float(share[i]) for w, i in matrix.vocab.items()}


def _cosine(a: dict[str, int], b: dict[str, int], keep: set[str]) -> float:
    num = sum(a[w] * b[w] for w in a.keys() & b.keys() if w in keep)
    na = sum(v * v for w, v in a.items() if w in keep) ** 0.5
    nb = sum(v * v for w, v in b.items() if w in keep) ** 0.5
    return num / (na * nb) if na and nb else 0.0


def _renamed(frame: list[str], task: str, marked: set[str], share: float, rng: np.random.Generator) -> list[str]:
    """`frame` with each marked word, at chance `share`, replaced by a token no KB holds."""
    return [f"\x00{task}\x00{w}" if w in marked and rng.random() < share else w for w in frame]


def simulate(observations: Sequence[tuple[str, Sequence[str]]], config: SelfCalConfig = SelfCalConfig()) -> list[_Fold]:
    """The simulated labelled frames, one fold per removed task, each with its counts."""
    rng = np.random.default_rng([config.seed, 25])
    by_task: dict[str, list[list[str]]] = {}
    for task, seen in observations:
        by_task.setdefault(task, []).append(list(dict.fromkeys(seen)))
    usable = sorted(t for t, obs in by_task.items() if len(obs) >= MIN_OBSERVATIONS)
    if len(by_task) < 2 or len(usable) < 2:
        raise CannotFit(
            f"self-calibration needs at least 2 tasks with {MIN_OBSERVATIONS} or more observations each "
            f"(the KB has {len(by_task)} task(s), {len(usable)} with enough)"
        )
    held: dict[str, list[list[str]]] = {}
    tables: dict[str, dict[str, int]] = {}
    for task, obs in sorted(by_task.items()):
        order = rng.permutation(len(obs))
        n_out = min(config.max_per_task, max(1, round(config.held_out * len(obs)))) if task in usable else 0
        held[task] = [obs[i] for i in order[:n_out]]
        counts: dict[str, int] = {}
        for i in order[n_out:]:
            for w in obs[i]:
                counts[w] = counts.get(w, 0) + 1
        tables[task] = counts
    whole = _matrix(tables, None)
    by_rate = usage.shares_vocabulary(whole)
    share = _marking(whole, by_rate)
    marked = {w for w, s in share.items() if s < 0.5}
    removed = [str(t) for t in rng.permutation(usable)[: config.max_tasks]]
    n_known, n_similar = round(0.5 * config.frames_per_task), round(0.3 * config.frames_per_task)
    folds = []
    for h in removed:
        others = [t for t in usable if t != h]
        twin = max(others, key=lambda t: _cosine(tables[h], tables[t], marked))
        overlapping = _cosine(tables[h], tables[twin], marked) > config.overlap
        h_frames = held[h] + [obs for obs in by_task[h] if obs not in held[h]]
        if not overlapping:
            # A new task brings words of its own: H's activity words (not the scene words most
            # tasks show) become words the KB has never seen, 70-100 % of them a frame. Where
            # the vocabulary is small, H's words are all other tasks' too, and H held out would
            # otherwise look like a mix of known tasks rather than a new one.
            h_frames = [_renamed(frame, h, marked, rng.uniform(*config.renamed), rng) for frame in h_frames]
        words: list[list[str]] = []
        truth: list[str] = []
        tasks: list[str | None] = []
        twins: list[bool] = []
        new_task: list[int] = []
        for _ in range(n_known):
            t = others[int(rng.integers(len(others)))]
            words.append(held[t][int(rng.integers(len(held[t])))])
            truth.append(KNOWN)
            tasks.append(t)
            twins.append(False)
            new_task.append(-1)
        for frame in [
            h_frames[i] for i in rng.permutation(len(h_frames))[: config.frames_per_task - n_known - n_similar]
        ]:
            words.append(frame)
            truth.append(SIMILAR if overlapping else UNFAMILIAR)
            tasks.append(None)
            twins.append(overlapping)
            new_task.append(0)
        parents = [t for t in others if not (overlapping and t == twin)] or others
        matrix = _matrix(tables, h)
        groups = max(1, min(config.derived_groups, n_similar))
        for g in range(groups):
            # One derived task: one parent, one parent share, and words of its own that no other
            # simulated task has (H's unseen words, renamed for the group), so that pooling links
            # its frames with each other's and with no other task's, as in a stream.
            t = parents[int(rng.integers(len(parents)))]
            lam = rng.uniform(*config.parent_share)
            for _ in range(n_similar // groups + (g < n_similar % groups)):
                parent = held[t][int(rng.integers(len(held[t])))]
                new = [w if w in matrix.vocab else f"{w}\x00{g}" for w in h_frames[int(rng.integers(len(h_frames)))]]
                own = [w for w in parent if w in marked] or parent
                n = max(len(parent), 2)
                k = min(len(own), max(1, round(lam * n)))
                picked = [own[i] for i in rng.choice(len(own), k, replace=False)]
                rest = [new[i] for i in rng.permutation(len(new))[: max(1, n - k)]]
                words.append(list(dict.fromkeys(picked + rest)))
                truth.append(SIMILAR)
                tasks.append(None)
                twins.append(False)
                new_task.append(g + 1)
        folds.append(_Fold(matrix, words, truth, tasks, twins, new_task, by_rate))
    return folds


def _shares(folds: list[_Fold]) -> tuple[float, float, float]:
    """(eps, eps x eta, rho_u): a known frame's share of strays (words its task's counts lack)
    and of unseen words (the KB's lack), and an unfamiliar frame's share of unseen words."""
    stray = unseen = n_known = u_unf = n_unf = 0.0
    for fold in folds:
        vocab, m = fold.matrix.vocab, fold.matrix
        row = {name: i for i, name in enumerate(m.task_names)}
        for words, truth, task in zip(fold.words, fold.truth, fold.tasks):
            new = sum(w not in vocab for w in words)
            if truth == KNOWN and task is not None:
                i = row[task]
                had = sum(w in vocab and i in m.task_index[m.indptr[vocab[w]] : m.indptr[vocab[w] + 1]] for w in words)
                stray += len(words) - had
                unseen += new
                n_known += len(words)
            elif truth == UNFAMILIAR:
                u_unf += new
                n_unf += len(words)
    n_known = max(n_known, 1.0)
    return stray / n_known, unseen / n_known, (u_unf / n_unf if n_unf else HypothesesParams.rho_u)


def fit(
    observations: Sequence[tuple[str, Sequence[str]]],
    config: SelfCalConfig = SelfCalConfig(),
    base: HypothesesParams | None = None,
) -> SelfCalibration:
    """Fit `hypotheses`' shares, parent-share prior and thresholds on the simulated frames;
    the other parameters (priors, smoothing) are `base`'s (default: the packaged ones)."""
    base = base or HypothesesParams()
    folds = simulate(observations, config)
    truth = np.concatenate([np.array(f.truth) for f in folds])
    stray, unseen, unseen_unfamiliar = _shares(folds)
    eps = float(np.clip(stray, 0.01, 0.6))
    eta = float(np.clip(unseen / max(stray, 1e-9), 0.02, 0.98))
    rho_u = float(np.clip(unseen_unfamiliar, 0.02, 0.98))
    prior = {KNOWN: base.prior_known, SIMILAR: base.prior_similar, UNFAMILIAR: base.prior_unfamiliar}
    present = {c: float((truth == c).sum()) for c in prior}
    weights = np.array([prior[c] / present[c] if present[c] else 0.0 for c in truth])
    weights /= weights.sum()
    # A twin's frame is right as similar or as known: in the threshold search it appears a
    # second time labelled known with the same weight, so either answer earns its weight once.
    twin = np.concatenate([np.array(f.twins, dtype=bool) for f in folds])
    search_truth = np.concatenate([truth, np.full(int(twin.sum()), KNOWN)])
    search_weights = np.concatenate([weights, weights[twin]])
    batches = [Batch.encode(f.matrix, f.words) for f in folds]
    best: tuple[float, HypothesesParams, tuple[float, float], dict] | None = None
    for (lam_min, lam_max), breadth in product(LAMBDA_GRID, BREADTH_GRID):
        params = replace(
            base,
            eps=round(eps, 4),
            eta=round(eta, 4),
            rho=round(rho_u, 3),  # a derived task's own words are a new task's: as new as U's
            rho_u=round(rho_u, 3),
            lambda_min=lam_min,
            lambda_max=lam_max,
            breadth=breadth,
            spread=SPREAD,
            by_rate=float(folds[0].by_rate),
            pool=POOL_SHARED,
        )
        s = np.concatenate([_decision(f.matrix, b, params) for f, b in zip(folds, batches)])
        thresholds, _ = calibrate(
            np.concatenate([s, s[twin]]), list(search_truth), weights=search_weights, known_above=params.similar_at
        )
        decided = thresholds.decide(s)
        right = (decided == truth) | (twin & (decided == KNOWN))
        acc = float(weights[right].sum())
        if best is None or acc > best[0] + 1e-9:
            recall = {c: float(right[truth == c].mean()) for c in prior if present[c]}
            best = (acc, params, (thresholds.known, thresholds.similar), recall)
    assert best is not None
    acc, params, (known, similar), recall = best
    provenance = {
        "tasks": len({t for t, _ in observations}),
        "removed_tasks": len(folds),
        "frames": {c: int(n) for c, n in present.items()},
        "parent_share": list(config.parent_share),
        "derived_tasks_per_fold": config.derived_groups,
        "scored": "pooled",
        "seed": config.seed,
    }
    return SelfCalibration(params, known, similar, acc, recall, provenance)


def _decision(matrix: CountsMatrix, batch: Batch, params: HypothesesParams) -> np.ndarray:
    decision = scores(matrix, batch, params).decision
    assert decision is not None  # hypotheses always gives its decision scalar
    return decision

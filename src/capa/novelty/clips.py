"""Evidence that accumulates over a clip: a robot sees one task for many frames.

Frames of one clip (a video, or JSONL lines sharing a `clip` field) are cut into segments,
each one task, and each segment gets one verdict.

`hypotheses` (the posterior over known / derived / unrelated tasks) accumulates exactly:
the frames of a segment are draws from the same hypothesis, so their log-likelihoods add and
the segment's best task is read from the sum. Its decision scalar is the mean of the frames'
(a linear opinion pool): frames of one clip share a camera and a scene, so a model slightly
wrong for the clip would, multiplied over frames, be wrong with certainty. The change rule
is a Bayes factor: frame t opens a new segment when
    log P(f_t | a new segment) - log P(f_t | the segment so far) > log(change_odds),
P(f_t | the segment so far) being the predictive under the segment's posterior and
P(f_t | a new segment) the predictive under the prior (a one-run simplification of Bayesian
online change-point detection).

Methods without a likelihood over hypotheses (`paper`, `evidence`) average the frames'
per-task similarities; a segment ends where a frame's best task and decision both differ
from the segment's.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from capa.novelty import hypotheses as H
from capa.novelty.core import UNFAMILIAR, Batch, Result, Scores, Thresholds, verdicts
from capa.novelty.matrix import CountsMatrix

if TYPE_CHECKING:
    from capa.novelty.methods import Method


@dataclass(frozen=True)
class Segment:
    clip: str
    frames: list[int]  # indices of its observations in the batch, in order
    result: Result


def _groups(clips: Sequence[str | None]) -> dict[str, list[int]]:
    out: dict[str, list[int]] = {}
    for i, c in enumerate(clips):
        if c is not None:
            out.setdefault(c, []).append(i)
    return out


def _logsumexp(x: np.ndarray) -> float:
    top = float(x.max())
    return top + float(np.log(np.exp(x - top).sum()))


def _result(
    matrix: CountsMatrix, batch: Batch, frames: list[int], task: int | None, s: float, thresholds: Thresholds
) -> Result:
    words = list(dict.fromkeys(w for i in frames for w in batch.words[i]))
    decision = str(thresholds.decide(np.array([s]))[0]) if task is not None else UNFAMILIAR
    return Result(
        words=words,
        new_words=[w for w in words if w not in matrix.vocab],
        task=matrix.task_names[task] if task is not None else None,
        task_index=task,
        similarity=s if task is not None else 0.0,
        decision=decision,
    )


def _hypotheses(
    matrix: CountsMatrix, batch: Batch, params: H.HypothesesParams, groups: dict[str, list[int]], thresholds: Thresholds
) -> list[Segment]:
    known, similar, unfamiliar = H.likelihoods(matrix, batch, params)
    k = matrix.n_tasks
    prior = H.log_prior(params, k)
    frame_ll = np.concatenate([known, similar, unfamiliar[:, None]], axis=1)  # (B, 2K + 1)
    log_odds = np.log(params.change_odds)
    out: list[Segment] = []

    # Each frame's posterior: the segment's decision scalar is the mean of its frames' s for the
    # segment's task (a linear opinion pool). Multiplying the frames' posteriors instead would be
    # exact for independent frames, but a model that is slightly wrong for a clip is then wrong
    # with certainty; the pool is not.
    post = H.posterior(matrix, batch, params, (known, similar, unfamiliar))

    def close(clip: str, frames: list[int], ll: np.ndarray) -> None:
        logits = prior + ll
        p = np.exp(logits - logits.max())
        best = int(np.argmax(p[:k] + p[k : 2 * k]))  # the task: from the accumulated evidence
        s = float(H.decision_scalar(post.rows(frames), np.full(len(frames), best), params)[2].mean())
        out.append(Segment(clip, frames, _result(matrix, batch, frames, best, s, thresholds)))

    for clip, idx in groups.items():
        frames, ll = [idx[0]], frame_ll[idx[0]].copy()
        for i in idx[1:]:
            seen = prior + ll
            stay = _logsumexp(seen + frame_ll[i]) - _logsumexp(seen)
            fresh = _logsumexp(prior + frame_ll[i])
            if fresh - stay > log_odds:
                close(clip, frames, ll)
                frames, ll = [i], frame_ll[i].copy()
            else:
                frames.append(i)
                ll += frame_ll[i]
        close(clip, frames, ll)
    return out


def _averaged(
    matrix: CountsMatrix,
    batch: Batch,
    scores: Scores,
    results: Sequence[Result],
    groups: dict[str, list[int]],
    thresholds: Thresholds,
) -> list[Segment]:
    out: list[Segment] = []

    def close(clip: str, frames: list[int]) -> None:
        mean = scores.similarity[frames].mean(axis=0)
        best = int(mean.argmax()) if mean.size else None
        s = float(mean[best]) if best is not None else 0.0
        out.append(Segment(clip, frames, _result(matrix, batch, frames, best if s > 0 else None, s, thresholds)))

    for clip, idx in groups.items():
        frames = [idx[0]]
        for i in idx[1:]:
            mean = scores.similarity[frames].mean(axis=0)
            here = results[i]
            if (
                here.task_index is not None
                and here.task_index != int(mean.argmax())
                and here.decision != thresholds.decide(np.array([mean.max()]))[0]
            ):
                close(clip, frames)
                frames = [i]
            else:
                frames.append(i)
        close(clip, frames)
    return out


def segments(
    matrix: CountsMatrix,
    batch: Batch,
    scores: Scores,
    results: Sequence[Result],
    params: object,
    clips: Sequence[str | None],
    thresholds: Thresholds,
) -> list[Segment]:
    """The clips' segments and their verdicts; observations without a clip are left out."""
    groups = _groups(clips)
    if not groups or matrix.n_tasks == 0:
        return []
    if isinstance(params, H.HypothesesParams):
        return _hypotheses(matrix, batch, params, groups, thresholds)
    return _averaged(matrix, batch, scores, results, groups, thresholds)


def per_frame(segs: Sequence[Segment], n: int) -> list[Result | None]:
    """Each observation's segment verdict (None outside any clip): for accuracy per frame."""
    out: list[Result | None] = [None] * n
    for seg in segs:
        for i in seg.frames:
            out[i] = seg.result
    return out


def pooled_verdict(
    matrix: CountsMatrix, method: Method, observations: Sequence[Sequence[str]], thresholds: Thresholds
) -> Result:
    """One verdict for observations known to be of one task (a group of candidates): their
    evidence combined as over a clip, without the change rule."""
    import dataclasses

    batch = Batch.encode(matrix, observations)
    groups = {"pool": list(range(len(observations)))}
    params = method.params
    if isinstance(params, H.HypothesesParams):  # the likelihoods are all it needs
        segs = _hypotheses(matrix, batch, dataclasses.replace(params, change_odds=float("inf")), groups, thresholds)
    else:
        scores = method.score(matrix, batch, params)
        segs = _averaged(matrix, batch, scores, verdicts(matrix, batch, scores, thresholds), groups, thresholds)
    return max(segs, key=lambda seg: len(seg.frames)).result

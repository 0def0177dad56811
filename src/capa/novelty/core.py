"""What every detector shares: encoding a batch of observations, scores, decisions."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from capa.core.errors import InputError
from capa.novelty.matrix import CountsMatrix

KNOWN, SIMILAR, UNFAMILIAR = "known", "similar", "unfamiliar"
DECISIONS_ORDER = (KNOWN, SIMILAR, UNFAMILIAR)


@dataclass(frozen=True)
class Thresholds:
    """s >= known: act with the policy; similar <= s < known: transfer; below: explore."""

    known: float = 0.9
    similar: float = 0.6

    def __post_init__(self) -> None:
        if not 0.0 <= self.similar <= self.known <= 1.0:
            raise InputError(
                f"thresholds must satisfy 0 <= similar <= known <= 1 (got similar={self.similar}, known={self.known})"
            )

    def decide(self, s: np.ndarray) -> np.ndarray:
        return np.where(s >= self.known, KNOWN, np.where(s >= self.similar, SIMILAR, UNFAMILIAR))


@dataclass(frozen=True)
class Batch:
    """B observations as unique normalised words, the known ones as matrix columns."""

    words: list[list[str]]  # W per observation, unique, first-seen order
    ids: np.ndarray  # known word columns, all observations concatenated
    owner: np.ndarray  # observation of each entry of `ids`
    n_words: np.ndarray  # (B,) |W|
    n_known: np.ndarray  # (B,) |W ∩ V|
    # What is found from the words alone, for the matrix they were encoded against (pooling's
    # pairs), kept while the batch lives: a batch is scored under many settings by the self-fit.
    cache: dict = field(default_factory=dict, compare=False, repr=False)

    @classmethod
    def encode(cls, matrix: CountsMatrix, observations: Sequence[Sequence[str]]) -> Batch:
        words = [list(dict.fromkeys(obs)) for obs in observations]
        ids, owner, n_known = [], [], []
        vocab = matrix.vocab
        for b, w in enumerate(words):
            known = [vocab[x] for x in w if x in vocab]
            ids.extend(known)
            owner.extend([b] * len(known))
            n_known.append(len(known))
        return cls(
            words=words,
            ids=np.asarray(ids, dtype=np.int64),
            owner=np.asarray(owner, dtype=np.int64),
            n_words=np.asarray([len(w) for w in words], dtype=np.float64),
            n_known=np.asarray(n_known, dtype=np.float64),
        )

    def __len__(self) -> int:
        return len(self.words)


@dataclass(frozen=True)
class Scores:
    """Per observation (rows) and task (columns): the pieces of Eq. 2 and the similarity."""

    jaccard: np.ndarray  # (B, K) J_i
    loglik: np.ndarray  # (B, K) log prod P(w|T_i), -inf where a factor is 0
    posterior: np.ndarray  # (B, K) P(T_i|W), rows sum to 1 or are all 0
    similarity: np.ndarray  # (B, K) s_i; the best task is its argmax
    # (B,) the scalar the thresholds cut, where a method decides on more than the best task's
    # s_i (`hypotheses`: P(known) + similar_at P(derived)); None: the best task's s_i.
    decision: np.ndarray | None = None
    # `hypotheses` only: (B, K) P(S_i | W), a new task derived from T_i; (B,) P(U | W).
    derived: np.ndarray | None = None
    unrelated: np.ndarray | None = None
    # (B,) how many other frames of the batch each frame's evidence was pooled with (`pooling`).
    pooled: np.ndarray | None = None
    # `hypotheses` only: (B,) P(known) and P(derived), the outcomes s is made of
    # (`hypotheses.decision_scalar`: the best task and the tasks the frame is strong evidence for).
    outcome_known: np.ndarray | None = None
    outcome_derived: np.ndarray | None = None


def posterior_from_loglik(loglik: np.ndarray) -> np.ndarray:
    """Normalise exp(loglik) per row in log space; a row of all -inf gives all zeros."""
    if loglik.shape[1] == 0:
        return np.zeros_like(loglik)
    top = loglik.max(axis=1, keepdims=True)
    top[~np.isfinite(top)] = 0.0  # all -inf: exp(-inf) = 0 everywhere, no NaN
    weights = np.exp(loglik - top)
    total = weights.sum(axis=1, keepdims=True)
    total[total == 0] = 1.0
    return weights / total


@dataclass(frozen=True)
class Result:
    """One observation's verdict."""

    words: list[str]
    new_words: list[str]
    task: str | None
    task_index: int | None
    similarity: float  # s, the scalar the thresholds cut
    decision: str
    # `hypotheses`: P(known), P(derived) (the outcomes s is made of), and P(U | W).
    outcomes: dict[str, float] | None = None
    pooled_with: int = 0  # other frames of the batch whose evidence this verdict includes

    def as_dict(self) -> dict:
        out = {
            "task": self.task,
            "similarity": round(self.similarity, 6),
            "decision": self.decision,
            "keywords": self.words,
            "new_keywords": self.new_words,
        }
        if self.outcomes is not None:
            out.update({k: round(v, 6) for k, v in self.outcomes.items()})
            out["pooled_with"] = self.pooled_with
        return out


def verdicts(matrix: CountsMatrix, batch: Batch, scores: Scores, thresholds: Thresholds) -> list[Result]:
    n, k = len(batch), matrix.n_tasks
    best = scores.similarity.argmax(axis=1) if k else np.zeros(n, dtype=int)
    s = scores.similarity[np.arange(n), best] if k else np.zeros(n)
    has_task = s > 0.0
    if scores.decision is not None:
        s = scores.decision
    decisions = np.where(has_task, thresholds.decide(s), UNFAMILIAR)

    def outcomes(b: int) -> dict[str, float] | None:
        if scores.outcome_known is None or scores.outcome_derived is None or scores.unrelated is None or not k:
            return None
        return {
            "p_known": float(scores.outcome_known[b]),
            "p_derived": float(scores.outcome_derived[b]),
            "p_unrelated": float(scores.unrelated[b]),
        }

    return [
        Result(
            words=words,
            new_words=[w for w in words if w not in matrix.vocab],
            task=matrix.task_names[best[b]] if has_task[b] else None,
            task_index=int(best[b]) if has_task[b] else None,
            similarity=float(s[b]) if has_task[b] else 0.0,
            decision=str(decisions[b]),
            outcomes=outcomes(b),
            pooled_with=int(scores.pooled[b]) if scores.pooled is not None else 0,
        )
        for b, words in enumerate(batch.words)
    ]

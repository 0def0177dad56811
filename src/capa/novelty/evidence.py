"""Method `evidence`: the seed's Eq. 2 shape, mended where it breaks on real keyword streams.

Two failures of `paper` on noisy observations motivate it:
1. With alpha = 0 one keyword that the right task never saw (a vision model's hallucination,
   a rare word) zeroes that task's likelihood, so the best task is lost. Here P(w|T_i) is
   Dirichlet-smoothed toward the KB-wide word distribution:
       P(w|T_i) = (c(w,T_i) + mu p_bg(w)) / (N_i + mu),  p_bg(w) = (C_w + 1) / (C + |V|),
   C_w the word's count over all tasks, C their sum, mu = mu_share x the mean N_i (scale-free:
   a KB ten times larger smooths the same).
2. J counts a known word that a task lacks exactly like a word nobody has seen. But a word the
   KB knows from another task is weak evidence of novelty (it is often noise), while a word
   nobody has seen is strong evidence. Coverage gives it partial credit beta:
       C_i = (|W ∩ V_i| + beta |W ∩ (V \\ V_i)|) / |W|.
Similarity s_i = C_i * P(T_i|W), the posterior over tasks with a uniform prior (Eq. 5-6).
Thresholds default to the seed's 0.9 / 0.6 and are best fitted on held-out labelled data with
`capa kb calibrate`. On `capa kb synth` streams it beats `paper` in decision and best-task
accuracy; `benchmarks/accuracy.py` prints both.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from capa.core.errors import InputError
from capa.novelty.core import Batch, Scores, posterior_from_loglik
from capa.novelty.matrix import CountsMatrix
from capa.novelty.paper import hits_matrix


@dataclass(frozen=True)
class EvidenceParams:
    beta: float = 0.7  # credit for a word the KB knows, but not from this task
    mu_share: float = 0.05  # Dirichlet prior strength, as a share of the mean task size

    def __post_init__(self) -> None:
        if not 0.0 <= self.beta <= 1.0:
            raise InputError(f"--beta must be in [0, 1] (got {self.beta})")
        if self.mu_share <= 0:
            raise InputError(f"--mu-share must be > 0 (got {self.mu_share})")


def _lift(matrix: CountsMatrix, scale: float) -> np.ndarray:
    """log(1 + c / (mu p_bg(w))) for every entry: fixed for a KB snapshot and mu, so cached."""
    key = ("evidence-lift", scale)
    if key not in matrix.derived:
        prior = scale * (matrix.word_totals[matrix.entry_columns()] + 1.0)
        matrix.derived[key] = np.log1p(matrix.counts / prior)
    return matrix.derived[key]


def scores(matrix: CountsMatrix, batch: Batch, params: EvidenceParams = EvidenceParams()) -> Scores:
    b, k = len(batch), matrix.n_tasks
    if k == 0:
        empty = np.zeros((b, 0))
        return Scores(empty, empty, empty, empty)
    hits, flat, _, position = hits_matrix(matrix, batch)
    n_known = batch.n_known[:, None]
    mu = params.mu_share * max(float(matrix.totals.mean()), 1.0)
    # log P(w|T_i) = log(mu p_bg(w)) - log(N_i + mu) + log(1 + c / (mu p_bg(w))) where c > 0,
    # with mu p_bg(w) = scale (C_w + 1).
    scale = mu / (matrix.grand_total + matrix.n_words)
    base = np.bincount(batch.owner, weights=np.log(scale * (matrix.word_totals[batch.ids] + 1.0)), minlength=b)
    lift = np.bincount(flat, weights=_lift(matrix, scale)[position], minlength=b * k)
    loglik = base[:, None] + lift.reshape(b, k) - n_known * np.log(matrix.totals + mu)[None, :]
    posterior = posterior_from_loglik(loglik)
    credit = hits + params.beta * (n_known - hits)
    coverage = credit / np.maximum(batch.n_words, 1.0)[:, None]
    return Scores(jaccard=coverage, loglik=loglik, posterior=posterior, similarity=coverage * posterior)

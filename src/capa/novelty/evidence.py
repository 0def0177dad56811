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

from capa.errors import InputError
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


def scores(matrix: CountsMatrix, batch: Batch, params: EvidenceParams = EvidenceParams()) -> Scores:
    b, k = len(batch), matrix.n_tasks
    hits, flat, word, count = hits_matrix(matrix, batch)
    n_known = batch.n_known[:, None]
    if k == 0:
        empty = np.zeros((b, 0))
        return Scores(empty, empty, empty, empty)
    total = matrix.word_totals.sum()
    p_bg = (matrix.word_totals + 1.0) / (total + matrix.n_words)
    mu = params.mu_share * max(float(matrix.totals.mean()), 1.0)
    # log P(w|T_i) = log(mu p_bg(w)) - log(N_i + mu) + log(1 + c / (mu p_bg(w))) where c > 0.
    prior_mass = mu * p_bg
    base = np.bincount(batch.owner, weights=np.log(prior_mass[batch.ids]), minlength=b)
    lift = np.bincount(flat, weights=np.log1p(count / prior_mass[word]), minlength=b * k)
    loglik = base[:, None] + lift.reshape(b, k) - n_known * np.log(matrix.totals + mu)[None, :]
    posterior = posterior_from_loglik(loglik)
    n_words = batch.n_words[:, None]
    credit = hits + params.beta * (n_known - hits)
    coverage = np.divide(credit, n_words, out=np.zeros_like(credit), where=n_words > 0)
    return Scores(jaccard=coverage, loglik=loglik, posterior=posterior, similarity=coverage * posterior)

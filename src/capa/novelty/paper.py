"""Method `paper`: seed 000 (CAPA-AI) Eq. 1-6, with its ambiguities resolved as follows.

- V_i: words with c(w,T_i) > 0; N_i = sum_w c(w,T_i); V: the whole KB vocabulary; W: the
  observation's unique normalised words.
- Eq. 4: P(w|T_i) = (c(w,T_i) + alpha) / (N_i + alpha |V|), for w in W ∩ V. alpha = 0 is the
  seed; alpha > 0 smooths. Words of W outside V are left out of the product (Eq. 1): no
  task has seen them, they are new, and they lower J instead.
- Eq. 6 gives every task the same prior, so Eq. 1/5 normalise prod_w P(w|T_i) over tasks:
  P(T_i|W) = L_i / sum_k L_k, computed from log L_i. If every L_i is 0 the posterior is all
  zeros and the decision is `unfamiliar`.
- Eq. 3: J_i = |W ∩ V_i| / |W|, reading the seed's union(T, W) as all unique words of the
  observation, known or new - the reading under which Fig. 2's "100 % overlap" is possible.
  `jaccard="classic"` gives |W ∩ V_i| / |W ∪ V_i|.
- Eq. 2: s_i = J_i * P(T_i|W); the best task is argmax_i s_i.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from capa.core.errors import InputError
from capa.novelty.core import Batch, Scores, posterior_from_loglik
from capa.novelty.matrix import CountsMatrix

JACCARD_MODES = ("observation", "classic")


@dataclass(frozen=True)
class PaperParams:
    alpha: float = 0.0  # Eq. 4 additive smoothing; 0 is the seed
    jaccard: str = "observation"  # Eq. 3 denominator: |W| (observation) or |W ∪ V_i| (classic)

    def __post_init__(self) -> None:
        if self.alpha < 0:
            raise InputError(f"--alpha must be >= 0 (got {self.alpha})")
        if self.jaccard not in JACCARD_MODES:
            raise InputError(f"--jaccard must be one of {', '.join(JACCARD_MODES)}")


def hits_matrix(matrix: CountsMatrix, batch: Batch) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """|W ∩ V_i| per (observation, task), and the gathered entries for further sums.

    Returns (hits, flat (observation, task) cell of each entry, its word, its position).
    """
    b, k = len(batch), matrix.n_tasks
    owner, task, word, position = matrix.gather(batch.ids, batch.owner)
    flat = owner * k + task
    hits = np.bincount(flat, minlength=b * k).reshape(b, k).astype(np.float64)
    return hits, flat, word, position


def jaccard(matrix: CountsMatrix, batch: Batch, hits: np.ndarray, mode: str) -> np.ndarray:
    n_words = np.maximum(batch.n_words, 1.0)[:, None]  # no words: no hits, J = 0
    if mode == "classic":
        return hits / (n_words + matrix.sizes[None, :] - hits)
    return hits / n_words


def scores(matrix: CountsMatrix, batch: Batch, params: PaperParams = PaperParams()) -> Scores:
    b, k = len(batch), matrix.n_tasks
    hits, flat, _, position = hits_matrix(matrix, batch)
    n_known = batch.n_known[:, None]
    alpha = params.alpha
    if alpha == 0.0:
        # log prod c/N over W ∩ V; a word of W ∩ V missing from V_i makes the product 0.
        weights = matrix.log_counts[position]
        sum_log = np.bincount(flat, weights=weights, minlength=b * k).reshape(b, k)
        loglik = sum_log - n_known * matrix.log_totals[None, :]
        loglik[hits < n_known] = -np.inf
    else:
        # Every word of W ∩ V contributes log alpha, plus log(1 + c/alpha) where c > 0.
        extra = np.log1p(matrix.counts[position] / alpha)
        sum_log = np.bincount(flat, weights=extra, minlength=b * k).reshape(b, k)
        denom = np.log(matrix.totals + alpha * matrix.n_words)[None, :]
        loglik = sum_log + n_known * (np.log(alpha) - denom)
    loglik[batch.n_known == 0] = 0.0  # the empty product over no known words is 1
    posterior = posterior_from_loglik(loglik)
    jac = jaccard(matrix, batch, hits, params.jaccard)
    return Scores(jaccard=jac, loglik=loglik, posterior=posterior, similarity=jac * posterior)

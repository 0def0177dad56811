"""Method `hypotheses`: the posterior over the three outcomes a detection decides between.

An observation W (its unique normalised words) was made by one of 2K + 1 hypotheses:
- K_i, known task T_i: words from T_i, a share `eps` of them strays (hallucinations,
  synonyms), `eta` of the strays words nobody has seen;
- S_i, a new task derived from T_i: a share lambda of words from T_i, the rest words T_i
  never had, `rho` of those unseen by the KB; lambda uniform on a grid over
  [lambda_min, lambda_max] (integrated out);
- U, an unrelated new task: words from the KB-wide background (scene words every task
  shares weigh most there), `rho_u` of its words unseen; with `breadth` = g > 0 a known word w
  is drawn from p_bg(w) r(w) / Z, r(w) = (share of tasks using w)^g, Z = sum of p_bg r: a new
  task shares the room and the person with the known ones, not one task's activity words.
With `spread` > 0 the unseen shares are not points: U's likelihood is averaged over
rho_u +- spread (6 points) and S's over rho +- spread (3 points, beside lambda's 6), since a
new task brings as many unseen words as it does, not the KB's estimate of them; a pooled
group of frames shares one point (its lambda and rho), as one new task does.

Every hypothesis is a mixture over the same word space, so per word w in the vocabulary V
    P(w | h, T_i) = a_h p_i(w) + b_h p_bg(w),    P(an unseen word | h) = u_h,
with a_h + b_h + u_h = 1:  K: (1-eps, eps(1-eta), eps eta);  S(lambda): (lambda,
(1-lambda)(1-rho), (1-lambda) rho);  U: (0, 1-rho_u, rho_u). p_i is T_i's distribution,
Dirichlet-smoothed toward the background as in `evidence`:
    p_i(w) = (c(w,T_i) + mu p_bg(w)) / (N_i + mu),   p_bg(w) = (C_w + 1) / (C + |V|).
A word's evidence for T_i is its lift p_i(w) / p_bg(w): a scene word every task has lifts
no task, so it carries little weight; each informative word multiplies the odds, so the
confidence grows with their number. Unseen words are the main evidence for S and U.

The prior is `prior_known` / `prior_similar` / `prior_unfamiliar`, spread evenly over the
tasks within K and S (the seed's Eq. 6). The best task is i* = argmax_i P(K_i) + P(S_i),
and the decision scalar is
    s = P(K | W) + similar_at * P(S | W),   at most similar_at where P(S) > P(K) or P(S_i*) > P(K_i*),
P(K | W) the sum of P(K_i | W) over i* and every task the frame is strong evidence for
(P(W | K_i) / P(W | U) >= `evidence_odds`), P(S | W) likewise (`decision_scalar`):
1 for a sure known task, `similar_at` for a sure derived one, 0 for a sure unrelated one,
so the threshold machinery of `paper` applies; the cap and a known threshold above
similar_at make "known" impossible where the derived hypothesis outweighs the known one.
A frame surely of one of two near-identical tasks is known; words that fit every task
equally (a lone "person") are evidence for none, and leave s at the best task's small share.
In a batch, frames that share `pool` or more words the KB has never seen, words rare in the
batch or much of what the two hold (frames of one new task, not of two new tasks in one new
place), are judged on their evidence summed (`capa.novelty.pooling`); `pool` = 0 judges each alone.
Summed evidence is only as good as the model: the KB's self-fit turns pooling on (its shares
are the KB's own), the packaged shares judge each frame alone.
The KB fits its own shares and thresholds at `kb build` (`capa.novelty.selfcal`); the packaged
ones (`DEFAULT_THRESHOLDS`, fitted once on held-out activity worlds, see docs/novelty.md) serve
a KB too small to fit; `capa kb calibrate STREAM` fits thresholds on labelled data.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import ClassVar

import numpy as np

from capa.core.errors import InputError
from capa.novelty import HYPOTHESES_THRESHOLDS, pooling, usage
from capa.novelty.core import Batch, Scores
from capa.novelty.matrix import CountsMatrix
from capa.novelty.paper import hits_matrix

DEFAULT_THRESHOLDS = HYPOTHESES_THRESHOLDS


@dataclass(frozen=True)
class HypothesesParams:
    eps: float = 0.05  # share of a known task's words that are strays
    eta: float = 0.3  # share of those strays that the KB has never seen
    lambda_min: float = 0.5  # parent share of a derived task's words: lowest ...
    lambda_max: float = 0.85  # ... and highest (uniform in between)
    rho: float = 0.7  # share of a derived task's own words that the KB has never seen
    rho_u: float = 0.35  # share of an unrelated task's words that the KB has never seen
    prior_known: float = 0.5
    prior_similar: float = 0.3
    prior_unfamiliar: float = 0.2
    mu_share: float = 0.05  # Dirichlet prior strength, as a share of the mean task size
    similar_at: float = 0.75  # where a sure derived task sits on the similarity scale
    change_odds: float = 20.0  # Bayes factor from which a frame starts a new segment of its clip
    breadth: float = 0.0  # an unrelated task's known words: weighted by (share of tasks using them)^breadth
    # Bayes factor against U from which a task's P(K_i), P(S_i) count towards s beside the best
    # task's (20: "strong" evidence on Kass and Raftery's scale; 1e300 turns it into the best task alone)
    evidence_odds: float = 20.0
    pool: float = 0.0  # frames sharing this many unseen words pool their evidence (`pooling`); 0: each alone
    # Half-width of the range a new task's unseen share is integrated over, around rho_u (for U)
    # and rho (for S); 0: the point value. A new task brings as many unseen words as it does,
    # not the KB's estimate: with a range, U and S each fit a pooled group's own share.
    spread: float = 0.0
    # 1: which tasks use a word is read by rate, not by the tasks that have it (`usage`), for a
    # KB whose tasks share their vocabulary; the self-fit decides it.
    by_rate: float = 0.0
    thresholds: ClassVar[tuple[float, float]] = DEFAULT_THRESHOLDS
    thresholds_from: ClassVar[str] = "fitted on held-out worlds"

    def __post_init__(self) -> None:
        shares = {
            "eps": self.eps,
            "eta": self.eta,
            "rho": self.rho,
            "rho_u": self.rho_u,
            "lambda_min": self.lambda_min,
            "lambda_max": self.lambda_max,
        }
        for name, value in shares.items():
            if not 0.0 < value < 1.0:
                raise InputError(f"{name} must be in (0, 1) (got {value})")
        if self.lambda_min > self.lambda_max:
            raise InputError("lambda_min must be <= lambda_max")
        priors = (self.prior_known, self.prior_similar, self.prior_unfamiliar)
        if not all(p > 0 for p in priors):
            raise InputError("the priors must be > 0")
        if self.mu_share <= 0:
            raise InputError(f"--mu-share must be > 0 (got {self.mu_share})")
        if not 0.0 <= self.spread < 0.5:
            raise InputError(f"spread must be in [0, 0.5) (got {self.spread})")
        if self.by_rate not in (0.0, 1.0):
            raise InputError(f"by_rate must be 0 or 1 (got {self.by_rate})")
        if not 0.0 <= self.breadth <= 4.0:
            raise InputError(f"breadth must be in [0, 4] (got {self.breadth})")
        if not (self.pool == 0 or (self.pool >= 1 and float(self.pool).is_integer())):
            raise InputError(f"pool must be 0 (off) or a whole number of shared words >= 1 (got {self.pool})")
        if not self.evidence_odds >= 1.0:
            raise InputError(f"evidence_odds must be >= 1 (got {self.evidence_odds})")
        if not self.change_odds >= 1.0:
            raise InputError(f"change_odds must be >= 1 (got {self.change_odds})")
        if not 0.0 < self.similar_at < 1.0:
            raise InputError(f"similar_at must be in (0, 1) (got {self.similar_at})")

    def components(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(a, b, u) of K, then of each grid point (lambda, rho) of S."""
        shares = np.linspace(self.lambda_min, self.lambda_max, 6)
        lam, rho = (x.ravel() for x in np.meshgrid(shares, self.unseen_grid(self.rho, 3)))
        a = np.concatenate([[1 - self.eps], lam])
        b = np.concatenate([[self.eps * (1 - self.eta)], (1 - lam) * (1 - rho)])
        u = np.concatenate([[self.eps * self.eta], (1 - lam) * rho])
        return a, b, u

    def unseen_grid(self, centre: float, points: int) -> np.ndarray:
        """The unseen shares a new task's likelihood is averaged over: `centre` +- `spread`."""
        if not self.spread:
            return np.array([centre])
        return np.linspace(max(0.02, centre - self.spread), min(0.98, centre + self.spread), points)


def _background(matrix: CountsMatrix) -> np.ndarray:
    """p_bg(w) = (C_w + 1) / (C + |V|), every word's KB-wide share, add-one smoothed."""
    return (matrix.word_totals + 1.0) / (matrix.grand_total + matrix.n_words)


def _ratio(matrix: CountsMatrix, mu: float) -> np.ndarray:
    """c / ((N_i + mu) p_bg(w)) for every entry: fixed for a KB snapshot and mu, so cached."""
    key = ("hypotheses-ratio", mu)
    if key not in matrix.derived:
        p_bg = _background(matrix)
        task_of = matrix.task_index
        matrix.derived[key] = matrix.counts / ((matrix.totals[task_of] + mu) * p_bg[matrix.entry_columns()])
    return matrix.derived[key]


def _breadth(matrix: CountsMatrix, gamma: float, by_rate: bool) -> np.ndarray:
    """log (r(w) / Z) per word, r(w) = (share of tasks that use w)^gamma, Z = sum of p_bg r: an
    unrelated task's known word relative to the background, cached per KB snapshot. What
    "use" means is `usage`'s: the tasks that have the word, or with `by_rate` (a vocabulary
    every task shares) the tasks that show it at their mean rate or more."""
    key = ("hypotheses-breadth", gamma, by_rate)
    if key not in matrix.derived:
        r = (usage.users(matrix, by_rate) / max(matrix.n_tasks, 1)) ** gamma
        p_bg = _background(matrix)
        matrix.derived[key] = np.log(r) - np.log(float((p_bg * r).sum()))
    return matrix.derived[key]


def _logsumexp(x: np.ndarray, axis: int) -> np.ndarray:
    top = x.max(axis=axis, keepdims=True)
    return np.squeeze(top, axis) + np.log(np.exp(x - top).sum(axis=axis))


@dataclass(frozen=True)
class Posterior:
    """Per observation: log P(W | K_i), log P(W | S_i), log P(W | U), and the posteriors."""

    loglik_known: np.ndarray  # (B, K)
    loglik_similar: np.ndarray  # (B, K)
    loglik_unfamiliar: np.ndarray  # (B,)
    known: np.ndarray  # (B, K) P(K_i | W)
    similar: np.ndarray  # (B, K) P(S_i | W)
    unfamiliar: np.ndarray  # (B,) P(U | W)

    def rows(self, index: np.ndarray | list[int]) -> Posterior:
        """The same for the observations `index` only (a clip segment's frames)."""
        return Posterior(*(getattr(self, f.name)[index] for f in fields(self)))


def likelihoods(
    matrix: CountsMatrix, batch: Batch, params: HypothesesParams
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """log P(W | K_i), log P(W | S_i), log P(W | U), each up to the same constant per row
    (sum over W ∩ V of log p_bg(w), and the unseen words' common density, cancel)."""
    return marginal(*grid_likelihoods(matrix, batch, params))


def grid_likelihoods(matrix: CountsMatrix, batch: Batch, params: HypothesesParams) -> tuple[np.ndarray, np.ndarray]:
    """(G, B, K) log P(W | K_i) (row 0), then log P(W | S_i, lambda_g, rho_g) for each grid
    point; and (Gu, B) log P(W | U, rho_u_g) for each unseen share of U's grid (one point
    without `spread`): before the grids are integrated out (`marginal`)."""
    b, k = len(batch), matrix.n_tasks
    a, bb, u = params.components()  # (G,)
    mu = params.mu_share * max(float(matrix.totals.mean()), 1.0)
    # a_gi: the mixture at a word task i never had, relative to p_bg(w).
    base = a[:, None] * (mu / (matrix.totals + mu))[None, :] + bb[:, None]  # (G, K)
    _, flat, _, position = hits_matrix(matrix, batch)
    ratio = _ratio(matrix, mu)[position]  # (E,)
    task_of = flat % k if k else flat
    lifts = np.log1p(a[:, None] * ratio[None, :] / base[:, task_of])  # (G, E)
    sums = np.zeros((len(a), b * k))
    for g in range(len(a)):
        sums[g] = np.bincount(flat, weights=lifts[g], minlength=b * k)
    n_known = batch.n_known
    n_new = batch.n_words - batch.n_known
    loglik = (
        sums.reshape(len(a), b, k)
        + n_known[None, :, None] * np.log(base)[:, None, :]
        + n_new[None, :, None] * np.log(u)[:, None, None]
    )  # (G, B, K)
    rho_u = params.unseen_grid(params.rho_u, 6)[:, None]
    unfamiliar = n_known[None, :] * np.log(1 - rho_u) + n_new[None, :] * np.log(rho_u)  # (Gu, B)
    if params.breadth:
        unfamiliar = unfamiliar + np.bincount(
            batch.owner, weights=_breadth(matrix, params.breadth, bool(params.by_rate))[batch.ids], minlength=b
        )
    return loglik, unfamiliar


def marginal(loglik: np.ndarray, unfamiliar: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`grid_likelihoods` with S's (lambda, rho) and U's rho_u integrated out (uniform over
    their grids)."""
    similar = _logsumexp(loglik[1:], axis=0) - np.log(len(loglik) - 1)
    return loglik[0], similar, _logsumexp(unfamiliar, axis=0) - np.log(len(unfamiliar))


def log_prior(params: HypothesesParams, k: int) -> np.ndarray:
    """(2K + 1,) log prior of K_1..K_k, S_1..S_k, U: each outcome's share spread over the tasks."""
    total = params.prior_known + params.prior_similar + params.prior_unfamiliar
    return np.concatenate(
        [
            np.full(k, np.log(params.prior_known / total / k)),
            np.full(k, np.log(params.prior_similar / total / k)),
            [np.log(params.prior_unfamiliar / total)],
        ]
    )


def posterior(
    matrix: CountsMatrix,
    batch: Batch,
    params: HypothesesParams,
    loglik: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> Posterior:
    known, similar, unfamiliar = loglik if loglik is not None else likelihoods(matrix, batch, params)
    k = matrix.n_tasks
    logits = np.concatenate([known, similar, unfamiliar[:, None]], axis=1) + log_prior(params, k)[None, :]
    logits -= logits.max(axis=1, keepdims=True)
    p = np.exp(logits)
    p /= p.sum(axis=1, keepdims=True)
    return Posterior(known, similar, unfamiliar, p[:, :k], p[:, k : 2 * k], p[:, 2 * k])


def decision_scalar(
    post: Posterior, best: np.ndarray, params: HypothesesParams
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(P(known), P(derived), s) per row: each outcome's posterior over the best task and the
    tasks the frame is strong evidence for (log P(W | h_i) - log P(W | U) >= log
    evidence_odds), s = P(known) + similar_at P(derived). A frame surely of one of a few
    near-identical tasks is then known, which the best task's share alone is not (it splits);
    a frame that says nothing (a lone scene word) leaves every task near U and is judged on
    the best task alone, not on the prior summed over the tasks. Never "known" against the
    posterior: where the derived outcome outweighs the known one, so summed or for the best
    task, s sits at most where a sure derived task does."""
    rows = np.arange(len(best))
    strong = np.log(params.evidence_odds)
    unrelated = post.loglik_unfamiliar[:, None]
    counts_k = post.loglik_known - unrelated >= strong
    counts_s = post.loglik_similar - unrelated >= strong
    counts_k[rows, best] = counts_s[rows, best] = True
    known = (post.known * counts_k).sum(axis=1)
    derived = (post.similar * counts_s).sum(axis=1)
    s = known + params.similar_at * derived
    derived_wins = (derived > known) | (post.similar[rows, best] > post.known[rows, best])
    return known, derived, np.where(derived_wins, np.minimum(s, params.similar_at), s)


def from_posterior(
    matrix: CountsMatrix,
    batch: Batch,
    post: Posterior,
    params: HypothesesParams,
    pooled: np.ndarray | None = None,
) -> Scores:
    hits, _, _, _ = hits_matrix(matrix, batch)
    coverage = hits / np.maximum(batch.n_words, 1.0)[:, None]  # J = |W ∩ V_i| / |W|, Eq. 3
    best = (post.known + post.similar).argmax(axis=1)
    known, derived, decision = decision_scalar(post, best, params)
    return Scores(
        jaccard=coverage,
        loglik=post.loglik_known,
        posterior=post.known,
        similarity=post.known + post.similar,
        decision=decision,
        derived=post.similar,
        unrelated=post.unfamiliar,
        pooled=pooled,
        outcome_known=known,
        outcome_derived=derived,
    )


def scores(matrix: CountsMatrix, batch: Batch, params: HypothesesParams = HypothesesParams()) -> Scores:
    b, k = len(batch), matrix.n_tasks
    if k == 0:
        empty = np.zeros((b, 0))
        return Scores(empty, empty, empty, empty, decision=np.zeros(b))
    per_share, unfamiliar = grid_likelihoods(matrix, batch, params)
    pooled = None
    if params.pool and b > 1:
        per_share, unfamiliar, pooled = _pooled(
            per_share, unfamiliar, pooling.neighbours(matrix, batch, int(params.pool))
        )
    loglik = marginal(per_share, unfamiliar)
    return from_posterior(matrix, batch, posterior(matrix, batch, params, loglik), params, pooled)


def _pooled(
    per_share: np.ndarray, unfamiliar: np.ndarray, pairs: tuple[np.ndarray, np.ndarray]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`grid_likelihoods` summed over each frame's neighbours at each grid point (the frames
    of one new task share its parent share and unseen share; the grids are integrated
    afterwards), and how many neighbours each frame has."""
    g, b, k = per_share.shape
    stacked = np.concatenate([per_share.transpose(1, 0, 2).reshape(b, g * k), unfamiliar.T], axis=1)
    stacked, count = pooling.summed(stacked, pairs)
    return stacked[:, : g * k].reshape(b, g, k).transpose(1, 0, 2), stacked[:, g * k :].T, count

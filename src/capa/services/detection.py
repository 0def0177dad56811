"""`capa detect` and `capa kb calibrate`: novelty detection over the stored AKB.

The counts are loaded once into a `CountsMatrix` and reused until the KB's revision moves,
so a stream of detections costs one SQL read, not one per observation.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from sqlalchemy import insert

from capa.core.errors import CapaError, InputError
from capa.kb.base import KnowledgeBase
from capa.kb.models import Calibration, Detection, utcnow
from capa.kb.queries import SELF, counts_snapshot, latest_calibration
from capa.kb.records import ObservationRecord, keyword_counts
from capa.kb.store import add_observations, counts_state
from capa.novelty.core import Batch, Result, Scores, Thresholds, verdicts
from capa.novelty.evaluate import Truth, accuracy, calibrate
from capa.novelty.hypotheses import HypothesesParams
from capa.novelty.matrix import CountsMatrix
from capa.novelty.methods import Method, make_method
from capa.novelty.selfcal import FITTED, SelfCalConfig

log = logging.getLogger(__name__)
_warned: set[int] = set()  # calibrations already warned about in this process


def load_matrix(kb: KnowledgeBase) -> CountsMatrix:
    """The counts matrix at the KB's current revision, from cache when it has not moved.

    A process's first load tries the snapshot persisted by an earlier one
    (`capa.services.matrix_cache`); later loads in the same process read SQL."""
    with kb.begin() as conn:
        revision, token = counts_state(conn)
    cached = kb.cache.get("counts-matrix")
    if cached is not None and cached.revision == revision:
        return cached

    def read() -> CountsMatrix:
        with kb.begin() as conn:
            return CountsMatrix.from_snapshot(counts_snapshot(conn))

    if cached is None:
        from capa.services.matrix_cache import cached_matrix

        matrix = cached_matrix(kb, revision, token, read)
    else:
        matrix = read()
    kb.cache["counts-matrix"] = matrix
    return matrix


@dataclass(frozen=True)
class ThresholdChoice:
    thresholds: Thresholds
    source: str  # "given", "calibration #n", "default"


def self_calibrated(kb: KnowledgeBase, method: Method) -> tuple[Method, Calibration | None]:
    """`method` with the KB's own fit (`capa kb calibrate --self`) where it runs at its
    packaged parameters and the KB has fitted itself; else `method` unchanged."""
    if method.name != "hypotheses" or method.describe() != make_method(method.name).describe():
        return method, None
    with kb.begin() as conn:
        cal = latest_calibration(conn, method.name, None, kind=SELF)
    if cal is None:
        return method, None
    fitted = {k: v for k, v in cal.params.items() if k != "method"}
    unknown = sorted(set(fitted) - set(method.describe()))  # the packaged method names every parameter
    if unknown:
        # A newer capa fitted it (a fleet on one KB runs mixed versions): its thresholds go
        # with parameters this version cannot apply, so none of it is used.
        if cal.id not in _warned:
            _warned.add(cal.id)
            log.warning(
                "the KB's own fit (calibration #%s) has parameters this capa does not know (%s): a newer capa "
                "made it; the packaged settings are used",
                cal.id,
                ", ".join(unknown),
            )
        return method, None
    return make_method(method.name, **fitted), cal


def resolve(
    kb: KnowledgeBase, method: Method, known: float | None, similar: float | None
) -> tuple[Method, ThresholdChoice]:
    """The detector and thresholds to run: the KB's self-fit replaces packaged parameters;
    then flags win; then the latest labelled `capa kb calibrate` for these parameters; then
    the self-fit's thresholds; then the method's own (the seed's 0.9 / 0.6 for `paper`)."""
    method, self_cal = self_calibrated(kb, method)
    cal = None
    if known is None or similar is None:
        with kb.begin() as conn:
            defaults = make_method(method.name).describe()
            cal = latest_calibration(conn, method.name, method.describe(), defaults=defaults) or self_cal
    default, default_source = method.default_thresholds()
    k = known if known is not None else (cal.known_threshold if cal else default.known)
    s = similar if similar is not None else (cal.similar_threshold if cal else default.similar)
    if known is not None and similar is not None:
        source = "given"
    elif cal is not None:
        source = f"{'self-' if cal is self_cal else ''}calibration #{cal.id}"
    else:
        source = default_source
    return method, ThresholdChoice(Thresholds(k, s), source)


def self_calibrate(kb: KnowledgeBase, config: SelfCalConfig | None = None) -> dict:
    """Fit `hypotheses` on the KB's own labelled observations and store it as a calibration
    (kind self) that `capa detect` then uses; `CannotFit` for a KB too small to fit."""
    from capa.kb.queries import labelled_observations
    from capa.novelty.selfcal import fit

    matrix = load_matrix(kb)
    with kb.begin() as conn:
        done = latest_calibration(conn, "hypotheses", None, kind=SELF)
        # A re-run of the same build fits nothing new; a fit that predates a fitted parameter
        # (it lacks `pool`, say) is done again.
        if done is not None and done.kb_revision == matrix.revision and all(k in done.params for k in FITTED):
            return {
                "calibration": done.id,
                "kb_revision": done.kb_revision,
                "known": done.known_threshold,
                "similar": done.similar_threshold,
                "params": {k: done.params.get(k, getattr(HypothesesParams, k)) for k in FITTED},
                "accuracy": done.metrics["accuracy"],
                "recall": done.metrics["recall"],
                "provenance": done.metrics["provenance"],
                "unchanged": True,
            }
        observations = labelled_observations(conn)
    result = fit(observations, config or SelfCalConfig())
    method = make_method("hypotheses", **{k: getattr(result.params, k) for k in FITTED})
    metrics = {
        "kind": SELF,
        "accuracy": result.accuracy,
        "recall": result.recall,
        "simulated_frames": sum(result.provenance["frames"].values()),
        "provenance": result.provenance,
    }
    with kb.begin() as conn:
        cal_id = conn.execute(
            insert(Calibration).returning(Calibration.id),
            {
                "method": method.name,
                "known_threshold": result.known,
                "similar_threshold": result.similar,
                "params": method.describe(),
                "metrics": metrics,
                "kb_revision": matrix.revision,
                "created_at": utcnow(),
            },
        ).scalar_one()
    return {"calibration": cal_id, "kb_revision": matrix.revision, **result.as_dict(), "unchanged": False}


@dataclass(frozen=True)
class Detections:
    matrix: CountsMatrix
    batch: Batch
    scores: Scores
    results: list[Result]
    thresholds: ThresholdChoice
    method: Method

    def explain(self, index: int, top: int | None = 10) -> list[dict]:
        """The per-task pieces of Eq. 2 for observation `index`, best first."""
        s = self.scores
        order = np.argsort(-s.similarity[index], kind="stable")
        if top:
            order = order[:top]
        if s.derived is not None:  # hypotheses: each task's share of the posterior, not an s
            return [
                {
                    "task": self.matrix.task_names[i],
                    "jaccard": float(s.jaccard[index, i]),
                    "p_known": float(s.posterior[index, i]),
                    "p_derived": float(s.derived[index, i]),
                }
                for i in order
            ]
        return [
            {
                "task": self.matrix.task_names[i],
                "jaccard": float(s.jaccard[index, i]),
                "loglik": float(s.loglik[index, i]),
                "posterior": float(s.posterior[index, i]),
                "similarity": float(s.similarity[index, i]),
            }
            for i in order
        ]


def detect(
    kb: KnowledgeBase, method: Method, observations: Sequence[Sequence[str]], choice: ThresholdChoice
) -> Detections:
    matrix = load_matrix(kb)
    if matrix.n_tasks == 0:
        raise CapaError("the knowledge base has no tasks yet; build it first (capa kb build FILE.jsonl)")
    batch = Batch.encode(matrix, observations)
    scores = method(matrix, batch)
    return Detections(matrix, batch, scores, verdicts(matrix, batch, scores, choice.thresholds), choice, method)


def parse_keyword_list(text: str) -> list[str]:
    """`--keywords "cup, coffee, chair"`: comma- or line-separated phrases, normalised."""
    phrases = [p for part in text.splitlines() for p in part.split(",")]
    counts = keyword_counts(phrases)
    if not counts:
        raise InputError("no keywords left after normalisation (empty, or only stop words)")
    return list(counts)


def record(kb: KnowledgeBase, records: Sequence[ObservationRecord], found: Detections) -> None:
    """Log each detection with its observation, in one transaction."""
    params = {
        **found.method.describe(),
        "known": found.thresholds.thresholds.known,
        "similar": found.thresholds.thresholds.similar,
        "thresholds": found.thresholds.source,
    }
    with kb.begin() as conn:
        _, ids = add_observations(conn, records, "detect", count=False)
        now = utcnow()
        rows = [
            {
                "observation_id": obs_id,
                "task_id": int(found.matrix.task_ids[r.task_index]) if r.task_index is not None else None,
                "similarity": r.similarity,
                "decision": r.decision,
                "method": found.method.name,
                "params": params,
                "kb_revision": found.matrix.revision,
                "created_at": now,
            }
            for obs_id, r in zip(ids, found.results)
        ]
        conn.execute(insert(Detection), rows)


def fit_thresholds(
    kb: KnowledgeBase, method: Method, observations: Sequence[Sequence[str]], truths: Sequence[Truth]
) -> dict:
    """Fit and store the thresholds that maximise decision accuracy on a labelled stream, for
    the detector `capa detect` runs (the KB's self-fit where `method` is at its defaults)."""
    method, _ = self_calibrated(kb, method)
    choice = ThresholdChoice(*method.default_thresholds())
    found = detect(kb, method, observations, choice)
    best = np.array([r.similarity for r in found.results])
    before = accuracy(found.results, truths)
    thresholds, _ = calibrate(best, [t.decision for t in truths], known_above=getattr(method.params, "similar_at", 0.0))
    after_results = verdicts(found.matrix, found.batch, found.scores, thresholds)
    after = accuracy(after_results, truths)
    metrics = {"observations": len(truths), "before": before, "after": after}
    with kb.begin() as conn:
        cal_id = conn.execute(
            insert(Calibration).returning(Calibration.id),
            {
                "method": method.name,
                "known_threshold": thresholds.known,
                "similar_threshold": thresholds.similar,
                "params": method.describe(),
                "metrics": metrics,
                "kb_revision": found.matrix.revision,
                "created_at": utcnow(),
            },
        ).scalar_one()
    return {
        "calibration": cal_id,
        "method": method.name,
        "known": thresholds.known,
        "similar": thresholds.similar,
        "default_known": choice.thresholds.known,
        "default_similar": choice.thresholds.similar,
        "defaults_from": choice.source,
        **metrics,
    }

"""What `capa serve` does per request, without HTTP: the deployed agent as a session.

A session is one adapt run named "serve" (a restarted server continues it: its steps are the
server's detections, their `seq` the id a robot gives feedback for). Several servers on one KB
(a fleet) share that run: each step takes the KB's adapt lock and reads what the others wrote
(`Adapter.step`). Within a process, callers serialise the writing methods (the server holds one
lock); each commits whole.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

from capa.adapt.adapter import AdaptConfig
from capa.adapt.feedback import FEEDBACK_FIELDS
from capa.adapt.run import open_run
from capa.adapt.streams import Item
from capa.core.errors import CapaError
from capa.kb import adapt_store as store
from capa.kb.base import KnowledgeBase
from capa.kb.queries import task_id, task_ids, task_summaries, top_keywords
from capa.kb.records import ObservationRecord
from capa.novelty.clips import pooled_verdict
from capa.novelty.matrix import CountsMatrix
from capa.services.detection import load_matrix

if TYPE_CHECKING:
    from sqlalchemy import Connection

SOURCE = "serve"
RESULT = (
    "seq",
    "observation_id",
    "decision",
    "nearest_task",
    "similarity",
    "action",
    "chosen_set",
    "response",
    "new_task",
    "counted_task",
)


class KBView:
    """What the API reads: the AKB, and the detections of the run named "serve" (none yet: an
    empty list). `capa dashboard` is this alone, on a KB with no policy and no robot."""

    def __init__(self, kb: KnowledgeBase, run_id: int | None = None) -> None:
        self.kb = kb
        self.run_id = run_id

    def _run(self, conn: Connection) -> dict | None:
        if self.run_id is None:  # a dashboard: the serve run, once a server has made it
            return store.find_run(conn, {SOURCE: None})
        return store.get_run(conn, self.run_id)

    def tasks(self) -> list[dict]:
        with self.kb.begin() as conn:
            return task_summaries(conn)

    def task(self, name: str, top: int) -> dict | None:
        with self.kb.begin() as conn:
            tid = task_id(conn, name)
            if tid is None:
                return None
            total, words = top_keywords(conn, tid, top)
        summary = next((t for t in self.tasks() if t["task"] == name), {})
        return {
            **summary,
            "total": total,
            "top_keywords": [{"keyword": w, "count": c, "p": c / total if total else 0.0} for w, c in words],
        }

    def detections(self, since: int, limit: int) -> list[dict]:
        with self.kb.begin() as conn:
            run = self._run(conn)
            rows = store.steps_since(conn, run["id"], since, limit) if run else []
        out = []
        for r in rows:
            row = {k: r[k] for k in RESULT}
            row["task"] = row.pop("nearest_task")
            out.append({**row, **{k: r[k] for k in ("label", "truth", "detection_correct", "adaptation_correct")}})
        return out

    def position(self) -> int:
        """Observations the run has taken (the next one's seq)."""
        with self.kb.begin() as conn:
            run = self._run(conn)
        return int(run["position"]) if run else 0

    def health(self) -> dict:
        try:
            revision = self.kb.revision()
            with self.kb.begin() as conn:
                tasks = len(task_ids(conn))
                run = self._run(conn)
        except CapaError as err:
            return {"status": "error", "error": str(err)}
        observations = int(run["position"]) if run else 0  # the whole fleet's, in the run they share
        return {"status": "ok", "kb_revision": revision, "tasks": tasks, "observations": observations}


class ServeSession(KBView):
    def __init__(self, kb: KnowledgeBase, config: AdaptConfig | None = None) -> None:
        self.adapter, _ = open_run(kb, SOURCE, {SOURCE: None}, config or AdaptConfig())
        super().__init__(kb, self.adapter.run_id)

    def observe(self, keywords: Counter[str], source: str = SOURCE) -> dict:
        """Decide on one observation and store it all; what a robot needs back."""
        return self.observe_many([(keywords, source)])[0]

    def observe_many(
        self, jobs: Sequence[tuple[Counter[str], str]], after: Callable[[int, CountsMatrix], None] | None = None
    ) -> list[dict]:
        """Observations in order, in one transaction (group commit); each decided as if alone.
        Every service on the KB shares the run: each observation takes its next number under
        the adapt lock. `after(i, matrix)`: the counts as observation i left them."""
        items = [
            Item(keywords, None, None, None, ObservationRecord(keywords, source=source)) for keywords, source in jobs
        ]
        out = []
        for row in self.adapter.steps(items, after):
            result = {k: row[k] for k in RESULT}
            result["task"] = result.pop("nearest_task")
            out.append(result)
        return out

    def clip_verdict(self, frames: list[list[str]], matrix: CountsMatrix | None = None) -> dict:
        """The frames of one clip so far, their evidence combined (against `matrix`: the counts
        as the clip's newest frame left them; default: the KB's now)."""
        matrix = matrix if matrix is not None else load_matrix(self.kb)
        verdict = pooled_verdict(matrix, self.adapter.method, frames, self.adapter.thresholds.thresholds)
        return {
            "frames": len(frames),
            "task": verdict.task,
            "similarity": round(verdict.similarity, 6),
            "decision": verdict.decision,
        }

    def feedback(self, seq: int, label: str) -> dict | None:
        """The right task for step `seq`: the online update adapt makes. None: no such step."""
        try:
            row = self.adapter.learn_later(seq, label)
        except LookupError:
            return None
        return {k: row[k] for k in ("seq", *FEEDBACK_FIELDS)}

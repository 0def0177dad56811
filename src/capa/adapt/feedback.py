"""What a label's feedback corrects in `capa adapt` and `capa serve` (seed 000, Sec. V): the
counts and tasks the step made, and the policy - at once when the line has its label, or later
(`learn_later`, serve's POST /observations/{seq}/feedback) with the same corrections.

A mixin of `capa.adapt.adapter.Adapter`, which holds the state named below."""

from __future__ import annotations

from collections import Counter
from contextlib import AbstractContextManager
from dataclasses import asdict
from typing import TYPE_CHECKING

import numpy as np
from sqlalchemy import Connection

from capa.adapt.steps import Seen, seen_again
from capa.core.errors import CapaError
from capa.kb import adapt_store as store

if TYPE_CHECKING:
    from capa.adapt.akb import LiveAKB
    from capa.novelty.matrix import CountsMatrix
    from capa.novelty.methods import Method
    from capa.rl.taskset import policy as taskset
    from capa.rl.taskset import training as taskset_service


# What a label settles about a step: stored by `learn_later`, answered by serve's feedback route.
FEEDBACK_FIELDS = (
    "label",
    "truth",
    "reward",
    "detection_correct",
    "adaptation_correct",
    "counted_task",
    "new_task",
)


class Feedback:
    # The adapter's state these methods read and change (set by Adapter.__init__).
    akb: LiveAKB
    stored: taskset_service.StoredPolicy
    trainer: taskset.Trainer
    method: Method
    run_id: int
    policy_changed: bool

    if TYPE_CHECKING:  # the adapter's own, which these call

        def _free_slot(self, tid: int, parent_tid: int | None = None) -> None: ...
        def _features(self, seen: Seen) -> tuple[np.ndarray, np.ndarray]: ...
        def _judge(self, conn: Connection, seen: Seen) -> None: ...
        def _transaction(self) -> AbstractContextManager[tuple[Connection, CountsMatrix, int]]: ...

    def _learn(self, conn: Connection, seen: Seen) -> None:
        """The label's feedback: correct what was counted and made (the first case that
        applies), then teach the policy."""
        label = seen.item.label
        assert label is not None
        label_tid = seen.names.get(label)
        step = seen.step
        if seen.made is not None and label_tid is None and step.new_task != label:
            self._rename_made(conn, seen, label)
        elif seen.made is not None and label_tid is not None and step.action == "transfer":
            self._merge_made_back(conn, seen, label, label_tid)
        elif seen.candidate is not None and label_tid is not None:
            self._count_where_it_belongs(conn, seen, label, label_tid)
        elif seen.candidate is not None and step.action == "transfer":
            self._make_candidates_real(conn, seen, label)
        elif step.action == "act" and not step.adaptation_correct and label_tid not in (None, seen.chosen_tid):
            assert label_tid is not None
            self._rectify(conn, seen, label, label_tid)
        self._teach(seen, label_tid)

    def _rename_made(self, conn: Connection, seen: Seen, label: str) -> None:
        """Feedback names what the agent made up (a transfer, or a pooled explore task)."""
        assert seen.made is not None
        self.akb.rename_task(conn, seen.made, label)
        seen.step.counted_task = seen.step.new_task = label

    def _merge_made_back(self, conn: Connection, seen: Seen, label: str, label_tid: int) -> None:
        """It was a known task after all: the made task goes back into it."""
        assert seen.made is not None and seen.made_counts is not None
        self.akb.count(conn, seen.made, seen.made_counts, -1)
        self.akb.count(conn, label_tid, seen.made_counts)
        self.stored.slots[self.stored.slots.index(seen.made)] = None
        store.promote_task(conn, seen.made, label_tid)  # its candidates follow, before the delete frees them
        self.akb.delete_task(conn, seen.made)
        seen.step.counted_task, seen.step.new_task, self.policy_changed = label, None, True

    def _count_where_it_belongs(self, conn: Connection, seen: Seen, label: str, label_tid: int) -> None:
        """Not novel after all: counted in its task, no longer a candidate."""
        self.akb.count(conn, label_tid, seen.item.keywords)
        store.close_candidate(conn, self.run_id, seen.step.seq, label_tid)
        seen.step.counted_task = label

    def _make_candidates_real(self, conn: Connection, seen: Seen, label: str) -> None:
        """A task the AKB lacks, named by the label: the provisional task is real at once, with
        every open candidate the label names pooled into it."""
        assert seen.parent_tid is not None
        tid, name = self.akb.create_task(conn, label, "transfer", seen.parent_tid)
        group = store.open_candidates(conn, self.run_id, label=label)
        pooled: Counter[str] = Counter()
        for c in group:
            pooled.update(c["keywords"])
        self.akb.count(conn, tid, pooled)
        store.promote(conn, [c["id"] for c in group], tid)
        self._free_slot(tid, seen.parent_tid)
        seen.step.counted_task = seen.step.new_task = name

    def _rectify(self, conn: Connection, seen: Seen, label: str, label_tid: int) -> None:
        """Acted as the wrong known task: its keywords go where they belong."""
        assert seen.chosen_tid is not None
        self.akb.count(conn, seen.chosen_tid, seen.item.keywords, -1)
        self.akb.count(conn, label_tid, seen.item.keywords)
        seen.step.counted_task = label

    def _teach(self, seen: Seen, label_tid: int | None) -> None:
        """The policy learns from the verdict: right but not its own choice, or wrong."""
        if seen.action is None:
            return
        if seen.step.adaptation_correct and not seen.by_detector:
            return
        obs, mask = self._features(seen)
        if seen.step.adaptation_correct:  # right, but not the policy's choice: teach it
            self.trainer.feedback(obs, mask, seen.action, 1.0)
        else:
            self.trainer.feedback(obs, mask, seen.action, -1.0)
            if label_tid is not None and label_tid in self.stored.slots:
                self.trainer.feedback(obs, mask, self.stored.slots.index(label_tid), 1.0)
        self.stored.updates += 1
        self.policy_changed = True

    # --- feedback that comes later (capa serve) --------------------------------------------
    def learn_later(self, seq: int, label: str) -> dict:
        """The label of step `seq`, arriving after the step committed: the same scoring and the
        same corrections `_learn` makes at once, with the policy's features as the AKB is now.
        Returns the step's row as corrected."""
        with self._transaction() as (conn, matrix, _):
            row = store.step(conn, self.run_id, seq)
            if row is None:
                raise LookupError(seq)
            if row["label"] is not None:
                raise CapaError(f"observation {seq} has had its feedback ({row['label']!r})")
            seen = seen_again(conn, self.run_id, self.method, self.stored.slots, matrix, row, label)
            self._judge(conn, seen)
            self._learn(conn, seen)
            fixed = asdict(seen.step)
            store.update_step(conn, self.run_id, seq, {k: fixed[k] for k in FEEDBACK_FIELDS})
        return fixed

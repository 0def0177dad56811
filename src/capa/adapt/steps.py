"""What one `capa adapt` step works with: its row (`Step`), what it knows beyond the row
(`Seen`), and the rules that score it (seed 000's two accuracies)."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import TYPE_CHECKING

from sqlalchemy import select

from capa.adapt.streams import Item
from capa.kb.models import Task
from capa.kb.responses import EXPLORE
from capa.novelty.core import KNOWN, SIMILAR, UNFAMILIAR, Scores
from capa.novelty.matrix import CountsMatrix

if TYPE_CHECKING:
    from sqlalchemy import Connection

    from capa.novelty.methods import Method


@dataclass
class Step:
    """One observation's row of `adapt_steps`, filled in as the step goes."""

    seq: int
    observation_id: int | None
    label: str | None
    kind: str | None
    truth: str | None
    truth_similar_to: str | None
    decision: str
    similarity: float
    nearest_task: str | None
    action: str = ""
    chosen_set: str = ""
    response: str = ""
    counted_task: str | None = None
    new_task: str | None = None
    reward: float | None = None
    detection_correct: bool | None = None
    adaptation_correct: bool | None = None


@dataclass
class Seen:
    """What the step knows about its observation beyond the row: for the policy and feedback."""

    item: Item
    step: Step
    scores: Scores
    matrix: CountsMatrix
    names: dict[str, int]  # task name -> id, as the step began
    action: int | None = None  # the policy's action, when it acted
    by_detector: bool = False  # the action was the detector's best task, not the policy's choice
    chosen_tid: int | None = None  # the task whose set was chosen (None: explore)
    candidate: int | None = None  # the candidate this observation became, while it is open
    parent_tid: int | None = None  # a similar observation's nearest task
    made: int | None = None  # the task this step made
    made_counts: Counter | None = None  # what was counted into it

    @property
    def by_id(self) -> dict[int, str]:
        """Task id -> name, as the step began."""
        if self._by_id is None:
            self._by_id = {tid: name for name, tid in self.names.items()}
        return self._by_id

    _by_id: dict[int, str] | None = None


def name_of(conn: Connection, tid: int) -> str:
    return conn.execute(select(Task.name).where(Task.id == tid)).scalar_one()


def parent_tid(conn: Connection, tid: int | None) -> int | None:
    return None if tid is None else conn.execute(select(Task.parent_id).where(Task.id == tid)).scalar()


def jaccard(a: set, b: set) -> float:
    return len(a & b) / len(a | b) if a or b else 0.0


def truth_of(item: Item, names: dict[str, int]) -> str | None:
    if item.label is None:
        return item.kind
    if item.label in names:
        return KNOWN
    return item.kind if item.kind in (SIMILAR, UNFAMILIAR) else "novel"


def detected(truth: str, decision: str) -> bool:
    return decision != KNOWN if truth == "novel" else decision == truth


def appropriate(truth: str | None, item: Item, chosen: str, parent: str | None) -> bool:
    if truth == KNOWN:  # its own set, or a copy of it (a transfer from it)
        return chosen == item.label or (parent is not None and parent == item.label)
    if truth == SIMILAR:
        return chosen in (item.similar_to, item.label) or (parent is not None and parent == item.similar_to)
    return chosen in (EXPLORE, item.label)  # unfamiliar, or novel without a kind


def voted_parent(parents: list[int | None]) -> int | None:
    """The parent of a task made from a group: the task its members were most often judged
    similar to, when at least a third of them were (ties: the one named first). The members'
    verdicts, not the group's overlap with the parent, carry the link: a derived task may share
    only a word or two with its parent (eating shares "cup" with drinking), and a few of its
    observations then fall to unfamiliar; a stray similar verdict among unfamiliar ones does not
    make a parent."""
    named = Counter(p for p in parents if p is not None)
    if not named or 3 * sum(named.values()) < len(parents):
        return None
    return named.most_common(1)[0][0]


def seen_again(
    conn: Connection, run_id: int, method: Method, slots: list[int | None], matrix: CountsMatrix, row: dict, label: str
) -> Seen:
    """What a step knew about an observation, rebuilt from its stored row, now with its label
    (feedback that comes later)."""
    from capa.adapt.streams import Stored
    from capa.kb import adapt_store as store
    from capa.kb.queries import task_ids
    from capa.novelty.core import Batch

    keywords = store.observation_keywords(conn, row["observation_id"])
    item = Item(keywords, label, None, None, Stored(row["observation_id"]))
    names = task_ids(conn)
    step = Step(**{k: v for k, v in row.items() if k not in ("run_id", "counted_task_id")})
    step.label, step.truth = label, truth_of(item, names)
    batch = Batch.encode(matrix, [list(keywords)])
    seen = Seen(item, step, method(matrix, batch), matrix, names)
    seen.chosen_tid = names.get(step.chosen_set) if step.action != "explore" else None
    if step.action == "act" and seen.chosen_tid in slots:
        seen.action = slots.index(seen.chosen_tid)
    if step.action == "transfer":
        seen.parent_tid = names.get(step.nearest_task or "")
    seen.candidate = store.open_candidate(conn, run_id, step.seq)
    if step.new_task is not None and step.new_task in names:
        seen.made = names[step.new_task]
        seen.made_counts = store.candidate_counts(conn, run_id, seen.made)
    return seen

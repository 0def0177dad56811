"""`capa adapt`: deployment over a stream of observations (seed 000, Sec. IV and V).

For each observation, in order: detect it against the AKB as it is now, then
- known: the task-set policy picks the response set (greedy over the tasks it has);
- similar: transfer - a new task enters the AKB (origin transfer, parent the most similar
  task), its response set a copy of the parent's, its policy action initialised from the
  parent's, and the observation's keywords are counted into it;
- unfamiliar: explore - the robot answers from the explore set and keeps the observation as
  an open candidate. Candidates that keep arriving together become a new task: when an
  unfamiliar observation shares at least `group_jaccard` of its keywords (Jaccard) with each
  of `group_size - 1` open candidates, they are pooled into one task (origin explore).
A labelled observation then gets the environment's feedback: +1 when the chosen set was
appropriate, -1 when not. A wrong choice updates the policy online (-1 for what it chose, +1
for the right task if it has an action) and moves the observation's keywords to the right
task; a task the agent made up takes the label's name (feedback names it), and one that
duplicated a known task is merged back into it.

What "right" means, per observation (the seed's two accuracies, `adapt_report`): novelty
detection is judged against the line's `kind` (known, similar or unfamiliar with respect to
the AKB of isolated learning, as the seed's streams are), or, without one, against the AKB as
it is at that moment. Which set is appropriate depends on the truth at that moment: `known`
when the label names a task the AKB has (learned ones included), else the line's kind (a
label unknown to the AKB without a kind is novel). Appropriate sets: a known task's own (or a
copy of it); for a similar one its `similar_to` task's, a copy of it, or its own learned set;
for an unfamiliar one the explore set or its own learned set.

Each observation's whole effect - counts, tasks, sets, policy, the step's row, the run's
position - commits in one transaction, so a killed run resumes at the next observation.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import cast

import numpy as np
from sqlalchemy import select, update
from torch import nn

from capa.errors import CapaError, InputError
from capa.kb import adapt_store as store
from capa.kb.base import KnowledgeBase
from capa.kb.live_counts import LiveCounts
from capa.kb.models import Policy, Task, utcnow
from capa.kb.queries import task_ids
from capa.kb.responses import EXPLORE, pick, texts_of
from capa.kb.store import add_observations, get_revision
from capa.novelty.core import KNOWN, SIMILAR, UNFAMILIAR, Batch, verdicts
from capa.novelty.matrix import CountsMatrix
from capa.novelty.methods import DEFAULT_METHOD, make_method
from capa.rl import taskset
from capa.rl.envs.hri import encode
from capa.rl.threads import torch_threads
from capa.services import taskset as taskset_service
from capa.services.adapt_streams import Item, Stored, Stream, from_jsonl
from capa.services.detection import resolve_thresholds


@dataclass(frozen=True)
class AdaptConfig:
    method: str = DEFAULT_METHOD
    seed: int = 0  # which sentence of a set is said
    group_jaccard: float = 0.25  # unfamiliar observations this alike belong together ...
    group_size: int = 3  # ... and this many of them make a new task

    def __post_init__(self) -> None:
        if not 0.0 < self.group_jaccard <= 1.0 or self.group_size < 1:
            raise InputError("--group-jaccard must be in (0, 1] and --group-size at least 1")


class Adapter:
    """The agent while deployed: the AKB, the policy and its optimiser, the response sets."""

    def __init__(self, kb: KnowledgeBase, run_id: int, config: AdaptConfig) -> None:
        self.kb, self.run_id, self.config = kb, run_id, config
        stored = taskset_service.load(kb)
        if stored is None:
            raise CapaError("no task-set policy yet; `capa kb build FILE.jsonl` trains one (or drop --no-policy)")
        self.stored = stored
        self.trainer = taskset.Trainer(stored.policy, stored.config)
        taskset.restore(self.trainer, stored.optim)
        self.method = make_method(config.method)
        self.thresholds = resolve_thresholds(kb, self.method, None, None)
        self.policy_changed = False
        # The counts in memory, changed as this adapter changes the store (LiveCounts), so an
        # observation does not read the whole AKB back; `_changes` wait for the commit.
        self.live: LiveCounts | None = None
        self.matrix: CountsMatrix | None = None
        self._changes: list[Callable[[LiveCounts], None]] = []

    # --- the AKB as this adapter changes it ------------------------------------------------
    def _current_matrix(self) -> CountsMatrix:
        revision = self.kb.revision()
        if self.matrix is not None and self.matrix.revision == revision:
            return self.matrix
        with self.kb.begin() as conn:  # first use, or another process wrote the KB meanwhile
            self.live = LiveCounts.read(conn)
            self.matrix = CountsMatrix.from_snapshot(self.live.snapshot(get_revision(conn)))
        return self.matrix

    def _committed(self) -> None:
        """The step's transaction committed: make the same changes to the counts in memory."""
        changes, self._changes = self._changes, []
        if self.live is None or self.matrix is None:
            return
        for change in changes:
            change(self.live)
        self.matrix = CountsMatrix.from_snapshot(self.live.snapshot(self.kb.revision()))

    def _count(self, conn, tid: int, keywords: Counter[str], sign: int = 1) -> None:
        ids = store.count(conn, tid, keywords, sign)
        deltas = {ids[w]: sign * n for w, n in keywords.items()}
        words = {ids[w]: w for w in keywords}

        def change(live: LiveCounts) -> None:
            live.words.update(words)
            live.add(tid, deltas)

        self._changes.append(change)

    def _create_task(self, conn, name: str, origin: str, parent_id: int | None) -> tuple[int, str]:
        tid, name = store.create_task(conn, name, origin, parent_id)
        self._changes.append(lambda live: live.task(tid, name))
        return tid, name

    def _rename_task(self, conn, tid: int, name: str) -> None:
        store.rename_task(conn, tid, name)
        self._changes.append(lambda live: live.task(tid, name))

    def _delete_task(self, conn, tid: int) -> None:
        store.delete_task(conn, tid)
        self._changes.append(lambda live: live.drop_task(tid))

    # --- the policy's actions ------------------------------------------------------------
    def _slot_of_columns(self, matrix) -> np.ndarray:
        """Every task gets an action; one added by a build after training takes a free slot."""
        slots = self.stored.slots
        for tid in matrix.task_ids:
            if int(tid) not in slots:
                self._free_slot(int(tid))
        return self.stored.slot_of_columns(matrix)

    def _free_slot(self, tid: int, parent_tid: int | None = None) -> int:
        slots = self.stored.slots
        if None not in slots:
            raise CapaError(f"the task-set policy has no free action for a new task ({len(slots)} used); "
                            "train a larger one: capa kb build --retrain-policy")
        slot = slots.index(None)
        slots[slot] = tid
        if parent_tid is not None and parent_tid in slots:
            self.stored.policy.copy_slot(slots.index(parent_tid), slot)
        self.policy_changed = True
        return slot

    # --- one observation -----------------------------------------------------------------
    def step(self, seq: int, item: Item) -> dict:
        matrix = self._current_matrix()
        self._changes = []
        try:
            row = self._step(matrix, seq, item)
        except BaseException:
            self.matrix = None  # rolled back: read the AKB again next time
            raise
        self._committed()
        return row

    def _step(self, matrix: CountsMatrix, seq: int, item: Item) -> dict:
        with self.kb.begin() as conn:
            names = task_ids(conn)
            slot_of_column = self._slot_of_columns(matrix)
            batch = Batch.encode(matrix, [list(item.keywords)])
            scores = self.method(matrix, batch)
            (result,) = verdicts(matrix, batch, scores, self.thresholds.thresholds)
            obs = encode(scores, [result.decision], slot_of_column, len(self.stored.slots))[0]
            ids: list[int | None]
            if isinstance(item.record, Stored):
                ids = [item.record.id]
            else:
                _, ids = add_observations(conn, [item.record], "adapt", count=False)
            truth = _truth(item, names)
            nearest = result.task
            row = {"seq": seq, "observation_id": ids[0], "label": item.label, "kind": item.kind, "truth": truth,
                   "truth_similar_to": item.similar_to, "decision": result.decision,
                   "similarity": float(result.similarity), "nearest_task": nearest, "new_task": None}
            mask = self.stored.mask()
            action = None
            if result.decision == KNOWN:
                action = int(self.stored.policy.greedy(obs[None], mask[None])[0])
                chosen_tid = self.stored.slots[action]
                assert chosen_tid is not None  # the mask offers only filled slots
                chosen = _name_of(conn, chosen_tid)
                self._count(conn, chosen_tid, item.keywords)
                row.update(action="act", counted_task=chosen)
            elif result.decision == SIMILAR:
                assert nearest is not None  # a similar verdict names its nearest task
                name = store.unique_name(conn, f"{nearest} (new)")
                chosen_tid, name = self._create_task(conn, name, "transfer", names[nearest])
                self._free_slot(chosen_tid, names[nearest])
                self._count(conn, chosen_tid, item.keywords)
                chosen = name
                row.update(action="transfer", counted_task=name, new_task=name)
            else:
                chosen_tid, chosen = None, EXPLORE
                row.update(action="explore", counted_task=None)
                made = self._explore(conn, seq, item)
                if made is not None:
                    chosen_tid, chosen = made
                    row.update(counted_task=chosen, new_task=chosen)
            # Exploring, it asks - even when this observation just completed a new task.
            says = None if row["action"] == "explore" else chosen_tid
            row["chosen_set"] = EXPLORE if says is None else chosen
            row["response"] = pick(texts_of(conn, says), np.random.default_rng([self.config.seed, seq]))
            self._feedback(conn, item, truth, row, obs, mask, action, chosen_tid, names)
            store.save_step(conn, self.run_id, row)
            store.advance(conn, self.run_id, seq + 1)
            if self.policy_changed:
                self._save_policy(conn)
        return row

    def _explore(self, conn, seq: int, item: Item) -> tuple[int, str] | None:
        """Keep the observation as a candidate; enough alike make a new task."""
        mine = set(item.keywords)
        group = [c for c in store.open_candidates(conn, self.run_id)
                 if _jaccard(mine, set(c["keywords"])) >= self.config.group_jaccard]
        cid = store.add_candidate(conn, self.run_id, seq, item.keywords, item.label)
        if len(group) + 1 < self.config.group_size:
            return None
        name = store.unique_name(conn, "new activity")
        tid, name = self._create_task(conn, name, "explore", None)
        pooled = Counter(item.keywords)
        for c in group:
            pooled.update(c["keywords"])
        self._count(conn, tid, pooled)
        store.promote(conn, [c["id"] for c in group] + [cid], tid)
        self._free_slot(tid)
        return tid, name

    def _feedback(self, conn, item: Item, truth: str | None, row: dict, obs, mask, action, chosen_tid, names) -> None:
        # Novelty is judged as the seed does, against the AKB of isolated learning (the stream's
        # `kind`); a stream without kinds is judged against the AKB as it has grown.
        judged = item.kind or truth
        row["detection_correct"] = None if judged is None else _detected(judged, row["decision"])
        if item.label is None:
            row["reward"] = row["adaptation_correct"] = None
            return
        parent = _parent_name(conn, chosen_tid)
        right = _appropriate(truth, item, row["chosen_set"], parent)
        row["adaptation_correct"] = right
        row["reward"] = 1.0 if right else -1.0
        label_tid = names.get(item.label)
        made = row["new_task"]
        if made is not None and label_tid is None and made != item.label:
            # Feedback names what the agent made up (a transfer, or a pooled explore task).
            self._rename_task(conn, chosen_tid, item.label)
            row["counted_task"] = row["new_task"] = item.label
        elif made is not None and label_tid is not None and row["action"] == "transfer":
            # It was a known task after all: merge the copy back into it.
            self._count(conn, chosen_tid, item.keywords, -1)
            self._count(conn, label_tid, item.keywords)
            self.stored.slots[self.stored.slots.index(chosen_tid)] = None
            self._delete_task(conn, chosen_tid)
            row["counted_task"], row["new_task"], self.policy_changed = item.label, None, True
        elif row["action"] == "explore" and made is None and label_tid is not None:
            # Not unfamiliar after all: count it where it belongs, no longer a candidate.
            self._count(conn, label_tid, item.keywords)
            store.close_candidate(conn, self.run_id, row["seq"], label_tid)
            row["counted_task"] = item.label
        elif row["action"] == "act" and not right and label_tid is not None and chosen_tid != label_tid:
            self._count(conn, chosen_tid, item.keywords, -1)  # rectify: the keywords go where they belong
            self._count(conn, label_tid, item.keywords)
            row["counted_task"] = item.label
        if action is not None and not right:
            self.trainer.feedback(obs, mask, action, -1.0)
            if label_tid is not None and label_tid in self.stored.slots:
                self.trainer.feedback(obs, mask, self.stored.slots.index(label_tid), 1.0)
            self.stored.updates += 1
            self.policy_changed = True

    def _save_policy(self, conn) -> None:
        s = self.stored
        conn.execute(update(Policy).where(Policy.id == s.id).values(
            slots=list(s.slots), updates=s.updates, updated_at=utcnow(),
            state=taskset.to_bytes(s.policy, s.config, cast(nn.Linear, s.policy.actor[0]).in_features, self.trainer)))
        self.policy_changed = False


def _name_of(conn, tid: int) -> str:
    return conn.execute(select(Task.name).where(Task.id == tid)).scalar_one()


def _parent_name(conn, tid: int | None) -> str | None:
    if tid is None:
        return None
    parent = conn.execute(select(Task.parent_id).where(Task.id == tid)).scalar()
    return _name_of(conn, parent) if parent is not None else None


def _jaccard(a: set, b: set) -> float:
    return len(a & b) / len(a | b) if a or b else 0.0


def _truth(item: Item, names: dict[str, int]) -> str | None:
    if item.label is None:
        return item.kind
    if item.label in names:
        return KNOWN
    return item.kind if item.kind in (SIMILAR, UNFAMILIAR) else "novel"


def _detected(truth: str, decision: str) -> bool:
    return decision != KNOWN if truth == "novel" else decision == truth


def _appropriate(truth: str | None, item: Item, chosen: str, parent: str | None) -> bool:
    if truth == KNOWN:  # its own set, or a copy of it (a transfer from it)
        return chosen == item.label or (parent is not None and parent == item.label)
    if truth == SIMILAR:
        return chosen in (item.similar_to, item.label) or (parent is not None and parent == item.similar_to)
    return chosen in (EXPLORE, item.label)  # unfamiliar, or novel without a kind


def run(kb: KnowledgeBase, stream: Stream | Path, config: AdaptConfig = AdaptConfig(), restart: bool = False,
        progress: Callable[[int, int], None] = lambda done, total: None) -> int:
    """Adapt over a stream (a JSONL path is read with `from_jsonl`); resumes an unfinished run
    over the same stream unless `restart`. Returns the run's id."""
    if isinstance(stream, Path):
        stream = from_jsonl(stream)
    items = stream.items
    if not items:
        raise InputError(f"{stream.source}: no observations in it")
    with kb.begin() as conn:
        found = None if restart else store.find_run(conn, stream.digest)
        run_id = found["id"] if found else store.new_run(conn, stream.source, stream.digest, len(items), asdict(config))
        start = found["position"] if found else 0
    if found:
        config = AdaptConfig(**found["config"])
    adapter = Adapter(kb, run_id, config)
    with torch_threads():
        for seq in range(start, len(items)):
            adapter.step(seq, items[seq])
            progress(seq + 1, len(items))
    with kb.begin() as conn:
        store.advance(conn, run_id, len(items), done=True)
    return run_id

"""`capa adapt`: deployment over a stream of observations (seed 000, Sec. IV and V).

For each observation, in order (`Adapter._step`, one named step each):
1. detect it against the AKB as it is now;
2. respond:
   - known: the task-set policy picks the response set (greedy over the tasks it has), and the
     keywords are counted into that task;
   - similar: transfer - the robot answers with its most similar task's set, and keeps the
     observation as a candidate of a new task derived from that task (provisional);
   - unfamiliar: explore - the robot answers from the explore set and keeps the observation
     as a candidate with no parent.
   A candidate group becomes a task when an observation shares at least `group_jaccard` of
   its keywords (Jaccard) with each of `group_size - 1` open candidates (similar or
   unfamiliar) from the last CANDIDATE_AGE observations: that is the rule that makes a
   provisional task real. Its parent is the task its members were judged similar to
   (`voted_parent`), however little the group overlaps it. The group's evidence is
   then judged together (as over a clip): if it is a known task after all, the group merges
   into that task, and if its parent is a task this run made from fewer than YOUNG
   observations, into the parent (a young task's counts miss much of its vocabulary, so more
   of it looks derived from it); otherwise a new task enters the AKB (origin transfer, parent
   and response set from the parent; or origin explore), its policy action initialised from
   the parent's. The policy's action space doubles when it is full (old weights kept).
   When the detector's best task is one made while deployed, it answers for it: the policy
   was never trained on that action (feedback then teaches it; `kb build --continue-policy`
   trains it).
3. judge it (scoring only, never seen by the agent): detection against the line's `kind` (the
   AKB of isolated learning, as the seed's streams are) or, without one, against the AKB as
   it is now; the response set against the label, when the line has one;
4. learn from feedback, when the line has a label and feedback is on (`--no-feedback` scores
   the labels but never learns from them): a wrong choice updates the policy online (-1 for
   what it chose, +1 for the right task if it has an action) and moves the keywords where they
   belong; a task the agent made up takes the label's name, and one that duplicated a known
   task is merged back into it; a similar candidate whose label the AKB lacks becomes that
   task at once (the label is the support a provisional task waits for).

Appropriate sets: a known task's own (or a copy of it); for a similar one its `similar_to`
task's, a copy of it, or its own learned set; for an unfamiliar one the explore set or its own
learned set. Each observation's whole effect - counts, tasks, sets, policy, the step's row,
the run's position - commits in one transaction, so a killed run resumes at the next one.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from typing import cast

import numpy as np
from sqlalchemy import Connection, update
from torch import nn

from capa.adapt.akb import LiveAKB
from capa.adapt.feedback import Feedback
from capa.adapt.steps import (
    Seen,
    Step,
    appropriate,
    detected,
    jaccard,
    name_of,
    truth_of,
    voted_parent,
)
from capa.adapt.streams import Item, Stored, stored_together
from capa.core.errors import CapaError, InputError
from capa.core.limits import SEED_MAX
from capa.kb import adapt_store as store
from capa.kb.base import KnowledgeBase
from capa.kb.models import Policy, utcnow
from capa.kb.queries import task_ids
from capa.kb.responses import EXPLORE, pick, texts_of
from capa.kb.store import add_observations
from capa.novelty.clips import pooled_verdict
from capa.novelty.core import KNOWN, SIMILAR, Batch, verdicts
from capa.novelty.matrix import CountsMatrix
from capa.novelty.methods import DEFAULT_METHOD, make_method
from capa.rl.taskset import policy as taskset
from capa.rl.taskset import training as taskset_service
from capa.rl.taskset.env import encode
from capa.services.detection import resolve

CANDIDATE_WINDOW = 500  # a new candidate is compared with the newest open ones only ...
# ... from the last CANDIDATE_AGE observations: a real new task keeps coming back, a detector's
# stray mistakes do not, so support must gather within a window (older candidates stay open,
# unused, and still count when feedback names their task).
CANDIDATE_AGE = 500
# A task this run made from fewer observations than this is young: its counts miss much of its
# vocabulary, so a group that looks derived from it is more of it, and merges into it.
YOUNG = 10


@dataclass(frozen=True)
class AdaptConfig:
    method: str = DEFAULT_METHOD
    seed: int = 0  # which sentence of a set is said
    group_jaccard: float = 0.25  # candidates this alike belong together ...
    group_size: int = 3  # ... and this many of them make a new task
    feedback: bool = True  # learn from the labels (False: only score against them)

    def __post_init__(self) -> None:
        if not 0.0 < self.group_jaccard <= 1.0 or self.group_size < 1:
            raise InputError("--group-jaccard must be in (0, 1] and --group-size at least 1")
        if not 0 <= self.seed <= SEED_MAX:
            raise InputError(f"--response-seed must be in [0, {SEED_MAX}] (got {self.seed})")


class Adapter(Feedback):
    """The agent while deployed: the AKB, the policy and its optimiser, the response sets.
    What a label corrects is `Feedback`'s (capa.adapt.feedback)."""

    def __init__(self, kb: KnowledgeBase, run_id: int, config: AdaptConfig) -> None:
        self.kb, self.run_id, self.config = kb, run_id, config
        self.stored: taskset_service.StoredPolicy
        self.trainer: taskset.Trainer
        self.policy_changed = False
        stored = taskset_service.load(kb)
        if stored is None:
            raise CapaError("no task-set policy yet; `capa kb build FILE.jsonl` trains one (or drop --no-policy)")
        self._take(stored)
        self.method, self.thresholds = resolve(kb, make_method(config.method), None, None)
        self.akb = LiveAKB(kb)
        self._names: dict[str, int] | None = None  # task name -> id, read once a transaction

    # --- the policy's actions ------------------------------------------------------------
    def _slot_of_columns(self, matrix: CountsMatrix) -> np.ndarray:
        """Every task gets an action; one added by a build after training takes a free slot."""
        slots = self.stored.slots
        for tid in matrix.task_ids:
            if int(tid) not in slots:
                self._free_slot(int(tid))
        return self.stored.slot_of_columns(matrix)

    def _free_slot(self, tid: int, parent_tid: int | None = None) -> None:
        self.trainer = self.stored.place(self.trainer, tid, parent_tid)
        self.policy_changed = True

    def _features(self, seen: Seen) -> tuple[np.ndarray, np.ndarray]:
        """The policy's observation and mask for this observation, at the policy's current size."""
        slot_of_column = self.stored.slot_of_columns(seen.matrix)
        obs = encode(seen.scores, [seen.step.decision], slot_of_column, len(self.stored.slots))[0]
        return obs, self.stored.mask()

    # --- one observation -----------------------------------------------------------------
    def step(self, seq: int | None, item: Item) -> dict:
        """Observation `seq` of the run (None: the run's next, as a fleet of services sharing one
        run numbers them), in one transaction under the KB's adapt lock."""
        with self._transaction() as (conn, matrix, position):
            return self._step(conn, matrix, position if seq is None else seq, item)

    def steps(self, items: Sequence[Item], after: Callable[[int, CountsMatrix], None] | None = None) -> list[dict]:
        """The run's next observations in order, in one transaction (a server's group commit):
        each step reads the counts and policy the one before left, so the rows and the KB are
        those of one transaction each; none is stored unless all are. `after(i, matrix)` sees
        the counts as item i left them."""
        rows = []
        with self._transaction() as (conn, matrix, position):
            items = stored_together(conn, items)
            for i, item in enumerate(items):
                rows.append(self._step(conn, matrix, position + i, item, last=i == len(items) - 1))
                if self.akb.tasks_changed():
                    self._names = None
                matrix = self.akb.applied(conn)
                if after is not None:
                    after(i, matrix)
        return rows

    @contextmanager
    def _transaction(self) -> Iterator[tuple[Connection, CountsMatrix, int]]:
        """One step's transaction, under the lock, with the policy saved if it changed; the
        counts in memory follow the commit (or are dropped with a rollback)."""
        self.akb.begin_step()
        self._names = None  # read again in each transaction: another process may have changed them
        try:
            with self.kb.begin() as conn:
                matrix, position = self._locked(conn)
                yield conn, matrix, position
                self.akb.finish(conn)
                if self.policy_changed:
                    self._save_policy(conn)
        except BaseException:
            self.akb.rolled_back()
            raise
        self.akb.committed()

    def _locked(self, conn: Connection) -> tuple[CountsMatrix, int]:
        """Take the adapt lock, then bring what this process holds in memory - the counts and
        the policy - to what the KB holds now (another process may have written since); the
        run's position."""
        store.lock(conn)
        if taskset_service.version(conn) != self._policy_version():
            stored = taskset_service.load_in(conn)
            if stored is None:
                raise CapaError("the task-set policy was removed while deployed; `capa kb build` trains one")
            self._take(stored)
        run = store.get_run(conn, self.run_id)
        assert run is not None  # the run this adapter was opened on
        return self.akb.current(conn), int(run["position"])

    def _policy_version(self) -> tuple:
        return self.stored.id, self.stored.updates, list(self.stored.slots)

    def _take(self, stored: taskset_service.StoredPolicy) -> None:
        self.stored = stored
        self.trainer = taskset.Trainer(stored.policy, stored.config)
        taskset.restore(self.trainer, stored.optim)
        self.policy_changed = False

    def _step(self, conn: Connection, matrix: CountsMatrix, seq: int, item: Item, last: bool = True) -> dict:
        seen = self._detect(conn, matrix, seq, item)
        self._respond(conn, seen)
        self._say(conn, seen)
        self._judge(conn, seen)
        if self.config.feedback and item.label is not None:
            self._learn(conn, seen)
        row = asdict(seen.step)
        store.save_step(conn, self.run_id, row, {**seen.names, **self.akb.named_ids()})
        if last:  # of a group: the run's position is the group's end
            store.advance(conn, self.run_id, seq + 1)
        return row

    def _name(self, conn: Connection, seen: Seen, tid: int) -> str:
        """A task's name: made or renamed in this step, else as the step began, else the store's."""
        return self.akb.named(tid) or seen.by_id.get(tid) or name_of(conn, tid)

    def _detect(self, conn: Connection, matrix: CountsMatrix, seq: int, item: Item) -> Seen:
        if self._names is None:
            self._names = task_ids(conn)
        names = self._names
        self._slot_of_columns(matrix)
        batch = Batch.encode(matrix, [list(item.keywords)])
        scores = self.method(matrix, batch)
        (result,) = verdicts(matrix, batch, scores, self.thresholds.thresholds)
        ids: list[int | None]
        if isinstance(item.record, Stored):
            ids = [item.record.id]
        else:
            _, ids = add_observations(conn, [item.record], "adapt", count=False)
        step = Step(
            seq=seq,
            observation_id=ids[0],
            label=item.label,
            kind=item.kind,
            truth=truth_of(item, names),
            truth_similar_to=item.similar_to,
            decision=result.decision,
            similarity=float(result.similarity),
            nearest_task=result.task,
        )
        return Seen(item, step, scores, matrix, names)

    def _respond(self, conn: Connection, seen: Seen) -> None:
        step, item = seen.step, seen.item
        if step.decision == KNOWN:
            obs, mask = self._features(seen)
            seen.action = int(self.stored.policy.greedy(obs[None], mask[None])[0])
            best = seen.names.get(step.nearest_task or "")
            if best is not None and best not in self.stored.trained and best in self.stored.slots:
                # A task made while deployed: the policy was never trained to answer it (online
                # feedback teaches it, `kb build --continue-policy` trains it), so the
                # detector's best task answers for it.
                seen.action = self.stored.slots.index(best)
                seen.by_detector = True
            seen.chosen_tid = self.stored.slots[seen.action]
            assert seen.chosen_tid is not None  # the mask offers only filled slots
            self.akb.count(conn, seen.chosen_tid, item.keywords)
            step.action, step.counted_task = "act", self._name(conn, seen, seen.chosen_tid)
        elif step.decision == SIMILAR:
            assert step.nearest_task is not None  # a similar verdict names its nearest task
            seen.parent_tid = seen.chosen_tid = seen.names[step.nearest_task]
            step.action = "transfer"
            self._pool(conn, seen, seen.parent_tid)
        else:
            step.action = "explore"
            self._pool(conn, seen, None)

    def _pool(self, conn: Connection, seen: Seen, parent_tid: int | None) -> None:
        """Keep the observation as a candidate; enough alike ones make a task (or, judged
        together, turn out to be a known one and merge into it)."""
        item, step = seen.item, seen.step
        mine = set(item.keywords)
        recent = store.open_candidates(conn, self.run_id, limit=CANDIDATE_WINDOW, since_seq=step.seq - CANDIDATE_AGE)
        group = [c for c in recent if jaccard(mine, set(c["keywords"])) >= self.config.group_jaccard]
        label = item.label if self.config.feedback else None  # a label the agent may not see is not kept
        seen.candidate = store.add_candidate(conn, self.run_id, step.seq, item.keywords, label, parent_tid)
        if len(group) + 1 < self.config.group_size:
            return
        parent_tid = voted_parent([c["parent_id"] for c in group] + [parent_tid])
        pooled = Counter(item.keywords)
        for c in group:
            pooled.update(c["keywords"])
        members = [c["id"] for c in group] + [seen.candidate]
        verdict = pooled_verdict(
            seen.matrix,
            self.method,
            [list(c["keywords"]) for c in group] + [list(item.keywords)],
            self.thresholds.thresholds,
        )
        young = parent_tid is not None and 0 < store.member_count(conn, self.run_id, parent_tid) < YOUNG
        if (verdict.decision == KNOWN and verdict.task in seen.names) or (
            young and seen.names.get(verdict.task or "") == parent_tid
        ):
            # The evidence says: a known task, or more of a young one (see YOUNG).
            tid = seen.names[verdict.task] if verdict.decision == KNOWN and verdict.task else parent_tid
            assert tid is not None
            self.akb.count(conn, tid, pooled)
            store.promote(conn, members, tid)
            step.counted_task = self._name(conn, seen, tid)
        else:
            base = f"{self._name(conn, seen, parent_tid)} (new)" if parent_tid is not None else "new activity"
            tid, name = self.akb.create_task(
                conn, store.unique_name(conn, base), "transfer" if parent_tid is not None else "explore", parent_tid
            )
            self.akb.count(conn, tid, pooled)
            store.promote(conn, members, tid)
            self._free_slot(tid, parent_tid)
            step.counted_task = step.new_task = name
            seen.made, seen.made_counts = tid, pooled
            if parent_tid is not None and step.action == "transfer":
                seen.chosen_tid = tid  # the transfer answers with the new task's set (a copy of its parent's)
        seen.candidate = None

    def _say(self, conn: Connection, seen: Seen) -> None:
        # Exploring, it asks - even when this observation just completed a new task.
        step = seen.step
        says = None if step.action == "explore" else seen.chosen_tid
        step.chosen_set = EXPLORE if says is None else self._name(conn, seen, says)
        step.response = pick(texts_of(conn, says), np.random.default_rng([self.config.seed, step.seq]))

    def _judge(self, conn: Connection, seen: Seen) -> None:
        """Score the step against the stream's truth; nothing here changes what the agent knows."""
        step, item = seen.step, seen.item
        # Novelty is judged as the seed does, against the AKB of isolated learning (the stream's
        # `kind`); a stream without kinds is judged against the AKB as it has grown.
        judged = item.kind or step.truth
        step.detection_correct = None if judged is None else detected(judged, step.decision)
        if item.label is None:
            return
        chosen = (self._identity(conn, seen, seen.chosen_tid) if step.action != "explore" else None) or step.chosen_set
        parent = self.akb.parent(conn, seen.chosen_tid)
        right = appropriate(step.truth, item, chosen, self._identity(conn, seen, parent))
        step.adaptation_correct = right
        step.reward = 1.0 if right else -1.0

    def _identity(self, conn: Connection, seen: Seen, tid: int | None) -> str | None:
        """What a task is, for scoring: its name, or for one this run made up from candidates,
        the true label most of them carry (the agent never sees it)."""
        if tid is None:
            return None
        labels = store.member_labels(conn, self.run_id, tid)
        if tid == seen.made and seen.item.label is not None:
            labels[seen.item.label] += 1
        return labels.most_common(1)[0][0] if labels else self._name(conn, seen, tid)

    def _save_policy(self, conn: Connection) -> None:
        s = self.stored
        conn.execute(
            update(Policy)
            .where(Policy.id == s.id)
            .values(
                slots=list(s.slots),
                updates=s.updates,
                updated_at=utcnow(),
                state=taskset.to_bytes(
                    s.policy, s.config, cast(nn.Linear, s.policy.actor[0]).in_features, self.trainer
                ),
            )
        )
        self.policy_changed = False

"""Isolated learning of the task-set policy over the AKB, and reading it back.

`pretrain` detects every counted, labelled observation with the current KB, encodes what the
detector makes of it (`rl.envs.hri.encode`), and trains PPO on `HRITaskSelect` episodes over
them; the right set of an observation is its label's task's. The policy, which task each of
its actions stands for (`slots`), its settings and its training curve go into one row of
`policies`; the newest row is the current policy.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from functools import cache
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from sqlalchemy import insert, select

from capa.core.errors import CapaError, InputError
from capa.kb.base import KnowledgeBase
from capa.kb.models import Policy, utcnow
from capa.kb.queries import labelled_observations
from capa.novelty.core import Batch, verdicts
from capa.novelty.matrix import CountsMatrix
from capa.novelty.methods import DEFAULT_METHOD, Method, make_method
from capa.rl.nn.threads import torch_threads
from capa.rl.taskset import policy as taskset
from capa.rl.taskset.env import HRITaskSelect, encode
from capa.services.detection import load_matrix, resolve

if TYPE_CHECKING:
    from sqlalchemy import Connection, Select

KIND = "taskset"


@dataclass
class StoredPolicy:
    id: int
    policy: taskset.TaskSetPolicy
    config: taskset.TaskSetConfig
    slots: list[int | None]  # action -> task id
    kb_revision: int
    curve: list[dict]
    updates: int
    optim: dict | None = None  # the online optimisers' state, once it has learned while deployed
    method: str = DEFAULT_METHOD  # the detector whose output it was trained on
    trained: frozenset[int] = frozenset()  # the tasks it was trained to answer (by `kb build`)

    def slot_of_columns(self, matrix: CountsMatrix) -> np.ndarray:
        return slot_of_columns(self.slots, matrix)

    def place(self, trainer: taskset.Trainer, tid: int, parent_tid: int | None = None) -> taskset.Trainer:
        """Give task `tid` a free action (its output row a copy of its parent's, if it has one);
        when none is free, the policy grows to twice the actions, keeping what it learned.
        Returns the trainer, a new one if it grew."""
        if None not in self.slots:
            trainer = taskset.grow(trainer, 2 * len(self.slots))
            self.policy, self.config = trainer.policy, trainer.config
            self.slots.extend([None] * len(self.slots))
        slot = self.slots.index(None)
        self.slots[slot] = tid
        if parent_tid is not None and parent_tid in self.slots:
            self.policy.copy_slot(self.slots.index(parent_tid), slot)
        return trainer

    def mask(self) -> np.ndarray:
        return slot_mask(self.slots)


def slot_of_columns(slots: list[int | None], matrix: CountsMatrix) -> np.ndarray:
    """For each task of the counts matrix, the action standing for it (-1: none)."""
    where = {tid: i for i, tid in enumerate(slots) if tid is not None}
    return np.array([where.get(int(t), -1) for t in matrix.task_ids], dtype=np.int64)


def slot_mask(slots: list[int | None]) -> np.ndarray:
    """1 for the actions that stand for a task."""
    return np.array([t is not None for t in slots], dtype=np.int8)


def initial_slots(matrix: CountsMatrix, max_tasks: int) -> list[int | None]:
    if matrix.n_tasks > max_tasks:
        raise InputError(
            f"the KB has {matrix.n_tasks} tasks but the policy has {max_tasks} actions; "
            f"use --policy-max-tasks {matrix.n_tasks * 2}"
        )
    return [int(t) for t in matrix.task_ids] + [None] * (max_tasks - matrix.n_tasks)


def features(
    kb: KnowledgeBase,
    matrix: CountsMatrix,
    method: Method,
    observations: Sequence[Sequence[str]],
    slot_of_column: np.ndarray,
    max_tasks: int,
) -> np.ndarray:
    """What the detector makes of each observation, as the policy sees it."""
    method, choice = resolve(kb, method, None, None)
    batch = Batch.encode(matrix, observations)
    scores = method.alone()(matrix, batch)  # as the policy will see them: one frame at a time
    results = verdicts(matrix, batch, scores, choice.thresholds)
    return encode(scores, [r.decision for r in results], slot_of_column, max_tasks)


MIN_EPISODES = 50
PASSES = 30  # expected draws of each training observation, when that is fewer than config.episodes


def episodes_for(config: taskset.TaskSetConfig, observations: int) -> int:
    """The seed's 500 episodes of 32 draws, or fewer for a small KB: about PASSES draws of each
    observation (at least MIN_EPISODES episodes). The seed's two-line Drinking example trains in
    50 episodes, not 500; a KB of 500 or more observations trains the seed's full 500."""
    wanted = -(-PASSES * observations // config.episode_length)
    return min(config.episodes, max(MIN_EPISODES, wanted))


def training_set(
    kb: KnowledgeBase, config: taskset.TaskSetConfig, method_name: str = DEFAULT_METHOD
) -> tuple[CountsMatrix, list[int | None], np.ndarray, np.ndarray, np.ndarray]:
    """What the policy learns from: (matrix, slots, encoded observations, right actions, mask)."""
    matrix = load_matrix(kb)
    if matrix.n_tasks == 0:
        raise CapaError("the knowledge base has no tasks yet; build it first (capa kb build FILE.jsonl)")
    with kb.begin() as conn:
        labelled = labelled_observations(conn)
    if not labelled:
        raise CapaError("no labelled observations to train the task-set policy on")
    slots = initial_slots(matrix, config.max_tasks)
    slot_of_column = slot_of_columns(slots, matrix)
    method = make_method(method_name)
    obs = features(kb, matrix, method, [words for _, words in labelled], slot_of_column, config.max_tasks)
    index = {name: i for i, name in enumerate(matrix.task_names)}
    targets = np.array([index.get(label, -1) for label, _ in labelled], dtype=np.int64)
    return matrix, slots, obs, targets, slot_mask(slots)


def pretrain(
    kb: KnowledgeBase,
    config: taskset.TaskSetConfig = taskset.TaskSetConfig(),
    method_name: str = DEFAULT_METHOD,
    progress: Callable[[int], None] = lambda n: None,
    announce: Callable[[int, int], None] = lambda episodes, observations: None,
) -> dict:
    matrix, slots, obs, targets, mask = training_set(kb, config, method_name)
    config = replace(config, episodes=episodes_for(config, len(obs)))
    announce(config.episodes, len(obs))
    env = HRITaskSelect(obs, targets, mask, episode_length=config.episode_length)
    start = time.perf_counter()
    policy, _, curve = taskset.train(env, config, progress)
    seconds = time.perf_counter() - start
    pid = _store(
        kb,
        matrix.revision,
        slots,
        {
            **asdict(config),
            "method": method_name,
            "observations": len(obs),
            "seconds": seconds,
            "trained_tasks": [int(t) for t in matrix.task_ids],
        },
        curve,
        taskset.to_bytes(policy, config, obs.shape[1]),
        0,
    )
    last = curve[-50:]
    return {
        "policy": pid,
        "episodes": config.episodes,
        "observations": len(obs),
        "tasks": matrix.n_tasks,
        "seconds": seconds,
        "final_accuracy": float(np.mean([c["accuracy"] for c in last])),
        "greedy_accuracy": greedy_accuracy(policy, obs, targets, mask),
    }


def ensure(
    kb: KnowledgeBase,
    config: taskset.TaskSetConfig,
    retrain: bool = False,
    progress: Callable[[int], None] = lambda n: None,
    announce: Callable[[int, int], None] = lambda episodes, observations: None,
) -> dict:
    """Train the policy unless the newest one was trained on the KB as it is now."""
    if not retrain and current_revision(kb) == kb.revision():
        return {"status": "up to date"}
    return {"status": "trained", **pretrain(kb, config, progress=progress, announce=announce)}


def continue_training(
    kb: KnowledgeBase,
    episodes: int,
    progress: Callable[[int], None] = lambda n: None,
    announce: Callable[[int, int], None] = lambda episodes, observations: None,
) -> dict:
    """`kb build --continue-policy`: train the stored policy further, from what it knows (adapt's
    online learning included) instead of from scratch. Tasks it has no action for get one
    (a transfer's from its parent); actions of tasks no longer in the KB are freed."""
    from sqlalchemy import select as sql_select

    from capa.kb.models import Task

    stored = load(kb)
    if stored is None:
        raise CapaError("no task-set policy to continue; `capa kb build FILE.jsonl` trains the first one")
    matrix = load_matrix(kb)
    with kb.begin() as conn:
        labelled = labelled_observations(conn)
        parents = dict(conn.execute(sql_select(Task.id, Task.parent_id)).all())
    if not labelled:
        raise CapaError("no labelled observations to train the task-set policy on")
    trainer = taskset.Trainer(stored.policy, stored.config)
    taskset.restore(trainer, stored.optim)
    present = {int(t) for t in matrix.task_ids}
    stored.slots = [t if t in present else None for t in stored.slots]
    for tid in sorted(present - set(stored.slots)):
        trainer = stored.place(trainer, tid, parents.get(tid))
    slot_of_column = stored.slot_of_columns(matrix)
    method = make_method(stored.method)
    obs = features(kb, matrix, method, [words for _, words in labelled], slot_of_column, len(stored.slots))
    column = {name: i for i, name in enumerate(matrix.task_names)}
    targets = np.array(
        [slot_of_column[column[label]] if label in column else -1 for label, _ in labelled], dtype=np.int64
    )
    mask = stored.mask()
    n = episodes_for(replace(stored.config, episodes=episodes), len(labelled))
    announce(n, len(labelled))
    env = HRITaskSelect(obs, targets, mask, episode_length=stored.config.episode_length)
    start = time.perf_counter()
    curve = []
    with torch_threads():
        for episode in range(n):
            ret, right = trainer.episode(env, seed=stored.config.seed * 100_003 + len(stored.curve) + episode)
            curve.append({"episode": len(stored.curve) + episode, "return": ret, "accuracy": right})
            progress(episode + 1)
    seconds = time.perf_counter() - start
    pid = _store(
        kb,
        matrix.revision,
        stored.slots,
        {
            **asdict(trainer.config),
            "method": method.name,
            "observations": len(labelled),
            "seconds": seconds,
            "continued_from": stored.id,
            "trained_tasks": sorted(present),
        },
        stored.curve + curve,
        taskset.to_bytes(trainer.policy, trainer.config, obs.shape[1], trainer),
        stored.updates,
    )
    last = curve[-50:]
    return {
        "status": "continued",
        "policy": pid,
        "continued_from": stored.id,
        "episodes": n,
        "observations": len(labelled),
        "tasks": matrix.n_tasks,
        "actions": len(stored.slots),
        "seconds": seconds,
        "final_accuracy": float(np.mean([c["accuracy"] for c in last])),
        "greedy_accuracy": greedy_accuracy(trainer.policy, obs, targets, mask),
    }


def _store(
    kb: KnowledgeBase,
    revision: int,
    slots: list[int | None],
    settings: dict,
    curve: list[dict],
    state: bytes,
    updates: int,
) -> int:
    """A new current policy row: which task each action stands for, settings, curve, weights."""
    now = utcnow()
    with kb.begin() as conn:
        return conn.execute(
            insert(Policy).returning(Policy.id),
            {
                "kind": KIND,
                "kb_revision": revision,
                "slots": slots,
                "config": settings,
                "curve": curve,
                "state": state,
                "updates": updates,
                "created_at": now,
                "updated_at": now,
            },
        ).scalar_one()


def greedy_accuracy(policy: taskset.TaskSetPolicy, obs: np.ndarray, targets: np.ndarray, mask: np.ndarray) -> float:
    keep = targets >= 0
    chosen = policy.greedy(obs[keep], np.broadcast_to(mask, (int(keep.sum()), len(mask))))
    return float((chosen == targets[keep]).mean())


def load(kb: KnowledgeBase) -> StoredPolicy | None:
    with kb.begin() as conn:
        return load_in(conn)


@cache
def _newest() -> Select:  # read by every step of capa adapt and serve: built once
    return (
        select(Policy.id, Policy.updates, Policy.slots).where(Policy.kind == KIND).order_by(Policy.id.desc()).limit(1)
    )


def version(conn: Connection) -> tuple | None:
    """What changes whenever the newest policy does (retrained, taught online, given an action):
    a process holding it in memory compares this to know it must read it again."""
    row = conn.execute(_newest()).first()
    return None if row is None else (row[0], row[1], list(row[2]))


def load_in(conn: Connection) -> StoredPolicy | None:
    """The newest task-set policy, read in the caller's transaction."""
    table = Policy.__table__
    row = (
        conn.execute(select(table).where(table.c.kind == KIND).order_by(table.c.id.desc()).limit(1)).mappings().first()
    )
    if row is None:
        return None
    policy, config, optim = taskset.from_bytes(row["state"])
    settings = row["config"] or {}
    # A policy stored before trained tasks were recorded: every task it has an action for.
    trained = settings.get("trained_tasks", [t for t in row["slots"] if t is not None])
    return StoredPolicy(
        row["id"],
        policy,
        config,
        list(row["slots"]),
        row["kb_revision"],
        list(row["curve"]),
        row["updates"],
        optim,
        settings.get("method", DEFAULT_METHOD),
        frozenset(trained),
    )


def current_revision(kb: KnowledgeBase) -> int | None:
    with kb.begin() as conn:
        return conn.execute(
            select(Policy.kb_revision).where(Policy.kind == KIND).order_by(Policy.id.desc()).limit(1)
        ).scalar()


def stream_features(
    kb: KnowledgeBase, jsonl: str | None, method_name: str, max_tasks: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Features, right slots and action mask for the KB's labelled observations or a labelled
    JSONL stream (a novel observation's right set is its `similar_to` task's)."""
    from capa.services.jsonl import read_lines

    matrix = load_matrix(kb)
    stored = load(kb)
    slots = stored.slots if stored else initial_slots(matrix, max_tasks)
    slot_of_column = slot_of_columns(slots, matrix)
    if jsonl:
        lines = list(read_lines([Path(jsonl)], need_task=False, strict=True, on_bad=lambda m: None))
        observations = [list(ln.record.keywords) for ln in lines]
        names = [str(ln.raw.get("similar_to") or ln.raw.get("task")) for ln in lines]
    else:
        with kb.begin() as conn:
            labelled = labelled_observations(conn)
        observations, names = [w for _, w in labelled], [label for label, _ in labelled]
    obs = features(kb, matrix, make_method(method_name), observations, slot_of_column, len(slots))
    index = {name: int(slot_of_column[i]) for i, name in enumerate(matrix.task_names)}
    targets = np.array([index.get(n, -1) for n in names], dtype=np.int64)
    return obs, targets, slot_mask(slots)


def make_env(
    db: str = "sqlite:///capa.db",
    jsonl: str | None = None,
    method: str = DEFAULT_METHOD,
    max_tasks: int = 64,
    episode_length: int = 32,
    shuffle: bool = True,
) -> HRITaskSelect:
    """`gym.make("capa/HRITaskSelect-v0", db=..., jsonl=...)`: the env over a knowledge base's
    labelled observations, or over a labelled JSONL stream."""
    with KnowledgeBase(db) as kb:
        obs, targets, mask = stream_features(kb, jsonl, method, max_tasks)
    return HRITaskSelect(obs, targets, mask, episode_length=episode_length, shuffle=shuffle)

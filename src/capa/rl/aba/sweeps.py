"""ABA runs computed in parts by an executor (`abatest --executor`), stored by this process.

A run is split into parts of `part_trials` trials (0: one part). Each part is computed whole by
the executor - here, or on a Ray worker - and stored in one transaction when it comes back,
with its row in `aba_chunks`: a part is stored once, whatever a retried worker sends. A run is
`done` when all its parts are stored. Stopped early (Ctrl-C, a failed part, `kill -9`), it keeps
the parts stored, and `capa abatest resume RUN` computes only the rest.

The same split gives the same results on either executor; see `capa.rl.aba.experiment.start` for how a
split run differs from a whole one.
"""

from __future__ import annotations

import dataclasses
import signal
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING

from capa.core.errors import InputError
from capa.core.signals import handled
from capa.kb import aba_store
from capa.kb.base import KnowledgeBase
from capa.rl.aba import experiment as aba
from capa.rl.aba.executors import Executor
from capa.rl.aba.parts import Part
from capa.rl.aba.runs import versions
from capa.rl.learners import canonical, make_config

if TYPE_CHECKING:
    from types import FrameType

    from sqlalchemy import Connection


@dataclass(frozen=True)
class Sweep:
    learner: str
    settings: dict[str, str]
    config: aba.ABAConfig
    part_trials: int = 0  # trials per part; 0: the whole run is one part


def split(config: aba.ABAConfig, part_trials: int) -> list[tuple[int, int]]:
    size = part_trials or config.trials
    return [(first, min(size, config.trials - first)) for first in range(0, config.trials, size)]


def run_all(
    kb: KnowledgeBase,
    sweeps: list[Sweep],
    executor: Executor,
    progress: Callable[[int, int], None] = lambda done, total: None,
    finished: Callable[[dict], None] = lambda run: None,
) -> list[dict]:
    """Create a run for each sweep, compute all their parts on `executor`, store them as they come."""
    runs = []
    for sweep in sweeps:
        name = canonical(sweep.learner)
        learner_config = make_config(name, sweep.settings)
        with kb.begin() as conn:
            run_id = aba_store.create_run(
                conn,
                learner=name,
                condition=sweep.config.condition,
                trials=sweep.config.trials,
                seed=sweep.config.seed,
                learner_config=asdict(learner_config),
                versions=versions(),
                config={
                    **asdict(sweep.config),
                    "part_trials": sweep.part_trials,
                    "settings": sweep.settings,
                    "executor": executor.name,
                },
            )
        runs.append(run_id)
    return _compute(kb, runs, executor, progress, finished)


def resume(
    kb: KnowledgeBase, run_id: int, executor: Executor, progress: Callable[[int, int], None] = lambda done, total: None
) -> dict:
    """Compute the parts of a split run that are not stored yet."""
    return _compute(kb, [run_id], executor, progress, lambda run: None)[0]


def is_split(run: dict) -> bool:
    return "part_trials" in run["config"]


def _sweep_of(run: dict) -> Sweep:
    stored = dict(run["config"])
    part_trials, settings = stored.pop("part_trials"), stored.pop("settings")
    stored.pop("executor", None)
    known = {f.name for f in dataclasses.fields(aba.ABAConfig)}
    return Sweep(
        run["learner"], settings, aba.ABAConfig(**{k: v for k, v in stored.items() if k in known}), part_trials
    )


def _compute(
    kb: KnowledgeBase,
    run_ids: list[int],
    executor: Executor,
    progress: Callable[[int, int], None],
    finished: Callable[[dict], None],
) -> list[dict]:
    parts: list[tuple[int, Part]] = []
    trials: dict[int, int] = {}
    with kb.begin() as conn:
        for run_id in run_ids:
            run = aba_store.load_run(conn, run_id)
            if run is None or not is_split(run):
                raise InputError(f"run {run_id} was not computed in parts")
            trials[run_id] = run["trials"]
            sweep, stored = _sweep_of(run), aba_store.stored_parts(conn, run_id)
            parts.extend(
                (run_id, Part(sweep.learner, sweep.settings, sweep.config, first, count))
                for first, count in split(sweep.config, sweep.part_trials)
                if first not in stored
            )
            # Queued until its first part arrives: a sweep submits every run at once, and the
            # executor computes only as many parts at a time as it has workers.
            aba_store.set_status(conn, run_id, "running" if stored else "queued")
    left = {run_id: sum(1 for r, _ in parts if r == run_id) for run_id in run_ids}
    try:
        with _terminate_as_interrupt():
            for i, result in executor.run_parts([p for _, p in parts], progress):
                run_id = parts[i][0]
                with kb.begin() as conn:
                    aba_store.save_part(
                        conn,
                        run_id,
                        result.first,
                        result.logs,
                        seconds=result.seconds,
                        steps=result.steps,
                        worker=result.worker,
                    )
                    left[run_id] -= 1
                    aba_store.set_status(conn, run_id, "done" if _stored_whole(conn, run_id, trials) else "running")
                if left[run_id] == 0:
                    with kb.begin() as conn:
                        done = aba_store.load_run(conn, run_id)
                    if done is not None:
                        finished(done)
    except BaseException:
        with kb.begin() as conn:  # the parts stored stay; `capa abatest resume RUN` computes the rest
            for run_id, n in left.items():
                if n:
                    aba_store.set_status(conn, run_id, "interrupted")
        raise
    with kb.begin() as conn:
        for run_id, n in left.items():
            if n == 0:  # done only if the database holds every trial, whatever the workers said
                aba_store.set_status(conn, run_id, "done" if _stored_whole(conn, run_id, trials) else "interrupted")
        loaded = [aba_store.load_run(conn, run_id) for run_id in run_ids]
    return [run for run in loaded if run is not None]


def _terminate_as_interrupt() -> AbstractContextManager[None]:
    """SIGTERM (a scheduler ending the job, `kill`) stops a sweep as Ctrl-C does: the parts
    stored stay, the runs are marked interrupted, and `resume` computes the rest. Its default
    would end the process before that mark is written."""

    def interrupt(signum: int, frame: FrameType | None) -> None:
        raise KeyboardInterrupt

    return handled((signal.SIGTERM,), interrupt)


def _stored_whole(conn: Connection, run_id: int, trials: dict[int, int]) -> bool:
    """Every trial of the run is in a stored part."""
    return sum(aba_store.stored_parts(conn, run_id).values()) >= trials[run_id]

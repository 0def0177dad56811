"""`capa abatest`: run the ABA experiment for learners, stored as it goes, resumable.

A run is stored block by block: every `every_seconds` of work, between two lock-steps, the
epochs finished since the last block, the phases, the learner's events and a checkpoint of the
whole harness (env, learner, random generators) go into the database in one transaction, with
a heartbeat. Ctrl-C or SIGTERM stops at the next lock-step, stores a last block and marks the
run `interrupted`; `kill -9` leaves it `running` with a heartbeat that goes stale. Either way
`resume(RUN)` continues from the checkpoint and ends exactly as an uninterrupted run would.
A checkpoint is data, never a pickle (`capa.rl.aba.checkpoint`): resuming runs nothing a shared
database holds. A learner whose state cannot be written so (ONA: its reasoners live in their
processes) has its epochs stored as it goes, but no checkpoint.
"""

from __future__ import annotations

import contextlib
import logging
import os
import platform
import signal
import threading
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict
from typing import TYPE_CHECKING

from capa import __version__
from capa.core.errors import CapaError, InputError
from capa.core.signals import handled
from capa.kb import aba_store
from capa.kb.base import KnowledgeBase
from capa.rl.aba import checkpoint
from capa.rl.aba import experiment as aba
from capa.rl.learners import canonical, make_config

if TYPE_CHECKING:
    from types import FrameType

    from sqlalchemy import Connection

log = logging.getLogger(__name__)

EVERY_SECONDS = 60.0  # a block of epochs, its checkpoint and the heartbeat, this often
STALE_AFTER = 3  # heartbeats missed before a `running` run counts as abandoned


def versions() -> dict:
    import gymnasium
    import numpy
    import torch

    return {
        "capa": __version__,
        "python": platform.python_version(),
        "numpy": numpy.__version__,
        "torch": torch.__version__,
        "gymnasium": gymnasium.__version__,
    }


class Interrupted(CapaError):
    exit_code = 130


def run_and_store(
    kb: KnowledgeBase,
    learner: str,
    config: aba.ABAConfig,
    overrides: dict[str, str],
    progress: Callable[[int, int], None] = lambda done, total: None,
    every_seconds: float = EVERY_SECONDS,
) -> dict:
    """Start a run of `learner` and drive it to the end; the stored run."""
    name = canonical(learner)
    learner_config = make_config(name, overrides)
    state = aba.start(name, learner_config, config)
    owner = uuid.uuid4().hex
    with kb.begin() as conn:
        run_id = aba_store.create_run(
            conn,
            learner=name,
            condition=config.condition,
            trials=config.trials,
            seed=config.seed,
            config=asdict(config),
            learner_config=state.learner_config,
            versions=_versions_for(state),
            reports_events=state.learner.reports_events,
            owner=owner,
            heartbeat_seconds=every_seconds,
        )
    return _drive(kb, run_id, state, progress, every_seconds, owner)


def resume(
    kb: KnowledgeBase,
    run_id: int,
    progress: Callable[[int, int], None] = lambda done, total: None,
    every_seconds: float = EVERY_SECONDS,
) -> dict:
    """Continue an interrupted or abandoned run from its checkpoint; the stored run."""
    with kb.begin() as conn:
        run = aba_store.load_run(conn, run_id)
        if run is None:
            raise InputError(f"no ABA run {run_id}; `capa abatest list` shows them")
        if run["status"] == "done":
            raise InputError(f"run {run_id} is complete; nothing to resume")
        blob = aba_store.load_checkpoint(conn, run_id)
        owner = uuid.uuid4().hex
        taken = aba_store.claim(conn, run_id, owner, every_seconds, STALE_AFTER)
        if not taken.won:
            raise CapaError(
                f"run {run_id} is being run by another process (its heartbeat is fresh); "
                f"if that process is gone, try again in {max(taken.wait, 1.0):.0f} s "
                f"(the heartbeat counts as stale after {STALE_AFTER} x the run's own interval, "
                f"{taken.interval:g} s)"
            )
        if blob is None:  # claimed, and nothing to continue from: it is interrupted, and starts again
            aba_store.set_status(conn, run_id, "interrupted", owner)
    if blob is None:
        raise CapaError(
            f"run {run_id} has no checkpoint to resume from (it stopped before its first block, "
            f"or {run['learner']} cannot be checkpointed); start it again"
        )
    try:
        state = checkpoint.loads(blob)
        # The harness's own mark of its layout, checked as well as the blob's.
        made_by = vars(state).get("checkpoint_format", 1) if isinstance(state, aba.ABAState) else "not a run"
        unreadable = None
    except checkpoint.OtherFormat as err:
        made_by, unreadable = err.made_by, None
    except checkpoint.CheckpointError as err:  # damaged, or written by something that is not capa
        made_by, unreadable = None, err
    if unreadable is not None or made_by != aba.CHECKPOINT_FORMAT:
        with kb.begin() as conn:
            aba_store.set_status(conn, run_id, "interrupted", owner)  # claimed above; nobody is running it
        if unreadable is not None:
            raise CapaError(
                f"run {run_id}'s checkpoint is not one capa can read ({unreadable}); its epochs are "
                "kept; start the run again"
            )
        raise CapaError(
            f"run {run_id}'s checkpoint was written by another capa (format {made_by}, this one "
            f"reads {aba.CHECKPOINT_FORMAT}); start the run again"
        )
    return _drive(kb, run_id, state, progress, every_seconds, owner)


def _versions_for(state: aba.ABAState) -> dict:
    return {**versions(), **state.learner.provenance()}  # ONA: the binary's sha256


def _drive(
    kb: KnowledgeBase,
    run_id: int,
    state: aba.ABAState,
    progress: Callable[[int, int], None],
    every_seconds: float,
    owner: str | None = None,
) -> dict:
    """Advance the run to its end, storing a block every `every_seconds` - each in a transaction
    that first checks this process still owns the run (`aba_store.hold`)."""
    writable = True

    def store_block(st: aba.ABAState, status: str = "running") -> None:
        nonlocal writable
        blob = None
        if writable and status != "done":
            try:
                blob = checkpoint.dumps(st)
            except checkpoint.Uncheckpointable as why:
                writable = False
                log.info(
                    "%s cannot be checkpointed (it holds %s); its epochs are stored as they go", st.learner_name, why
                )
        with kb.begin() as conn:
            aba_store.hold(conn, run_id, owner)
            aba_store.save_progress(
                conn, run_id, [asdict(t) for t in st.logs], seconds=st.seconds, steps=st.total_steps, status=status
            )
            if blob is not None:
                aba_store.save_checkpoint(conn, run_id, st.finished_epochs, blob)
            if status == "done":
                aba_store.finish(conn, run_id)

    stop = threading.Event()
    try:
        with _stop_on_signals(stop):
            aba.advance(state, progress, store_block, every_seconds, should_stop=stop.is_set)
    except BaseException:
        with kb.begin() as conn:  # what the last block stored stays; the run can resume from it
            aba_store.set_status(conn, run_id, "interrupted", owner)  # unless another process owns it now
        raise
    finally:
        aba.close(state)
    if not state.done:  # stopped by a signal, at a lock-step: the block just stored is whole
        with kb.begin() as conn:
            aba_store.set_status(conn, run_id, "interrupted", owner)
        raise Interrupted(
            f"interrupted: run {run_id} keeps {state.finished_epochs} epochs; "
            f"continue with: capa abatest resume {run_id}"
        )
    store_block(state, "done")
    with kb.begin() as conn:
        return _stored(conn, run_id)


@contextmanager
def _stop_on_signals(stop: threading.Event) -> Iterator[None]:
    """SIGINT and SIGTERM ask the run to stop at the next lock-step; a second SIGINT stops it at once."""

    def ask(signum: int, frame: FrameType | None) -> None:
        if stop.is_set() and signum == signal.SIGINT:
            raise KeyboardInterrupt
        stop.set()

    with handled((signal.SIGINT, signal.SIGTERM), ask):
        yield


def _run_one(url: str, name: str, config: aba.ABAConfig, overrides: dict[str, str]) -> int:
    # Ctrl-C reaches every worker too: each stops at its next step, keeps its block, and its
    # run can be resumed like a single one.
    with KnowledgeBase(url) as kb:
        return run_and_store(kb, name, config, overrides)["id"]


def run_parallel(
    kb: KnowledgeBase,
    jobs: list[tuple[str, dict[str, str], aba.ABAConfig]],
    workers: int,
    finished: Callable[[dict], None] = lambda run: None,
) -> list[dict]:
    """Each (learner, overrides, config) in its own process, `workers` at a time; each worker
    stores its run as it goes, so a long batch keeps what it did if it is stopped. The runs
    come back in the jobs' order (`finished` sees them as they end), whichever ended first
    and whichever worker stored its run first."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    if kb.url in ("sqlite://", "sqlite:///:memory:"):
        raise InputError("--workers needs a database file: each worker stores its run there as it goes")
    runs: dict[int, dict] = {}
    # spawn, not fork: torch and numba threads do not survive a fork.
    with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [
            pool.submit(_run_one, kb.url, canonical(name), config, overrides) for name, overrides, config in jobs
        ]

        def forward(signum: int, frame: FrameType | None) -> None:
            # Ctrl-C reaches the workers through the terminal; a SIGTERM (a scheduler, `kill`)
            # reaches this process only, and its workers (and their reasoners) would run on:
            # each is asked to stop as after Ctrl-C, and jobs not yet started are dropped.
            for future in futures:
                future.cancel()
            processes = getattr(pool, "_processes", None) or {}  # pid -> worker process
            for pid in list(processes):
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGTERM)

        index = {future: i for i, future in enumerate(futures)}
        with handled((signal.SIGTERM,), forward):
            for future in as_completed(futures):
                if future.cancelled():
                    continue
                with kb.begin() as conn:
                    run = _stored(conn, future.result())
                runs[index[future]] = run
                finished(run)
    return [runs[i] for i in sorted(runs)]


def store(kb: KnowledgeBase, result: aba.ABAResult) -> dict:
    """A finished result (from `aba.run`) stored whole."""
    config, name = result.config, result.learner
    with kb.begin() as conn:
        run_id = aba_store.save_run(
            conn,
            learner=name,
            condition=config.condition,
            trials=config.trials,
            seed=config.seed,
            config=asdict(config),
            learner_config=result.learner_config,
            versions=versions(),
            seconds=result.seconds,
            steps=result.steps,
            logs=[asdict(t) for t in result.trials],
            reports_events=result.reports_events,
        )
        return _stored(conn, run_id)


def _stored(conn: Connection, run_id: int) -> dict:
    run = aba_store.load_run(conn, run_id)
    assert run is not None, f"run {run_id} was stored in this transaction"
    return run

"""Where ABA work is computed: in this process (`local`) or on a Ray cluster (`ray`).

Either way the work is `capa.rl.aba.parts` - a part of a run, or an A1 evaluation for `capa tune`
- and the caller (the driver) stores what comes back: Ray workers never open the database, so
a SQLite file on the driver's disk serves a cluster. Ray retries a part whose worker dies
(`RETRIES`); the driver stores each part once (`aba_store.save_part`).

Progress and pruning cross from the workers through a small Ray actor (`_Board`): each worker
posts how far it is, and a tune trial its rolling means; the driver reads them, and cancels a
trial the Optuna pruner stops.
"""

from __future__ import annotations

import _thread
import logging
import os
import socket
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, nullcontext
from typing import Any, Protocol
from urllib.parse import urlparse

from capa.core.errors import CapaError, InputError, Interruption
from capa.rl.aba import experiment as aba
from capa.rl.aba.parts import A1Outcome, Part, PartResult, Report, evaluate_a1, run_part

log = logging.getLogger(__name__)

EXECUTORS = ("local", "ray")
RETRIES = 3  # a part whose worker dies is computed again this many times at most
CONNECT_SECONDS = 3.0  # a Ray address that does not answer within this is an error
POLL_SECONDS = 0.5
LOCAL_OBJECT_STORE = 200 * 10**6  # bytes, a local cluster's
POST_SECONDS = 1.0  # a worker posts its progress at most this often
# The head not answering this long is lost (Ray itself waits 60 s, then ends the process with
# its own log line and nothing of capa's).
LOST_SECONDS = 10.0
# For the tests of retries: a part task that starts while this file is missing creates it and
# exits hard, as a worker killed mid-run would.
EXIT_ONCE_ENV = "CAPA_RAY_EXIT_ONCE"


class Executor(Protocol):
    name: str
    workers: int

    def run_parts(
        self, parts: Sequence[Part], progress: Callable[[int, int], None]
    ) -> Iterator[tuple[int, PartResult]]:
        """(index into `parts`, its result) as each part is done."""
        ...

    def evaluate(
        self, learner: str, settings: dict[str, str], config: aba.ABAConfig, every: int, report: Report
    ) -> A1Outcome: ...

    def close(self) -> None: ...


class LocalExecutor:
    name = "local"
    workers = 1

    def run_parts(
        self, parts: Sequence[Part], progress: Callable[[int, int], None]
    ) -> Iterator[tuple[int, PartResult]]:
        done_before = 0
        total = sum(_most(p) for p in parts)
        for i, part in enumerate(parts):

            def report(done: int, most: int, value: float | None, before: int = done_before) -> bool:
                progress(before + done, total)
                return False

            result = run_part(part, report=report)
            done_before += _most(part)
            yield i, result

    def evaluate(
        self, learner: str, settings: dict[str, str], config: aba.ABAConfig, every: int, report: Report
    ) -> A1Outcome:
        return evaluate_a1(learner, settings, config, every, report)

    def close(self) -> None:
        pass


def _most(part: Part) -> int:
    return aba.most_epochs(part.config, part.trials)


def make_executor(name: str, ray_address: str | None = None, workers: int = 2, nice: int = 0) -> Executor:
    if name == "local":
        return LocalExecutor()
    if name == "ray":
        return RayExecutor(ray_address, workers, nice)
    raise InputError(f"--executor {name!r}: choose {' or '.join(EXECUTORS)}")


def check_address(address: str) -> None:
    """One clear error, within CONNECT_SECONDS, when nothing listens at a host:port address."""
    if address in ("auto", "local"):
        return
    parsed = urlparse(address if "://" in address else f"ray://{address}")
    if not parsed.hostname or parsed.port is None:
        raise InputError(f"--ray-address {address!r}: expected HOST:PORT (e.g. 10.0.0.5:6379), ray://HOST:PORT or auto")
    try:
        socket.create_connection((parsed.hostname, parsed.port), timeout=CONNECT_SECONDS).close()
    except OSError as err:
        raise InputError(
            f"no Ray cluster answers at {address} ({err.strerror or type(err).__name__}); "
            "start one with `ray start --head`, or leave --ray-address out for a local one"
        ) from None


class RayExecutor:
    name = "ray"

    def __init__(self, address: str | None = None, workers: int = 2, nice: int = 0) -> None:
        self.nice = nice  # the priority the tasks compute at (Ray starts its workers at 15-19)
        try:
            import ray
        except ImportError:
            raise CapaError("--executor ray needs Ray: pip install 'capa[ray]'") from None
        self.ray = ray
        address = address or os.environ.get("RAY_ADDRESS") or None
        if address:
            check_address(address)
        self._local = not address
        if not ray.is_initialized():
            # A small object store: what crosses it is a part's logs, and a container's /dev/shm
            # may be small.
            kwargs: dict[str, Any] = {
                "logging_level": logging.WARNING,
                "log_to_driver": False,
                "include_dashboard": False,
                "object_store_memory": LOCAL_OBJECT_STORE,
            }
            try:
                if address:
                    ray.init(address=address, logging_level=logging.WARNING, log_to_driver=False)
                else:
                    ray.init(num_cpus=workers, **kwargs)
            except (ConnectionError, RuntimeError, ValueError) as err:
                raise InputError(
                    f"cannot join the Ray cluster at {address or 'local'}: {str(err).splitlines()[0]}"
                ) from None
        self.workers = int(ray.cluster_resources().get("CPU", workers))
        self.board = _board_class(ray).remote()
        self._board_lost = False
        self._part = ray.remote(max_retries=RETRIES)(_part_task)
        self._a1 = ray.remote(max_retries=RETRIES)(_a1_task)
        self._keys = 0
        self._lock = threading.Lock()

    def _key(self) -> str:
        with self._lock:
            self._keys += 1
            return f"{os.getpid()}-{self._keys}"

    @contextmanager
    def _watched(self) -> Iterator[None]:
        """The head watched while work is out (a local cluster is this process's own); a Ray
        error is one line: the head's loss when it stopped answering, else what Ray said."""
        address = None if self._local else self.ray.get_runtime_context().gcs_address
        with HeadWatch(address) if address else nullcontext() as watch:
            try:
                yield
            except self.ray.exceptions.RayError as err:  # an actor or task failed, or the head was lost
                if watch is not None and not watch.answers():
                    raise CapaError(watch.reason) from None
                where = "Ray cluster" if address else "local Ray cluster"
                raise CapaError(f"the {where} failed: {str(err).splitlines()[0]}") from None

    def run_parts(
        self, parts: Sequence[Part], progress: Callable[[int, int], None]
    ) -> Iterator[tuple[int, PartResult]]:
        with self._watched():
            yield from self._run_parts(parts, progress)

    def _run_parts(
        self, parts: Sequence[Part], progress: Callable[[int, int], None]
    ) -> Iterator[tuple[int, PartResult]]:
        ray = self.ray
        keys = [self._key() for _ in parts]
        exit_once = os.environ.get(EXIT_ONCE_ENV)
        pending = {
            self._part.remote(part, key, self.board, exit_once, self.nice): i
            for i, (part, key) in enumerate(zip(parts, keys))
        }
        total = sum(_most(p) for p in parts)
        finished_epochs = 0
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=POLL_SECONDS)
            for ref in ready:
                i = pending.pop(ref)
                try:
                    result = ray.get(ref)
                except ray.exceptions.RayError as err:
                    for other in pending:
                        ray.cancel(other, force=True)
                    raise CapaError(
                        f"part {parts[i].first}+{parts[i].trials} of {parts[i].learner} failed on Ray "
                        f"after {RETRIES} retries: {str(err).splitlines()[0]}"
                    ) from None
                finished_epochs += _most(parts[i])
                yield i, result
            posted = self._posted(lambda: self.board.snapshot.remote([keys[i] for i in pending.values()]), {})
            progress(finished_epochs + sum(done for done, _most_, _value in posted.values()), total)

    def _posted(self, ask: Callable[[], Any], none: Any) -> Any:
        """What the workers posted to the board, or `none` once the board is gone: it only shows
        progress (and lets the pruner see a tune trial's curve), so the work goes on without it."""
        if self._board_lost:
            return none
        try:
            return self.ray.get(ask())
        except self.ray.exceptions.RayError as err:
            log.warning("the progress board on Ray failed (%s); the work goes on", str(err).splitlines()[0])
            self._board_lost = True
            return none

    def evaluate(
        self, learner: str, settings: dict[str, str], config: aba.ABAConfig, every: int, report: Report
    ) -> A1Outcome:
        with self._watched():
            return self._evaluate(learner, settings, config, every, report)

    def _evaluate(
        self, learner: str, settings: dict[str, str], config: aba.ABAConfig, every: int, report: Report
    ) -> A1Outcome:
        ray = self.ray
        key = self._key()
        began = time.perf_counter()
        ref = self._a1.remote(learner, settings, config, every, key, self.board, self.nice)
        seen: list[tuple[int, float]] = []
        while True:
            ready, _ = ray.wait([ref], timeout=POLL_SECONDS)
            points = self._posted(lambda: self.board.points.remote(key), [])
            for epochs, cap, value in points[len(seen) :]:
                seen.append((epochs, value))
                if report(epochs, cap, value):  # pruned: the task is cancelled, its answer not needed
                    ray.cancel(ref)
                    return A1Outcome(
                        config.trials,
                        0,
                        config.max_epochs + 1,
                        config.max_epochs,
                        seen,
                        True,
                        time.perf_counter() - began,
                    )
            if ready:
                try:
                    return ray.get(ref)
                except ray.exceptions.RayError as err:
                    raise CapaError(f"a tune trial failed on Ray: {str(err).splitlines()[0]}") from None

    def close(self) -> None:
        pass  # the connection ends with the process; a local cluster with it


class HeadWatch:
    """Probes the Ray head's port every second while work is out; once it has not answered for
    LOST_SECONDS, interrupts the main thread (which may be waiting inside Ray) with the reason
    (`capa.core.errors.Interruption`): the runs are marked interrupted, and the CLI says why."""

    def __init__(self, address: str) -> None:
        host, _, port = address.rpartition(":")
        self.address, self.where = address, (host, int(port))
        self.lost = False
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._watch, daemon=True, name="capa-ray-head-watch")

    @property
    def reason(self) -> str:
        return (
            f"the Ray head at {self.address} stopped answering; the parts stored so far are kept: "
            "`capa abatest resume RUN` computes the rest"
        )

    def answers(self) -> bool:
        try:
            socket.create_connection(self.where, timeout=1.0).close()
            return True
        except OSError:
            return False

    def _watch(self) -> None:
        answered = time.monotonic()
        while not self._done.wait(1.0):
            if self.answers():
                answered = time.monotonic()
            elif time.monotonic() - answered >= LOST_SECONDS and not self._done.is_set():
                self.lost = True
                Interruption.reason = self.reason
                _thread.interrupt_main()
                return

    def __enter__(self) -> HeadWatch:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._done.set()


def _poster(board: Any, key: str) -> Report:
    """A worker's report callback: progress posted at most every POST_SECONDS, values always;
    it never asks to stop (the driver cancels a pruned task).

    A post never waits for the board: a Ray task blocked in `ray.get` or `ray.wait` hands its
    CPU back and Ray starts another task on it - two workers per core, each half as fast."""
    last = 0.0

    def post(done: int, most: int, value: float | None) -> bool:
        nonlocal last
        now = time.monotonic()
        if value is not None or now - last >= POST_SECONDS:
            last = now
            board.post.remote(key, done, most, value)
        return False

    return post


def at_priority(nice: int) -> int:
    """Run this process at `nice` where it may (lowering it needs the privilege to); the nice
    it runs at."""
    current = os.getpriority(os.PRIO_PROCESS, 0)
    if current != nice:
        try:
            os.setpriority(os.PRIO_PROCESS, 0, nice)
        except PermissionError:
            log.warning(
                "a Ray worker runs at nice %d: going to %d needs the privilege to raise priority", current, nice
            )
    return os.getpriority(os.PRIO_PROCESS, 0)


def _part_task(part: Part, key: str, board: Any, exit_once: str | None, nice: int = 0) -> PartResult:
    at_priority(nice)
    if exit_once and not os.path.exists(exit_once):
        open(exit_once, "w").close()
        os._exit(1)  # as if the worker were killed mid-part: Ray runs the part again
    return run_part(part, report=_poster(board, key))


def _a1_task(
    learner: str, settings: dict[str, str], config: aba.ABAConfig, every: int, key: str, board: Any, nice: int = 0
) -> A1Outcome:
    at_priority(nice)
    return evaluate_a1(learner, settings, config, every, report=_poster(board, key))


def _board_class(ray: Any) -> Any:
    class Board:
        """Progress and rolling means by key (no database here)."""

        def __init__(self) -> None:
            self.progress: dict[str, tuple[int, int, float | None]] = {}
            self.values: dict[str, list[tuple[int, int, float]]] = {}

        def post(self, key: str, done: int, most: int, value: float | None) -> None:
            self.progress[key] = (done, most, value)
            if value is not None:
                self.values.setdefault(key, []).append((done, most, value))

        def snapshot(self, keys: list[str]) -> dict:
            return {k: self.progress[k] for k in keys if k in self.progress}

        def points(self, key: str) -> list:
            return self.values.get(key, [])

    return ray.remote(num_cpus=0)(Board)

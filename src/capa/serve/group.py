"""Group commit: writes that arrive while one is under way share the next transaction.

Requests that write put their job in a queue; one writer thread takes every queued job (up to
`most`) and writes them in one transaction, then hands each its own result, so a commit's fixed
cost (the lock, the reads that start a step, the commit itself) is paid once a group instead of
once a request. A request is answered only after the transaction holding its job committed. If
a group fails as a whole, its jobs are written again one at a time, so one bad job gets its own
error and the others their results, as they would have without grouping.

The writer runs while there is work and waits up to `linger` seconds for more before it ends
(the next job then starts a new one): starting a thread blocks the caller until the thread runs,
which on the event loop cost 12 % of a busy server's time when every group started its own. It
holds `lock` while it writes: other writers of the same store (feedback) take it too.
An HTTP route awaits `asubmit` on the event loop, which keeps parsing requests meanwhile; a
thread calls `submit`.
"""

from __future__ import annotations

import asyncio
import threading
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any, Generic, TypeVar

J = TypeVar("J")
R = TypeVar("R")


class _Ticket:
    __slots__ = ("job", "result", "error", "done", "loop", "future")

    def __init__(self, job: Any, loop: asyncio.AbstractEventLoop | None = None) -> None:
        self.job = job
        self.result: Any = None
        self.error: BaseException | None = None
        self.done = threading.Event() if loop is None else None
        self.loop = loop
        self.future: asyncio.Future | None = loop.create_future() if loop is not None else None

    def finish(self, result: Any = None, error: BaseException | None = None) -> None:
        self.result, self.error = result, error
        if self.loop is None:
            assert self.done is not None
            self.done.set()
        else:
            try:
                self.loop.call_soon_threadsafe(self._resolve)
            except RuntimeError:  # the event loop closed (the server stopped): nobody to answer
                pass

    def _resolve(self) -> None:
        assert self.future is not None
        if self.future.cancelled():  # the client went away; the job was still written
            return
        if self.error is not None:
            self.future.set_exception(self.error)
        else:
            self.future.set_result(self.result)


class GroupCommit(Generic[J, R]):
    def __init__(
        self, write: Callable[[Sequence[J]], list[R]], lock: threading.Lock, most: int = 64, linger: float = 1.0
    ) -> None:
        self._write = write  # jobs, in order -> their results, in one transaction
        self.lock = lock
        self.most = most
        self.linger = linger  # seconds an idle writer waits for the next job before it ends
        self._queue: deque[_Ticket] = deque()
        self._queue_lock = threading.Lock()
        self._arrived = threading.Condition(self._queue_lock)
        self._writing = False
        self.groups = 0  # transactions written, for the benchmark and tests
        self.jobs = 0

    def submit(self, job: J) -> R:
        """Write `job` with whatever else is queued; its result once that has committed."""
        ticket = _Ticket(job)
        self._enqueue(ticket)
        assert ticket.done is not None
        ticket.done.wait()
        if ticket.error is not None:
            raise ticket.error
        return ticket.result

    async def asubmit(self, job: J) -> R:
        """`submit` for a coroutine: the event loop goes on while the writer writes."""
        ticket = _Ticket(job, asyncio.get_running_loop())
        self._enqueue(ticket)
        assert ticket.future is not None
        return await ticket.future

    def _enqueue(self, ticket: _Ticket) -> None:
        with self._arrived:
            self._queue.append(ticket)
            if self._writing:
                self._arrived.notify()
                return
            self._writing = True
        threading.Thread(target=self._writer, name="capa-writer", daemon=True).start()

    def _writer(self) -> None:
        try:
            while True:
                with self._arrived:
                    if not self._queue:
                        self._arrived.wait(self.linger)
                    if not self._queue:
                        self._writing = False
                        return
                    group = [self._queue.popleft() for _ in range(min(self.most, len(self._queue)))]
                with self.lock:
                    self._run(group)
        except BaseException:  # interrupted: the next job starts a writer again
            with self._queue_lock:
                self._writing = False
            raise

    def _run(self, group: list[_Ticket]) -> None:
        try:
            results = self._write([t.job for t in group])
        except Exception as err:
            if len(group) > 1:
                for ticket in group:
                    self._run([ticket])
                return
            group[0].finish(error=err)
            return
        except BaseException as err:  # the writer is interrupted: nobody waits for ever
            for ticket in group:
                ticket.finish(error=err)
            raise
        self.groups += 1
        self.jobs += len(group)
        for ticket, result in zip(group, results):
            ticket.finish(result)

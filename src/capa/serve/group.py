"""Group commit: writes that arrive while one is under way share the next transaction.

A request that writes joins a queue and waits for the write lock; whichever waiting request
gets it first writes every queued job (up to `most`) in one transaction and hands each its
own result, so a commit's fixed cost (the lock, the reads that start a step, the commit
itself) is paid once per group instead of once per request. Each request is answered only
after the transaction holding its job has committed. If a group fails as a whole, its jobs
are written again one at a time, so one bad job gets its own error and the others their
results, as they would have without grouping.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

J = TypeVar("J")
R = TypeVar("R")


@dataclass
class _Ticket(Generic[J]):
    job: J
    done: bool = False
    result: Any = None
    error: BaseException | None = field(default=None, repr=False)


class GroupCommit(Generic[J, R]):
    def __init__(self, write: Callable[[Sequence[J]], list[R]], lock: threading.Lock, most: int = 64) -> None:
        self._write = write  # jobs, in order -> their results, in one transaction
        self.lock = lock  # held while writing; other writers (feedback) take it too
        self.most = most
        self._queue_lock = threading.Lock()
        self._queue: list[_Ticket[J]] = []
        self.groups = 0  # transactions written, for the benchmark and tests
        self.jobs = 0

    def submit(self, job: J) -> R:
        ticket = _Ticket(job)
        with self._queue_lock:
            self._queue.append(ticket)
        while not ticket.done:
            with self.lock:
                if ticket.done:
                    break
                with self._queue_lock:
                    group, self._queue = self._queue[: self.most], self._queue[self.most :]
                if group:
                    self._run(group)
        if ticket.error is not None:
            raise ticket.error
        return ticket.result

    def _run(self, group: list[_Ticket[J]]) -> None:
        try:
            results = self._write([t.job for t in group])
        except Exception as err:
            if len(group) > 1:
                for ticket in group:
                    self._run([ticket])
                return
            group[0].error = err
            group[0].done = True
            return
        except BaseException as err:  # the writer is interrupted: nobody waits for ever
            for ticket in group:
                ticket.error, ticket.done = err, True
            raise
        self.groups += 1
        self.jobs += len(group)
        for ticket, result in zip(group, results):
            ticket.result, ticket.done = result, True

"""How many requests a stage keeps in flight: at most its slots, fewer while latency climbs.

A server with a queue answers later the more it is sent; once the wait passes the read
timeout, the client gives up, the server cancels, and the retry joins the back of the queue
- nothing gets through. So each answer's latency is compared with the recent ones: one that
takes more than `slow` times their median lowers the limit by one (down to 1), and
`recover` answers in a row within `fast` times the median raise it again (up to the slots).
Time spent waiting here for a turn is not a request's latency, and counts toward no timeout.
"""

from __future__ import annotations

import asyncio
import logging
import statistics
import time
from collections import deque
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

log = logging.getLogger(__name__)


class AdaptiveLimit:
    def __init__(
        self, slots: int, name: str = "", *, window: int = 8, slow: float = 2.0, fast: float = 1.2, recover: int = 8
    ) -> None:
        self.slots, self.limit, self.name = slots, slots, name
        self.window, self.slow, self.fast, self.recover = window, slow, fast, recover
        self.in_flight = 0
        self.latencies: deque[float] = deque(maxlen=window)
        self._good = 0
        self._turn = asyncio.Condition()

    @asynccontextmanager
    async def slot(self) -> AsyncIterator[None]:
        async with self._turn:
            await self._turn.wait_for(lambda: self.in_flight < self.limit)
            self.in_flight += 1
        start = time.monotonic()
        try:
            yield
        finally:
            self._observe(time.monotonic() - start)
            async with self._turn:
                self.in_flight -= 1
                self._turn.notify_all()

    def _observe(self, seconds: float) -> None:
        if len(self.latencies) >= 3:
            median = statistics.median(self.latencies)
            if seconds > self.slow * median and self.limit > 1:
                self.limit -= 1
                self._good = 0
                log.info(
                    "%s: answers slow down (%.1f s against a median of %.1f s): %d in flight now",
                    self.name,
                    seconds,
                    median,
                    self.limit,
                )
            elif seconds <= self.fast * median:
                self._good += 1
                if self._good >= self.recover and self.limit < self.slots:
                    self.limit += 1
                    self._good = 0
            else:
                self._good = 0
        self.latencies.append(seconds)

"""Server-sent events: what the server decides, pushed to every page and robot that follows it.

`GET /events` is a text/event-stream (the browser's EventSource, or any HTTP client reading
lines): one `detection` event per observation once its transaction has committed, one
`feedback` event per label, each `data:` a JSON object as the matching JSON route returns it,
and a comment every KEEPALIVE seconds so proxies keep the connection open. Each event carries
an `id:` (the observation's seq), so a client that reconnects with `Last-Event-ID` (the
browser does so by itself) or `?since=SEQ` is sent the detections it missed from the store
first. A follower too slow to keep up (QUEUE events behind) is dropped; it reconnects and
catches up the same way.
"""

from __future__ import annotations

import asyncio
import json
import threading
from collections.abc import AsyncIterator, Callable

KEEPALIVE = 15.0  # seconds between comments on a quiet stream
QUEUE = 1000  # events a follower may fall behind before it is dropped
POLL = 1.0  # seconds between reads of the store where another process writes (`capa dashboard`)


def frame(kind: str, data: dict, event_id: int | None = None) -> str:
    """One event as the wire carries it."""
    head = f"id: {event_id}\n" if event_id is not None else ""
    return f"{head}event: {kind}\ndata: {json.dumps(data, separators=(',', ':'))}\n\n"


class Broadcaster:
    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._followers: dict[asyncio.Queue, asyncio.AbstractEventLoop] = {}

    def publish(self, kind: str, data: dict) -> None:
        """From any thread: hand the event to every follower's event loop."""
        with self._lock:
            followers = list(self._followers.items())
        for queue, loop in followers:
            try:
                loop.call_soon_threadsafe(self._offer, queue, (kind, data))
            except RuntimeError:  # that follower's loop has closed
                self._drop(queue)

    def _offer(self, queue: asyncio.Queue, event: tuple[str, dict]) -> None:
        try:
            queue.put_nowait(event)
        except asyncio.QueueFull:  # too slow: dropped, it reconnects and catches up from the store
            self._drop(queue)

    def _drop(self, queue: asyncio.Queue) -> None:
        with self._lock:
            self._followers.pop(queue, None)

    async def stream(
        self,
        missed: Callable[[], list[dict]],
        disconnected: Callable[[], object],
        poll: Callable[[int], list[dict]] | None = None,
        after: int = -1,
    ) -> AsyncIterator[str]:
        """The events from now on, after the detections `missed()` gives (read once the
        follower is registered, so none falls between the two). With `poll` (`capa dashboard`,
        where another process writes), the store is asked every POLL seconds for the
        detections after the last one sent (at first: `after`, where `missed` began)."""
        queue: asyncio.Queue = asyncio.Queue(QUEUE)
        with self._lock:
            self._followers[queue] = asyncio.get_running_loop()
        try:
            last = after
            yield ": capa events\n\n"
            for row in await asyncio.get_running_loop().run_in_executor(None, missed):
                last = max(last, int(row["seq"]))
                yield frame("detection", row, row["seq"])
            quiet = 0.0
            while queue in self._followers:
                if poll is not None:
                    await asyncio.sleep(POLL)
                    rows = await asyncio.get_running_loop().run_in_executor(None, poll, last)
                    for row in rows:
                        last = max(last, int(row["seq"]))
                        yield frame("detection", row, row["seq"])
                    quiet = 0.0 if rows else quiet + POLL
                    if quiet >= KEEPALIVE:
                        quiet = 0.0
                        if await disconnected():  # type: ignore[misc]
                            return
                        yield ": keep-alive\n\n"
                    continue
                try:
                    kind, data = await asyncio.wait_for(queue.get(), KEEPALIVE)
                except TimeoutError:
                    if await disconnected():  # type: ignore[misc]
                        return
                    yield ": keep-alive\n\n"
                    continue
                seq = data.get("seq")
                if kind == "detection" and seq is not None and seq <= last:
                    continue  # sent already from the store
                yield frame(kind, data, seq if kind == "detection" else None)
        finally:
            self._drop(queue)

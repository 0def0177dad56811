"""Signal handlers for a block of work: installed on entry, the previous ones restored on exit."""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from types import FrameType

Handler = Callable[[int, FrameType | None], None]


@contextmanager
def handled(signums: Iterable[int], handler: Handler) -> Iterator[None]:
    """`handler` for each of `signums` inside the block. Only the main thread may install
    handlers; from any other (a worker's thread, a test's) the block runs with none."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    saved = {signum: signal.signal(signum, handler) for signum in signums}
    try:
        yield
    finally:
        for signum, previous in saved.items():
            signal.signal(signum, previous)

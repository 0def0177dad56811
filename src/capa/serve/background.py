"""The API server in a background thread of this process: for tests, benchmarks, and a robot
program that wants the agent next to its own loop (`BackgroundServer(app).url`)."""

from __future__ import annotations

import threading
import time
from typing import TYPE_CHECKING

import uvicorn

if TYPE_CHECKING:
    from starlette.types import ASGIApp


class BackgroundServer:
    """uvicorn on 127.0.0.1 (a free port unless given), started at once; `stop()` ends it."""

    def __init__(self, app: ASGIApp, host: str = "127.0.0.1", port: int = 0, timeout: float = 30.0) -> None:
        # An open event stream (GET /events) would hold a graceful shutdown for ever.
        self.server = uvicorn.Server(
            uvicorn.Config(app, host=host, port=port, log_level="warning", timeout_graceful_shutdown=3)
        )
        self.thread = threading.Thread(target=self.server.run, daemon=True, name="capa-serve")
        self.thread.start()
        deadline = time.monotonic() + timeout
        while not self.server.started:
            if not self.thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError("the API server did not start")
            time.sleep(0.02)
        bound = self.server.servers[0].sockets[0].getsockname()
        self.url = f"http://{host}:{bound[1]}"

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(10)

"""A real headless Chromium driven over the DevTools protocol, for the dashboard tests.

Debian's `chromium-headless-shell` (or `chromium`), installed by .ci/run, is started with a
debugging port of its own; a page is opened and JavaScript evaluated in it over the page's
websocket (the `websockets` package). `Browser.find()` is None where no Chromium is installed.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import shutil
import signal
import subprocess
import tempfile
import time

import httpx
from websockets.sync.client import connect

NAMES = ("chromium-headless-shell", "chromium", "chromium-browser", "google-chrome")


class Browser:
    def __init__(self, binary: str, port: int) -> None:
        self.profile = tempfile.mkdtemp(prefix="capa-chromium-")
        self.proc = subprocess.Popen(
            [
                binary,
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--no-first-run",
                f"--user-data-dir={self.profile}",
                f"--remote-debugging-port={port}",
                "--remote-allow-origins=*",
                "about:blank",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,  # its zygote, GPU and network processes: one group, ended together
        )
        self.base = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 30
        while True:
            try:
                pages = httpx.get(f"{self.base}/json/list", timeout=2).json()
                page = next(p for p in pages if p.get("type") == "page")
                break
            except (httpx.HTTPError, StopIteration, ValueError):
                if time.monotonic() > deadline or self.proc.poll() is not None:
                    self.close()
                    raise RuntimeError("Chromium did not open its debugging port") from None
                time.sleep(0.2)
        self._session = connect(page["webSocketDebuggerUrl"], max_size=2**24)
        self.ws = self._session.__enter__()  # held open for the browser's life; closed in close()
        self.ids = itertools.count(1)

    @classmethod
    def find(cls) -> str | None:
        return next((path for name in NAMES if (path := shutil.which(name))), None)

    def call(self, method: str, **params) -> dict:
        n = next(self.ids)
        self.ws.send(json.dumps({"id": n, "method": method, "params": params}))
        while True:
            message = json.loads(self.ws.recv(timeout=30))
            if message.get("id") == n:
                if "error" in message:
                    raise RuntimeError(f"{method}: {message['error']}")
                return message.get("result", {})

    def open(self, url: str) -> None:
        self.call("Page.enable")
        self.call("Page.navigate", url=url)
        self.wait_for("document.readyState === 'complete'")

    def js(self, expression: str):
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in result:
            raise RuntimeError(f"{expression}: {result['exceptionDetails'].get('text')}")
        return result["result"].get("value")

    def wait_for(self, expression: str, timeout: float = 10.0):
        """Until `expression` is truthy in the page (polled); its value."""
        deadline = time.monotonic() + timeout
        while True:
            value = self.js(expression)
            if value:
                return value
            if time.monotonic() > deadline:
                raise TimeoutError(f"the page never had {expression}")
            time.sleep(0.05)

    def screenshot(self, path) -> None:
        import base64

        self.call("Emulation.setDeviceMetricsOverride", width=1280, height=800, deviceScaleFactor=1, mobile=False)
        data = self.call("Page.captureScreenshot", format="png")["data"]
        path.write_bytes(base64.b64decode(data))

    def close(self) -> None:
        try:
            if hasattr(self, "_session"):
                self._session.__exit__(None, None, None)
        finally:
            # Killing the browser alone leaves its helper processes running, and writing into
            # the profile folder as it is removed: end the whole group, then remove it.
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(10)
            shutil.rmtree(self.profile, ignore_errors=True)

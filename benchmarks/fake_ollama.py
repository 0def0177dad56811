"""A local stand-in for an Ollama server, for benchmarks: the real wire format, a fixed delay.

POST /api/show answers a vision-capable model; POST /api/chat answers after `delay` seconds,
with a description for a request that carries images and keyword JSON otherwise. Threaded, so
concurrent requests overlap as they would on a server that batches. Loopback only.

`FakeOllama` serves from a thread of the caller's process; `served(delay)` starts this file
as its own process (as a real server is), so the server does not compete for the client's GIL.
"""

from __future__ import annotations

import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer


class FakeOllama:
    def __init__(self, delay: float = 0.2) -> None:
        self.delay = delay
        self.requests = 0
        self._lock = threading.Lock()
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args) -> None:  # quiet
                pass

            def do_POST(self) -> None:
                body = json.loads(self.rfile.read(int(self.headers.get("Content-Length", 0))) or b"{}")
                with outer._lock:
                    outer.requests += 1
                if self.path == "/api/show":
                    reply = {"capabilities": ["completion", "vision"]}
                else:
                    time.sleep(outer.delay)
                    message = body["messages"][0]
                    content = (
                        "A person lifts a box in a kitchen."
                        if message.get("images")
                        else json.dumps({"keywords": ["person", "lift", "box", "kitchen"]})
                    )
                    reply = {
                        "model": body.get("model"),
                        "message": {"role": "assistant", "content": content},
                        "done": True,
                    }
                data = json.dumps(reply).encode()
                self.send_response(200)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}"
        self._thread = threading.Thread(target=self.server.serve_forever, daemon=True)

    def __enter__(self) -> FakeOllama:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.server.shutdown()
        self.server.server_close()


class served:
    """`with served(0.2) as url:` a FakeOllama in a child process, stopped on exit."""

    def __init__(self, delay: float = 0.2) -> None:
        self.delay = delay

    def __enter__(self) -> str:
        import subprocess
        import sys

        self.proc = subprocess.Popen([sys.executable, __file__, str(self.delay)], stdout=subprocess.PIPE, text=True)
        return self.proc.stdout.readline().strip()

    def __exit__(self, *exc) -> None:
        self.proc.terminate()
        self.proc.wait(timeout=10)


if __name__ == "__main__":
    import sys

    with FakeOllama(float(sys.argv[1]) if len(sys.argv) > 1 else 0.2) as fake:
        print(fake.url, flush=True)
        threading.Event().wait()

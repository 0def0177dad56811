"""`capa serve`: the deployed agent as an HTTP API, for a robot or a ROS bridge."""

from __future__ import annotations

import ipaddress
import socket
from typing import Annotated

import typer

from capa.commands import perception as opts
from capa.commands.common import err, state
from capa.errors import InputError


def _loopback(host: str) -> bool:
    try:
        return all(ipaddress.ip_address(info[4][0]).is_loopback
                   for info in socket.getaddrinfo(host, None, proto=socket.IPPROTO_TCP))
    except (OSError, ValueError):
        return False


@opts.perception_options
def serve(
    ctx: typer.Context,
    host: Annotated[str, typer.Option(help="Address to listen on. Anything but loopback needs --token.")] = "127.0.0.1",
    port: Annotated[int, typer.Option(min=1, max=65535, help="TCP port.")] = 8765,
    token: Annotated[str | None, typer.Option(envvar="CAPA_SERVE_TOKEN", show_envvar=True,
                                              help="Bearer token every request must carry (never logged).")] = None,
    *,
    perception,
) -> None:
    """Serve the agent over HTTP: POST an observation (keywords or a camera frame), get the
    decision, the best task and the sentence to say; POST feedback later; read the AKB.

    One writer at a time over the same KB `capa adapt` uses (a run named "serve", continued
    after a restart). Interactive API docs at http://HOST:PORT/docs.

    Example: capa serve --port 8765

    Example: curl -s localhost:8765/observations -H 'content-type: application/json' -d '{"keywords": ["cup"]}'
    """
    if token is not None and len(token) < 16:
        raise InputError("--token must be at least 16 characters")
    if token is None and not _loopback(host):
        raise InputError(f"--host {host} is reachable from other machines: give --token (or CAPA_SERVE_TOKEN)")
    import uvicorn

    from capa.serve.app import Service, create_app

    service = Service(state(ctx).kb(), perception)
    app = create_app(service, token)
    err.print(f"capa serve: http://{host}:{port} (API docs at /docs){'; token required' if token else ''}",
              highlight=False)
    uvicorn.run(app, host=host, port=port, log_level="warning")

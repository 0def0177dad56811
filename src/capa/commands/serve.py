"""`capa serve`: the deployed agent as an HTTP API, for a robot or a ROS bridge."""

from __future__ import annotations

import ipaddress
import socket
from typing import TYPE_CHECKING, Annotated

import typer

from capa.commands import perception as opts
from capa.commands.common import err, state
from capa.core.errors import CapaError, InputError

if TYPE_CHECKING:
    from typing import Any


def _loopback(host: str) -> bool:
    try:
        return all(
            ipaddress.ip_address(info[4][0]).is_loopback
            for info in socket.getaddrinfo(host, None, proto=socket.IPPROTO_TCP)
        )
    except (OSError, ValueError):
        return False


def _check_free(host: str, port: int) -> None:
    """Bind the address once before anything is said: a port in use is one error line, not the
    URL printed and then uvicorn's own message."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as err:
        raise InputError(f"--host {host}: {err.strerror}") from None
    family, kind, _, _, address = infos[0]
    with socket.socket(family, kind) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn binds
        try:
            probe.bind(address)
        except OSError as err:
            raise CapaError(
                f"cannot listen on {host}:{port}: {err.strerror} (another server there? --port picks another)"
            ) from None


Host = Annotated[str, typer.Option(help="Address to listen on. Anything but loopback needs --token.")]
Port = Annotated[int, typer.Option(min=1, max=65535, help="TCP port.")]


def _checked(host: str, port: int, token: str | None) -> None:
    """A token a client can send, one when others can reach the address, and a free port:
    each a one-line error before anything is served."""
    from capa.serve.app import check_token

    if token is not None:
        check_token(token)
    if token is None and not _loopback(host):
        raise InputError(f"--host {host} is reachable from other machines: give --token (or CAPA_SERVE_TOKEN)")
    _check_free(host, port)


def _run(app: Any, host: str, port: int) -> None:
    import uvicorn

    # A dashboard's open event stream would otherwise hold Ctrl-C's graceful shutdown for ever.
    uvicorn.run(app, host=host, port=port, log_level="warning", timeout_graceful_shutdown=3)


def serve(
    ctx: typer.Context,
    host: Host = "127.0.0.1",
    port: Port = 8765,
    token: Annotated[
        str | None,
        typer.Option(
            envvar="CAPA_SERVE_TOKEN", show_envvar=True, help="Bearer token every request must carry (never logged)."
        ),
    ] = None,
    max_body: Annotated[
        float,
        typer.Option(
            "--max-body",
            min=0.01,
            max=1024,
            help="MiB a JSON request may send, refused (413) before it is read: an observation is a few hundred bytes.",
        ),
    ] = 4.0,
    public_docs: Annotated[
        bool,
        typer.Option(
            "--public-docs",
            help="Serve /docs and /openapi.json without the token (with a token they need it, as every route does).",
        ),
    ] = False,
    vision_backend: opts.VisionBackend = None,
    vision_url: opts.VisionUrl = None,
    vision_model: opts.VisionModel = None,
    text_backend: opts.TextBackend = None,
    text_url: opts.TextUrl = None,
    text_model: opts.TextModel = None,
    concurrency: opts.Concurrency = None,
    prompt_file: opts.PromptFile = None,
    seed: opts.Seed = 0,
    detector: opts.Detector = "adaptive",
    threshold: opts.Threshold = None,
    min_scene_len: opts.MinScene = 0.5,
    max_frames: opts.MaxFrames = 16,
    frame_skip: opts.FrameSkip = 1,
    connect_timeout: opts.ConnectTimeout = 5.0,
    read_timeout: opts.ReadTimeout = 300.0,
    retries: opts.Retries = 3,
    vision_max_tokens: opts.VisionTokens = opts.DESCRIPTION_TOKENS,
    text_max_tokens: opts.TextTokens = opts.KEYWORD_TOKENS,
) -> None:
    """Serve the agent over HTTP: POST an observation (keywords or a camera frame), get the
    decision, the best task and the sentence to say; POST feedback later; read the AKB.

    One writer at a time over the same KB `capa adapt` uses (a run named "serve", continued
    after a restart). Interactive API docs at http://HOST:PORT/docs.

    Example: capa serve --port 8765

    Example: curl -s localhost:8765/observations -H 'content-type: application/json' -d '{"keywords": ["cup"]}'
    """
    _checked(host, port, token)
    from capa.serve.app import create_app
    from capa.serve.service import Service

    service = Service(state(ctx).kb(), opts.settings(ctx))
    app = create_app(service, token, json_bytes=int(max_body * 2**20), public_docs=public_docs)
    err.print(
        f"capa serve: http://{host}:{port} (API docs at /docs){'; token required' if token else ''}", highlight=False
    )
    _run(app, host, port)


def dashboard(
    ctx: typer.Context,
    host: Host = "127.0.0.1",
    port: Port = 8765,
    token: Annotated[
        str | None,
        typer.Option(envvar="CAPA_SERVE_TOKEN", show_envvar=True, help="Token the page asks for once (never logged)."),
    ] = None,
) -> None:
    """Open the dashboard on a KB without a robot: its tasks and what `capa serve` decided on
    it, at http://HOST:PORT/. It only reads: observations and feedback go to `capa serve`, and
    the KB needs no policy.

    Example: capa --db robot.db dashboard --port 8770
    """
    _checked(host, port, token)
    from capa.serve.app import create_app
    from capa.serve.service import Service

    app = create_app(Service(state(ctx).kb(), read_only=True), token)
    err.print(f"capa dashboard: http://{host}:{port}/{' (token required)' if token else ''}", highlight=False)
    _run(app, host, port)

"""`capa serve`: the deployed agent over HTTP, for a robot or a ROS bridge (FastAPI).

One `Adapter` (the same one `capa adapt` runs) answers every request, in a run named
"serve" that a restarted server continues. Requests that write go one at a time through a
lock, and each commits whole, so concurrent requests never lose an update; observations
that arrive while one is being written share the next transaction (`serve.group`), each
answered with its own result once that transaction has committed. Errors are JSON
with one `error` line and a 4xx status; nothing unexpected leaves as a traceback.

    POST /observations                   keywords (JSON) or an image (multipart) -> the decision
    POST /observations/{seq}/feedback    {"task": "drinking"}: the online update adapt makes
    GET  /tasks, /tasks/{name}           the AKB
    GET  /detections?since=SEQ           what the server decided, oldest first
    GET  /health                         liveness, KB revision and task count
    GET  /docs, /openapi.json            OpenAPI (behind the token when there is one, unless public_docs)

A request body is bounded before it is read (`serve.limits`): `json_bytes` for JSON, an
image upload MAX_IMAGE_BYTES plus its form; every status a route can answer is documented.
"""

from __future__ import annotations

import hmac
import logging
from collections.abc import Callable
from typing import Annotated

from fastapi import Cookie, Depends, FastAPI, Form, Header, HTTPException, Query, Request, UploadFile
from fastapi import Path as PathParam
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse, JSONResponse, RedirectResponse, StreamingResponse
from pydantic import BaseModel, Field, ValidationError, field_validator
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException

from capa import __version__
from capa.core.errors import CapaError, InputError
from capa.kb.incoming import Observation, one_line
from capa.kb.names import MAX_NAME_CHARS, problem
from capa.serve.limits import MIB, BodyLimit
from capa.serve.models import Decision, Detection, Error, FeedbackResult, Health, TaskDetail, TaskSummary
from capa.serve.service import MAX_IMAGE_BYTES, Service

log = logging.getLogger(__name__)
JSON_BYTES = 4 * MIB  # a JSON body's default bound: 1 000 phrases of 200 characters are under 1 MiB


def _answers(*codes: int) -> dict:
    """OpenAPI's responses for the error statuses a route can give."""
    said = {
        400: "the body is not JSON, or not a well-formed form",
        401: "no valid token",
        404: "no such observation or task",
        409: "the KB refused the write",
        413: "the request body is over the bound",
        422: "the request is not valid",
        500: "an unexpected error",
    }
    return {code: {"model": Error, "description": said[code]} for code in codes}


class Feedback(BaseModel):
    task: str = Field(min_length=1, max_length=MAX_NAME_CHARS, description="The task the observation really was.")

    @field_validator("task")
    @classmethod
    def _a_name(cls, task: str) -> str:
        wrong = problem(task)
        if wrong is not None:
            raise ValueError(f"a task name {wrong}")
        return task


MIN_TOKEN_CHARS = 16


def check_token(token: str) -> str:
    """A bearer token a client can send: at least MIN_TOKEN_CHARS visible characters, no spaces
    (a header's value is trimmed, so a token of spaces could never be given back)."""
    if len(token) < MIN_TOKEN_CHARS or not token.isprintable() or any(ch.isspace() for ch in token):
        raise InputError(f"--token must be at least {MIN_TOKEN_CHARS} characters, none of them white space or controls")
    return token


def create_app(
    service: Service, token: str | None = None, *, json_bytes: int = JSON_BYTES, public_docs: bool = False
) -> FastAPI:
    hidden = token is not None and not public_docs  # the API's map is behind the token too
    app = FastAPI(
        title="capa",
        version=__version__,
        description="Notice when the world has changed, and adapt: the deployed agent.",
        docs_url=None if hidden else "/docs",
        redoc_url=None,
        openapi_url=None if hidden else "/openapi.json",
    )
    app.add_middleware(BodyLimit, json_bytes=json_bytes, upload_bytes=MAX_IMAGE_BYTES + MIB)

    if token is not None:
        check_token(token)

    def token_given(authorization: str | None, cookie: str | None) -> bool:
        assert token is not None
        scheme, _, given = (authorization or "").strip().partition(" ")
        # The scheme is case-insensitive (RFC 7235, 2.1): "bearer" and "BEARER" are "Bearer".
        if scheme.lower() == "bearer" and hmac.compare_digest(given.strip().encode(), token.encode()):
            return True
        # The dashboard's pages and its event stream (a browser's EventSource sends no header).
        return cookie is not None and hmac.compare_digest(cookie.encode(), token.encode())

    def authorised(
        authorization: Annotated[str | None, Header()] = None, capa_token: Annotated[str | None, Cookie()] = None
    ) -> None:
        if token is not None and not token_given(authorization, capa_token):
            raise HTTPException(401, "a valid token is needed: Authorization: Bearer <token>")

    guard = [Depends(authorised)]
    common = _answers(401, 413, 422, 500) if token is not None else _answers(413, 422, 500)

    if hidden:

        @app.get("/openapi.json", dependencies=guard, include_in_schema=False)
        def openapi() -> dict:
            return app.openapi()

        @app.get("/docs", dependencies=guard, include_in_schema=False)
        def docs() -> HTMLResponse:
            return get_swagger_ui_html(openapi_url="/openapi.json", title="capa")

    _add_error_handlers(app)

    _add_agent_routes(app, service, guard, common)
    from capa.serve.experiments import add_routes

    add_routes(app, service.kb, guard, common, _answers(404))

    _add_pages(app, token, token_given)

    return app


def _add_error_handlers(app: FastAPI) -> None:
    """One error envelope: every error is {"error": one line}, nothing leaves as a traceback."""

    @app.exception_handler(CapaError)
    async def capa_error(request: Request, exc: CapaError) -> JSONResponse:
        return JSONResponse({"error": str(exc)}, status_code=422 if isinstance(exc, InputError) else 409)

    @app.exception_handler(StarletteHTTPException)  # FastAPI's and the router's own (404, 405, a bad form: 400)
    async def http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        message = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
        if exc.status_code == 404 and message == "Not Found":
            message = f"no route {request.url.path[:200]!r}; GET /docs lists them"
        elif exc.status_code == 405:
            message = f"{request.method} is not allowed on {request.url.path[:200]!r}"
        return JSONResponse({"error": message}, status_code=exc.status_code, headers=exc.headers)

    @app.exception_handler(RequestValidationError)
    async def bad_request(request: Request, exc: RequestValidationError) -> JSONResponse:
        return JSONResponse({"error": one_line(list(exc.errors()))}, status_code=422)

    @app.exception_handler(Exception)
    async def unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unexpected error on %s", request.url.path)
        return JSONResponse({"error": f"internal error ({type(exc).__name__}); the KB is unchanged"}, status_code=500)


OBSERVATION_BODY = {  # POST /observations' two bodies, for the OpenAPI document
    "requestBody": {
        "required": True,
        "content": {
            "application/json": {"schema": Observation.model_json_schema()},
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["image"],
                    "properties": {
                        "image": {
                            "type": "string",
                            "format": "binary",
                            "description": "A camera frame (any image OpenCV reads).",
                        },
                        "clip": {
                            "type": "string",
                            "description": "Frames sharing a clip are also decided together.",
                        },
                    },
                }
            },
        },
    }
}


def _add_agent_routes(app: FastAPI, service: Service, guard: list, common: dict) -> None:
    """The agent's API: observations and feedback in, the AKB, the detections and their events out."""

    @app.get("/health", response_model=Health, response_model_exclude_unset=True, responses=_answers(500))
    def health() -> dict:
        return service.session.health()

    @app.post(
        "/observations",
        dependencies=guard,
        openapi_extra=OBSERVATION_BODY,
        response_model=Decision,
        response_model_exclude_unset=True,
        responses={**common, **_answers(400, 409)},
        summary="Decide on one observation: keywords, or an image through perception",
    )
    async def observations(request: Request) -> dict:
        kind = request.headers.get("content-type", "")
        if kind.startswith("multipart/"):
            form = await request.form()
            upload = form.get("image")
            if not isinstance(upload, UploadFile) and not hasattr(upload, "read"):
                raise InputError("a multipart upload needs an 'image' file field")
            data = await upload.read(MAX_IMAGE_BYTES + 1)  # type: ignore[union-attr]
            if len(data) > MAX_IMAGE_BYTES:
                raise InputError(f"the image is larger than {MAX_IMAGE_BYTES // 2**20} MiB")
            clip = form.get("clip")
            return await run_in_threadpool(
                service.observe_image,
                data,
                getattr(upload, "filename", "") or "",
                str(clip) if isinstance(clip, str) else None,
            )
        try:
            body = Observation.model_validate_json(await request.body())
            words = body.observed()
        except ValidationError as err:
            raise InputError(one_line(err)) from None
        except ValueError as err:
            raise InputError(str(err)) from None
        return await service.observe_async(words, body.clip, "serve")

    @app.post(
        "/observations/{seq}/feedback",
        dependencies=guard,
        response_model=FeedbackResult,
        responses={**common, **_answers(400, 404, 409)},
    )
    def feedback(seq: Annotated[int, PathParam(ge=0, le=2**53)], body: Feedback) -> dict:
        done = service.feedback(seq, body.task)
        if done is None:
            raise HTTPException(404, f"no observation {seq} from this server (GET /detections lists them)")
        return done

    @app.get("/tasks", dependencies=guard, response_model=list[TaskSummary], responses=common)
    def tasks() -> list[dict]:
        return service.session.tasks()

    @app.get("/tasks/{name}", dependencies=guard, response_model=TaskDetail, responses={**common, **_answers(404)})
    def task(
        name: Annotated[str, PathParam(max_length=MAX_NAME_CHARS)], top: Annotated[int, Query(ge=1, le=10_000)] = 20
    ) -> dict:
        found = service.session.task(name, top)
        if found is None:
            raise HTTPException(404, f"no task named {name!r}")
        return found

    @app.get("/detections", dependencies=guard, response_model=list[Detection], responses=common)
    def detections(
        since: Annotated[int, Query(ge=-1, le=2**53)] = -1, limit: Annotated[int, Query(ge=1, le=10_000)] = 1000
    ) -> list[dict]:
        return service.session.detections(since, limit)

    @app.get(
        "/events",
        dependencies=guard,
        responses=common,
        response_class=StreamingResponse,
        summary="Server-sent events: each detection once committed, each feedback",
    )
    async def events(
        request: Request,
        since: Annotated[int | None, Query(ge=-1, le=2**53)] = None,
        last_event_id: Annotated[str | None, Header()] = None,
    ) -> StreamingResponse:
        if since is None and last_event_id is not None and last_event_id.strip().lstrip("-").isdigit():
            since = int(last_event_id)  # a reconnecting EventSource: what it missed
        start = since if since is not None else await run_in_threadpool(service.session.position) - RECENT - 1

        def missed() -> list[dict]:
            return service.session.detections(start, 10_000)

        poll = (lambda last: service.session.detections(last, 1000)) if service.read_only else None
        return StreamingResponse(
            service.events.stream(missed, request.is_disconnected, poll, after=start),
            media_type="text/event-stream",
            headers={"Cache-Control": "no-store"},
        )


def _add_pages(app: FastAPI, token: str | None, token_given: Callable[[str | None, str | None], bool]) -> None:
    """The dashboard page, and the login form that sets its cookie when there is a token."""

    @app.get("/", include_in_schema=False)
    def dashboard(
        authorization: Annotated[str | None, Header()] = None, capa_token: Annotated[str | None, Cookie()] = None
    ) -> HTMLResponse:
        if token is not None and not token_given(authorization, capa_token):
            return HTMLResponse(LOGIN_PAGE, status_code=401)
        return HTMLResponse(dashboard_page(), headers={"Cache-Control": "no-store"})

    @app.post("/login", include_in_schema=False)
    def login(given: Annotated[str, Form(alias="token", max_length=1000)]) -> HTMLResponse:
        if token is None or not hmac.compare_digest(given.encode(), token.encode()):
            return HTMLResponse(
                LOGIN_PAGE.replace("<!--wrong-->", "<p>That token is not this server's.</p>"), status_code=401
            )
        done = RedirectResponse("/", status_code=303)
        done.set_cookie("capa_token", token, httponly=True, samesite="strict", path="/")
        return done  # type: ignore[return-value]


RECENT = 500  # detections a new follower of /events is sent first


def dashboard_page() -> str:
    from importlib.resources import files

    return (files("capa.serve") / "dashboard.html").read_text(encoding="utf-8")


LOGIN_PAGE = """<!doctype html><html lang="en"><head><meta charset="utf-8"><title>capa: token</title></head>
<body style="font: 14px system-ui, sans-serif; margin: 40px"><h1>capa</h1><!--wrong-->
<form method="post" action="/login"><label>This server's token <input name="token" type="password" autofocus></label>
<button>Open the dashboard</button></form></body></html>"""

"""A model server that restarts while capa works (issue 28, part 3): refused connections and
503 "Loading model" after it has answered once are retried for the restart budget, past the
attempts; a Retry-After is waited for; a server that never answered still fails fast."""

from __future__ import annotations

import asyncio
import socket
import threading
import time

import pytest
from pytest_httpserver import HTTPServer
from werkzeug import Response

from capa.perception.backends.base import BackendError
from capa.perception.backends.http import HttpOptions, JsonClient, Unavailable

QUICK = HttpOptions(
    connect_timeout=0.5, read_timeout=2.0, attempts=2, backoff=0.05, backoff_max=0.2, restart_budget=6.0
)


def _ask(client: JsonClient, times: int = 1) -> list[dict]:
    async def go():
        try:
            return [await client.request("GET", "/ping") for _ in range(times)]
        finally:
            await client.aclose()

    return asyncio.run(go())


def test_503_loading_after_an_answer_is_bridged_past_the_attempts(httpserver):
    began = time.monotonic()
    served = []

    def handler(request):
        served.append(time.monotonic() - began)
        if len(served) == 1 or time.monotonic() - began > 1.2:
            return Response('{"ok": true}', content_type="application/json")
        return Response('{"error": {"message": "Loading model"}}', status=503, content_type="application/json")

    httpserver.expect_request("/ping").respond_with_handler(handler)
    assert _ask(JsonClient(httpserver.url_for(""), QUICK), times=2) == [{"ok": True}, {"ok": True}]
    assert len(served) > 1 + QUICK.attempts  # more tries than the attempts: the restart was waited out


def test_a_server_that_never_answered_fails_after_the_attempts(httpserver):
    httpserver.expect_request("/ping").respond_with_json({"error": "Loading model"}, status=503)
    with pytest.raises(BackendError, match="503"):
        _ask(JsonClient(httpserver.url_for(""), QUICK))
    assert len(httpserver.log) == QUICK.attempts  # a wrong URL or a dead server is said at once


def test_a_restart_longer_than_the_budget_is_given_up(httpserver):
    options = HttpOptions(
        connect_timeout=0.5, read_timeout=2.0, attempts=2, backoff=0.05, backoff_max=0.1, restart_budget=0.5
    )
    calls = []

    def handler(request):
        calls.append(1)
        if len(calls) == 1:
            return Response('{"ok": true}', content_type="application/json")
        return Response("loading", status=503)

    httpserver.expect_request("/ping").respond_with_handler(handler)
    began = time.monotonic()
    with pytest.raises(BackendError, match="503"):
        _ask(JsonClient(httpserver.url_for(""), options), times=2)
    assert time.monotonic() - began < 3


def test_retry_after_is_waited_for(httpserver):
    httpserver.expect_ordered_request("/ping").respond_with_data("busy", status=429, headers={"Retry-After": "1"})
    httpserver.expect_ordered_request("/ping").respond_with_json({"ok": True})
    began = time.monotonic()
    assert _ask(JsonClient(httpserver.url_for(""), QUICK)) == [{"ok": True}]
    assert time.monotonic() - began >= 1.0


def test_connections_refused_while_a_server_restarts_are_bridged():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = HTTPServer(host="127.0.0.1", port=port)
    server.expect_request("/ping").respond_with_json({"ok": True})
    server.start()
    client = JsonClient(f"http://127.0.0.1:{port}", QUICK)

    async def go():
        try:
            first = await client.request("GET", "/ping")
            server.stop()  # the model server goes down ...

            def come_back():
                time.sleep(1.0)
                server.start()  # ... and is up again a second later

            threading.Thread(target=come_back, daemon=True).start()
            return first, await client.request("GET", "/ping")
        finally:
            await client.aclose()

    try:
        assert asyncio.run(go()) == ({"ok": True}, {"ok": True})
    finally:
        if server.is_running():
            server.stop()


def test_a_dead_url_is_still_unavailable_at_once():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    began = time.monotonic()
    with pytest.raises(Unavailable, match="after 2 attempts"):
        _ask(JsonClient(f"http://127.0.0.1:{port}", QUICK))
    assert time.monotonic() - began < 2


def _config(**given):
    from capa.commands.perception import config

    values = dict(
        vision_backend=None,
        vision_url=None,
        vision_model=None,
        text_backend=None,
        text_url=None,
        text_model=None,
        concurrency=None,
        prompt_file=None,
        seed=0,
        detector="adaptive",
        threshold=None,
        min_scene_len=0.5,
        max_frames=16,
        frame_skip=1,
        connect_timeout=1.0,
        read_timeout=5.0,
        retries=1,
        vision_max_tokens=320,
        text_max_tokens=200,
    )
    return config(**{**values, **given})


def test_the_one_model_a_server_serves_is_used_when_none_was_named_and_said_once(httpserver):
    httpserver.expect_request("/v1/models").respond_with_json({"object": "list", "data": [{"id": "gemma"}]})
    url = httpserver.url_for("")
    both = _config(vision_backend="openai", vision_url=url, text_backend="openai", text_url=url)
    assert (both.vision.model, both.text.model) == ("gemma", "gemma")
    assert len(both.notes) == 2 and "serves one model, gemma: using it" in both.notes[0]
    assert len(httpserver.log) == 1  # one server for both stages is asked once
    named = _config(text_backend="openai", text_url=url, text_model="deepseek")  # a model named is kept ...
    assert named.text.model == "deepseek" and named.notes == ()  # ... and the stage check lists what is served


def test_a_server_serving_several_models_or_none_leaves_the_default(httpserver):
    httpserver.expect_request("/api/tags").respond_with_json({"models": [{"name": "a:1"}, {"name": "b:2"}]})
    several = _config(text_backend="ollama", text_url=httpserver.url_for(""))
    assert several.text.model == "deepseek-r1:7b" and several.notes == ()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    down = _config(text_backend="openai", text_url=f"http://127.0.0.1:{port}")
    assert down.text.model == "deepseek-ai/DeepSeek-R1-Distill-Qwen-7B" and down.notes == ()

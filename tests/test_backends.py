"""Wire formats and faults, against a real HTTP server on 127.0.0.1 (pytest-httpserver)."""

import asyncio
import base64
import json
import socket

import pytest
from werkzeug import Response

from capa.perception import backends
from capa.perception.backends.base import (
    CUT_OFF,
    KEYWORD_TOKENS,
    KEYWORDS_GRAMMAR,
    KEYWORDS_SCHEMA,
    BackendError,
    InvalidOutput,
    Prompts,
    TokenBudget,
    Truncated,
    parse_keywords,
    strip_reasoning,
)
from capa.perception.backends.http import HttpOptions, Unavailable
from capa.perception.backends.ollama import Ollama
from capa.perception.backends.openai import OpenAICompatible, api_base
from capa.perception.frames import Keyframe, KeyframeOptions
from capa.perception.pipeline import Perception, PerceptionConfig

FAST = HttpOptions(connect_timeout=1.0, read_timeout=2.0, attempts=3, backoff=0.01, backoff_max=0.02)
FRAME = Keyframe(
    source=__import__("pathlib").Path("frame.jpg"),
    index=0,
    time=None,
    jpeg=b"\xff\xd8jpeg-bytes\xff\xd9",
    width=4,
    height=3,
)
B64 = base64.b64encode(FRAME.jpeg).decode()


def run(coro):
    return asyncio.run(coro)


def ollama_reply(content):
    return {
        "model": "llava:7b",
        "created_at": "2026-12-12T07:00:00Z",
        "message": {"role": "assistant", "content": content},
        "done": True,
        "done_reason": "stop",
    }


def openai_reply(content):
    return {
        "id": "chatcmpl-1",
        "object": "chat.completion",
        "model": "m",
        "choices": [{"index": 0, "message": {"role": "assistant", "content": content}, "finish_reason": "stop"}],
    }


# --- Ollama -------------------------------------------------------------------------------


def test_ollama_describe_sends_raw_base64_images_and_options(httpserver):
    expected = {
        "model": "llava:7b",
        "messages": [{"role": "user", "content": "Describe.", "images": [B64]}],
        "stream": False,
        "options": {"temperature": 0, "seed": 7, "num_predict": TokenBudget().description},
        "keep_alive": "10m",
    }
    httpserver.expect_request("/api/chat", method="POST", json=expected).respond_with_json(
        ollama_reply("A person drinks coffee.")
    )
    model = Ollama(httpserver.url_for(""), "llava:7b", seed=7, http=FAST)
    assert run(model.describe(FRAME, "Describe.")) == "A person drinks coffee."
    sent = json.loads(httpserver.log[0][0].get_data())
    assert not sent["messages"][0]["images"][0].startswith("data:")


def test_ollama_keywords_sends_the_json_schema_as_format(httpserver):
    expected = {
        "model": "deepseek-r1:7b",
        "messages": [{"role": "user", "content": "Extract: a cup"}],
        "stream": False,
        "options": {"temperature": 0, "seed": 0, "num_predict": KEYWORD_TOKENS},
        "keep_alive": "10m",
        "format": KEYWORDS_SCHEMA,
    }
    httpserver.expect_request("/api/chat", method="POST", json=expected).respond_with_json(
        ollama_reply('{"keywords": ["cup"]}')
    )
    model = Ollama(httpserver.url_for(""), "deepseek-r1:7b", http=FAST)
    assert parse_keywords(run(model.keywords("a cup", "Extract: a cup"))) == ["cup"]


def test_ollama_show_checks_the_vision_capability(httpserver):
    httpserver.expect_request("/api/show", method="POST", json={"model": "qwen3:4b"}).respond_with_json(
        {"capabilities": ["completion", "tools"]}
    )
    with pytest.raises(BackendError, match="cannot see images"):
        run(Ollama(httpserver.url_for(""), "qwen3:4b", http=FAST).check(need_vision=True))


def test_ollama_404_says_how_to_pull_and_is_not_retried(httpserver):
    httpserver.expect_request("/api/chat").respond_with_json({"error": "model 'llava:7b' not found"}, status=404)
    model = Ollama(httpserver.url_for("").rstrip("/"), "llava:7b", http=FAST)
    with pytest.raises(BackendError) as caught:
        run(model.describe(FRAME, "x"))
    assert (
        str(caught.value)
        == f"model 'llava:7b' not found at {httpserver.url_for('').rstrip('/')} - run `ollama pull llava:7b`"
    )
    assert len(httpserver.log) == 1


def test_503_then_200_is_retried(httpserver):
    httpserver.expect_ordered_request("/api/chat").respond_with_json({"error": "server busy"}, status=503)
    httpserver.expect_ordered_request("/api/chat").respond_with_json(ollama_reply("ok"))
    assert run(Ollama(httpserver.url_for(""), "llava:7b", http=FAST).describe(FRAME, "x")) == "ok"
    assert len(httpserver.log) == 2


@pytest.mark.parametrize("status", [408, 429, 500, 502])
def test_retryable_statuses(httpserver, status):
    httpserver.expect_ordered_request("/api/chat").respond_with_data("nope", status=status)
    httpserver.expect_ordered_request("/api/chat").respond_with_json(ollama_reply("ok"))
    assert run(Ollama(httpserver.url_for(""), "m", http=FAST).describe(FRAME, "x")) == "ok"


def test_400_is_not_retried_and_the_servers_words_are_kept(httpserver):
    httpserver.expect_request("/api/chat").respond_with_json({"error": "invalid image"}, status=400)
    with pytest.raises(BackendError, match="400: invalid image"):
        run(Ollama(httpserver.url_for(""), "m", http=FAST).describe(FRAME, "x"))
    assert len(httpserver.log) == 1


def test_a_503_that_never_ends_fails_after_the_attempts(httpserver):
    httpserver.expect_request("/api/chat").respond_with_json({"error": "server busy"}, status=503)
    with pytest.raises(BackendError, match="503: server busy"):
        run(Ollama(httpserver.url_for(""), "m", http=FAST).describe(FRAME, "x"))
    assert len(httpserver.log) == FAST.attempts


def test_a_timeout_is_retried_then_reported(httpserver):
    import time

    arrived = []

    def slow(request):
        arrived.append(time.monotonic())
        time.sleep(0.5)
        return Response(json.dumps(ollama_reply("late")), content_type="application/json")

    httpserver.expect_request("/api/chat").respond_with_handler(slow)
    options = HttpOptions(connect_timeout=1, read_timeout=0.1, attempts=2, backoff=0.01, backoff_max=0.01)
    with pytest.raises(Unavailable, match="timed out after 2 attempts"):
        run(Ollama(httpserver.url_for(""), "m", http=options).describe(FRAME, "x"))
    deadline = time.monotonic() + 10  # the one-thread server reaches the retry after the first answer
    while len(arrived) < 2 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert len(arrived) == 2


def test_connection_refused_is_unavailable():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # nothing listens here once closed
    with pytest.raises(Unavailable, match="cannot connect to http://127.0.0.1:.* after 3 attempts"):
        run(Ollama(f"http://127.0.0.1:{port}", "m", http=FAST).describe(FRAME, "x"))


def test_garbage_json_is_a_clear_error(httpserver):
    httpserver.expect_request("/api/chat").respond_with_data("<html>proxy error</html>", content_type="text/html")
    with pytest.raises(BackendError, match="not JSON"):
        run(Ollama(httpserver.url_for(""), "m", http=FAST).describe(FRAME, "x"))


# --- OpenAI-compatible ----------------------------------------------------------------------


def test_openai_describe_sends_a_data_url_and_the_bearer_key(httpserver, monkeypatch):
    expected = {
        "model": "llava",
        "messages": [
            {
                "role": "user",
                "content": [
                    {"type": "text", "text": "Describe."},
                    {"type": "image_url", "image_url": {"url": "data:image/jpeg;base64," + B64}},
                ],
            }
        ],
        "temperature": 0,
        "seed": 0,
        "max_tokens": TokenBudget().description,
    }
    httpserver.expect_request(
        "/v1/chat/completions", method="POST", json=expected, headers={"Authorization": "Bearer sk-secret"}
    ).respond_with_json(openai_reply("A cup."))
    model = OpenAICompatible(httpserver.url_for(""), "llava", api_key="sk-secret", http=FAST)
    assert run(model.describe(FRAME, "Describe.")) == "A cup."


def test_openai_keywords_use_a_strict_json_schema(httpserver):
    expected = {
        "model": "r1",
        "messages": [{"role": "user", "content": "Extract"}],
        "temperature": 0,
        "seed": 0,
        "max_tokens": KEYWORD_TOKENS,
        "response_format": {
            "type": "json_schema",
            "json_schema": {"name": "keywords", "strict": True, "schema": KEYWORDS_SCHEMA},
        },
    }
    httpserver.expect_request("/v1/chat/completions", json=expected).respond_with_json(
        openai_reply('<think>a cup is shown</think>{"keywords": ["cup", "coffee"]}')
    )
    raw = run(OpenAICompatible(httpserver.url_for("/v1"), "r1", http=FAST).keywords("d", "Extract"))
    assert parse_keywords(raw) == ["cup", "coffee"]


def test_openai_auth_failure_never_shows_the_key(httpserver):
    httpserver.expect_request("/v1/chat/completions").respond_with_json(
        {"error": {"message": "Incorrect API key provided: sk-secret", "type": "invalid_request_error"}}, status=401
    )
    with pytest.raises(BackendError) as caught:
        run(OpenAICompatible(httpserver.url_for(""), "m", api_key="sk-secret", http=FAST).describe(FRAME, "x"))
    assert "sk-secret" not in str(caught.value) and "CAPA_API_KEY" in str(caught.value)


def test_openai_model_list_check(httpserver):
    httpserver.expect_request("/v1/models").respond_with_json({"object": "list", "data": [{"id": "other"}]})
    with pytest.raises(BackendError, match="not served .* it serves: other"):
        run(OpenAICompatible(httpserver.url_for(""), "llava", http=FAST).check())


@pytest.mark.parametrize(
    "models, sees",
    [
        ({"data": [{"id": "gemma", "architecture": {"input_modalities": ["text"]}}]}, False),
        ({"data": [{"id": "gemma", "architecture": {"input_modalities": ["text", "image"]}}]}, True),
        ({"models": [{"name": "gemma", "capabilities": ["completion"]}], "data": [{"id": "gemma"}]}, False),
        (
            {"models": [{"name": "gemma", "capabilities": ["completion", "multimodal"]}], "data": [{"id": "gemma"}]},
            True,
        ),
        ({"data": [{"id": "gemma"}]}, True),  # the server does not say: the first request will tell
    ],
)
def test_a_vision_stage_on_a_model_without_image_input_is_refused_before_any_work(httpserver, models, sees):
    httpserver.expect_request("/v1/models").respond_with_json({"object": "list", **models})
    backend = OpenAICompatible(httpserver.url_for(""), "gemma", http=FAST)
    if sees:
        run(backend.check(need_vision=True))
    else:
        with pytest.raises(BackendError, match="takes no images .* --mmproj"):
            run(backend.check(need_vision=True))
    run(OpenAICompatible(httpserver.url_for(""), "gemma", http=FAST).check())  # the text stage needs none


def test_api_base_accepts_both_forms():
    assert api_base("http://h:8000") == api_base("http://h:8000/v1/") == "http://h:8000/v1"


# --- Output parsing and the keyword retry -------------------------------------------------------


def test_strip_reasoning():
    assert strip_reasoning('<think>hmm\nyes</think>\n["cup"]') == '["cup"]'
    assert strip_reasoning('only the end of it</think>{"keywords": []}') == '{"keywords": []}'
    assert strip_reasoning('```json\n{"keywords": ["a"]}\n```') == '{"keywords": ["a"]}'


def test_parse_keywords_accepts_a_list_or_an_object_and_rejects_the_rest():
    assert parse_keywords('["cup", " tea "]') == ["cup", "tea"]
    assert parse_keywords('{"keywords": ["cup"]}') == ["cup"]
    assert parse_keywords('{"keywords": ["keyword", "cup", "Keywords"]}') == ["cup"]  # the field name is no data
    for bad in ("cup, tea", '{"words": ["cup"]}', "[1, 2]", "[]", "</think>", '{"keywords": ["keyword"]}'):
        with pytest.raises(InvalidOutput):
            parse_keywords(bad)


def config_for(url, backend="ollama"):
    return PerceptionConfig(
        vision=backends.StageConfig("vision", "stub", None, "stub-vision-1", False),
        text=backends.StageConfig("text", backend, url, "deepseek-r1:7b", False),
        prompts=Prompts.load(),
        keyframes=KeyframeOptions(),
        http=FAST,
    )


def test_invalid_keyword_json_is_retried_once(httpserver):
    httpserver.expect_ordered_request("/api/chat").respond_with_json(ollama_reply("<think>...</think>cup, coffee"))
    httpserver.expect_ordered_request("/api/chat").respond_with_json(ollama_reply('{"keywords": ["cup"]}'))
    result = asyncio.run(_perceive(httpserver.url_for(""), Keyframe(**{**FRAME.__dict__, "jpeg": _tiny_jpeg()})))
    assert result.keywords == ["cup"]
    assert len(httpserver.log) == 2


def test_invalid_keyword_json_twice_fails_that_frame(httpserver):
    httpserver.expect_request("/api/chat").respond_with_json(ollama_reply("I think it is a cup."))
    with pytest.raises(BackendError, match="no usable keyword JSON in two tries"):
        asyncio.run(_perceive(httpserver.url_for(""), Keyframe(**{**FRAME.__dict__, "jpeg": _tiny_jpeg()})))
    assert len(httpserver.log) == 2


def test_an_answer_of_the_prompts_own_words_is_retried(httpserver):
    """A small model with nothing to say repeats the instruction ("posture", "body", "words"):
    that is no answer, unless the description itself says those words."""
    httpserver.expect_ordered_request("/api/chat").respond_with_json(
        ollama_reply('{"keywords": ["posture", "body parts"]}')
    )
    httpserver.expect_ordered_request("/api/chat").respond_with_json(ollama_reply('{"keywords": ["cup", "posture"]}'))
    result = asyncio.run(_perceive(httpserver.url_for(""), Keyframe(**{**FRAME.__dict__, "jpeg": _tiny_jpeg()})))
    assert result.keywords == ["cup", "posture"] and len(httpserver.log) == 2  # the first answer retried
    assert parse_keywords('["person", "walk"]', frozenset({"walk", "posture"})) == ["person", "walk"]


def test_the_keyword_prompt_carries_the_description(httpserver):
    httpserver.expect_request("/api/chat").respond_with_json(ollama_reply('["x"]'))
    asyncio.run(_perceive(httpserver.url_for(""), Keyframe(**{**FRAME.__dict__, "jpeg": _tiny_jpeg()})))
    sent = json.loads(httpserver.log[0][0].get_data())["messages"][0]["content"]
    assert "Description:\nA bright" in sent and "{description}" not in sent


async def _perceive(url, frame, backend="ollama"):
    p = Perception(config_for(url, backend))
    try:
        return await p.perceive(frame)
    finally:
        await p.aclose()


def _tiny_jpeg() -> bytes:
    import cv2
    import numpy as np

    ok, buf = cv2.imencode(".jpg", np.full((8, 8, 3), 230, np.uint8))
    return buf.tobytes()


# --- Bounded output, cut-off answers, nudged retries (issue 16) ---------------------------------


def test_the_keyword_schema_bounds_the_answer():
    words = KEYWORDS_SCHEMA["properties"]["keywords"]
    assert words["maxItems"] == 15 and words["items"]["maxLength"] == 40 and words["minItems"] == 1
    assert words["uniqueItems"] is True  # a model repeating itself fills no slots
    assert 150 < KEYWORD_TOKENS < 512  # sized to the schema, not a fixed 512


def test_a_cut_off_keyword_answer_is_retried_nudged_with_twice_the_budget(httpserver):
    cut = {
        "choices": [
            {
                "index": 0,
                "message": {"role": "assistant", "content": '{"keywords": ["cup", "cup", "cu'},
                "finish_reason": "length",
            }
        ]
    }
    httpserver.expect_ordered_request("/v1/chat/completions").respond_with_json(cut)
    httpserver.expect_ordered_request("/v1/chat/completions").respond_with_json(openai_reply('{"keywords": ["cup"]}'))
    result = asyncio.run(
        _perceive(httpserver.url_for(""), Keyframe(**{**FRAME.__dict__, "jpeg": _tiny_jpeg()}), backend="openai")
    )
    assert result.keywords == ["cup"]
    first, second = (json.loads(req.get_data()) for req, _ in httpserver.log)
    assert first["max_tokens"] == KEYWORD_TOKENS and second["max_tokens"] == 2 * KEYWORD_TOKENS
    assert (first["seed"], first["temperature"]) != (second["seed"], second["temperature"])  # not the same request


def test_a_cut_off_answer_is_its_own_error(httpserver):
    cut = {"choices": [{"message": {"content": '{"keywords": ["a'}, "finish_reason": "length"}]}
    httpserver.expect_request("/v1/chat/completions").respond_with_json(cut)
    with pytest.raises(Truncated, match="cut off at"):
        run(OpenAICompatible(httpserver.url_for(""), "m", http=FAST).keywords("d", "p"))


def test_a_cut_off_description_is_marked(httpserver):
    cut = {"choices": [{"message": {"content": "A person holds a"}, "finish_reason": "length"}]}
    httpserver.expect_request("/v1/chat/completions").respond_with_json(cut)
    text = run(OpenAICompatible(httpserver.url_for(""), "m", http=FAST).describe(FRAME, "p"))
    assert text == "A person holds a" + CUT_OFF
    httpserver.clear()
    httpserver.expect_request("/api/chat").respond_with_json(
        {**ollama_reply("A person holds a"), "done_reason": "length"}
    )
    assert run(Ollama(httpserver.url_for(""), "m", http=FAST).describe(FRAME, "p")).endswith(CUT_OFF)


def test_the_auth_error_says_whether_a_key_was_sent(httpserver):
    httpserver.expect_request("/v1/chat/completions").respond_with_json({"error": {"message": "no"}}, status=401)
    with pytest.raises(BackendError, match="none was sent: set CAPA_API_KEY"):
        run(OpenAICompatible(httpserver.url_for(""), "m", http=FAST).describe(FRAME, "x"))
    with pytest.raises(BackendError, match="refused the key in CAPA_API_KEY"):
        run(OpenAICompatible(httpserver.url_for(""), "m", api_key="sk-x", http=FAST).describe(FRAME, "x"))


def test_llama_cpp_slots_set_the_concurrency(httpserver):
    httpserver.expect_request("/v1/models").respond_with_json({"data": [{"id": "m"}]})
    httpserver.expect_request("/props").respond_with_json({"total_slots": 1, "default_generation_settings": {}})
    model = OpenAICompatible(httpserver.url_for(""), "m", http=FAST)
    run(model.check())
    assert model.slots == 1
    config = config_for(httpserver.url_for(""), backend="openai")
    assert config.slots(config.text, model.slots) == 1 and config.slots(config.text, None) == 4


def test_a_llama_cpp_server_gets_a_grammar_without_free_white_space(httpserver):
    """llama.cpp's grammar for a JSON schema lets a model loop on spaces and new lines; capa
    sends its own, which allows none between tokens. Other servers get the schema."""
    httpserver.expect_request("/v1/models").respond_with_json({"data": [{"id": "m"}]})
    httpserver.expect_request("/props").respond_with_json({"total_slots": 1})
    httpserver.expect_request("/v1/chat/completions").respond_with_json(
        {
            "choices": [
                {
                    "index": 0,
                    "message": {"role": "assistant", "content": '{"keywords":["cup"]}'},
                    "finish_reason": "stop",
                }
            ]
        }
    )
    model = OpenAICompatible(httpserver.url_for(""), "m", http=FAST)
    run(model.check())
    assert parse_keywords(run(model.keywords("a cup", "Extract: a cup"))) == ["cup"]
    sent = json.loads(httpserver.log[-1][0].get_data())
    assert sent["grammar"] == KEYWORDS_GRAMMAR and "response_format" not in sent
    assert 'root ::= "{\\"keywords\\":[" item ("," item){0,14} "]}"' in KEYWORDS_GRAMMAR


def test_urls_are_one_spelling_per_server():
    forms = ["http://Host:8392", "http://host:8392/", "http://host:8392/v1", "http://host:8392/v1/"]
    assert {backends.canonical_url("openai", u) for u in forms} == {"http://host:8392"}
    assert backends.canonical_url("ollama", "http://HOST:11434/") == "http://host:11434"
    a = backends.resolve("text", "openai", "http://host:8392/v1", "m")
    b = backends.resolve("text", "openai", "http://host:8392", "m")
    assert a == b


def test_retry_log_lines_name_the_reason():
    import httpx

    from capa.perception.backends.http import reason

    assert reason(httpx.ReadTimeout("")) == "ReadTimeout"
    assert reason(httpx.ConnectError("refused")) == "ConnectError: refused"


def test_the_keyword_prompt_has_no_example_word_to_leak():
    text = Prompts.load().text
    assert '"word"' not in text and '["' not in text

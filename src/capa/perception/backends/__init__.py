"""Backends by name: `ollama`, `openai` (any OpenAI-compatible server) and the offline `stub`.

Each stage (vision: frame -> description; text: description -> keywords) has its own backend,
URL and model, resolved as flag > CAPA_* environment variable > default. With nothing
configured for a stage it runs on the stub, and capa says so once.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from capa.core.errors import InputError
from capa.core.registry import Registry
from capa.perception.backends import ollama, openai
from capa.perception.backends.base import TokenBudget
from capa.perception.backends.http import HttpOptions
from capa.perception.backends.stub import StubText, StubVision

DEFAULT_MODELS = {
    ("ollama", "vision"): "llava:7b",
    ("ollama", "text"): "deepseek-r1:7b",
    ("openai", "vision"): "llava-hf/llava-v1.6-mistral-7b-hf",
    ("openai", "text"): "deepseek-ai/DeepSeek-R1-Distill-Qwen-7B",
}
DEFAULT_URLS = {"ollama": ollama.DEFAULT_URL, "openai": openai.DEFAULT_URL}


@dataclass(frozen=True)
class StageConfig:
    stage: str  # vision | text
    backend: str
    url: str | None
    model: str
    defaulted: bool  # nothing was configured: the stub stands in
    model_given: bool = True  # named by a flag or CAPA_*_MODEL (else the backend's default)

    @property
    def label(self) -> str:
        return f"{self.backend}:{self.model}"


def resolve(stage: str, backend: str | None, url: str | None, model: str | None) -> StageConfig:
    env = stage.upper()
    backend = backend or os.environ.get(f"CAPA_{env}_BACKEND")
    url = url or os.environ.get(f"CAPA_{env}_URL")
    model = model or os.environ.get(f"CAPA_{env}_MODEL")
    defaulted = backend is None and url is None
    if backend is None:
        backend = "ollama" if url else "stub"  # a URL alone means Ollama, the usual self-hosted server
    try:
        backend = BACKENDS.canonical(backend)
    except InputError as err:
        raise InputError(f"--{stage}-backend: {err}") from None
    if backend == "stub":
        model = StubVision.model if stage == "vision" else StubText.model
        return StageConfig(stage, backend, None, model, defaulted)
    return StageConfig(
        stage,
        backend,
        canonical_url(backend, url or DEFAULT_URLS[backend]),
        model or DEFAULT_MODELS[(backend, stage)],
        defaulted,
        model_given=model is not None,
    )


def served_models(config: StageConfig, http: HttpOptions) -> list[str] | None:
    """The models the stage's server lists (OpenAI's /v1/models, Ollama's /api/tags); None when
    it cannot be asked (down, no list, a key it refuses): the stage's check then says why."""
    import httpx

    assert config.url is not None
    path, key, field = ("/v1/models", "data", "id") if config.backend == "openai" else ("/api/tags", "models", "name")
    headers = {"Authorization": f"Bearer {os.environ['CAPA_API_KEY']}"} if os.environ.get("CAPA_API_KEY") else {}
    try:
        response = httpx.get(
            config.url + path,
            headers=headers,
            timeout=httpx.Timeout(http.connect_timeout, connect=http.connect_timeout),
        )
        entries = response.json().get(key) if response.status_code == 200 else None
    except (httpx.HTTPError, ValueError, AttributeError):
        return None
    if not isinstance(entries, list):
        return None
    return [str(e[field]) for e in entries if isinstance(e, dict) and e.get(field)]


def settle_model(config: StageConfig, http: HttpOptions, asked: dict | None = None) -> tuple[StageConfig, str | None]:
    """A stage whose model nobody named, on a server that serves exactly one other model, uses
    that one (and a note says so); otherwise the stage as it is - a named model that is not
    served is the stage check's clear error, with the list. `asked` caches lists by URL."""
    if config.backend == "stub" or config.model_given:
        return config, None
    asked = {} if asked is None else asked
    if (config.backend, config.url) not in asked:
        asked[(config.backend, config.url)] = served_models(config, http)
    served = asked[(config.backend, config.url)]
    if not served or config.model in served or len(served) != 1:
        return config, None
    from dataclasses import replace

    note = (
        f"the {config.stage} model {config.model} is not served at {config.url}, which serves one model, "
        f"{served[0]}: using it (--{config.stage}-model names another)"
    )
    return replace(config, model=served[0]), note


def _stub(config: StageConfig, seed: int, http: HttpOptions, tokens: TokenBudget) -> Any:
    return StubVision() if config.stage == "vision" else StubText()


def _ollama(config: StageConfig, seed: int, http: HttpOptions, tokens: TokenBudget) -> Any:
    assert config.url is not None  # only the stub has none (resolve)
    return ollama.Ollama(config.url, config.model, seed=seed, http=http, tokens=tokens)


def _openai(config: StageConfig, seed: int, http: HttpOptions, tokens: TokenBudget) -> Any:
    assert config.url is not None
    return openai.OpenAICompatible(
        config.url, config.model, api_key=os.environ.get("CAPA_API_KEY") or None, seed=seed, http=http, tokens=tokens
    )


# name -> what builds a stage's backend from its resolved config
BACKENDS: Registry[Callable[[StageConfig, int, HttpOptions, TokenBudget], Any]] = Registry(
    "backend", {"ollama": _ollama, "openai": _openai, "stub": _stub}
)


def build(
    config: StageConfig, *, seed: int = 0, http: HttpOptions = HttpOptions(), tokens: TokenBudget = TokenBudget()
) -> Any:
    return BACKENDS.choose(config.backend)(config, seed, http, tokens)


def canonical_url(backend: str, url: str) -> str:
    """One spelling per server, so a pipeline's fingerprint does not depend on how the URL was
    typed: scheme and host lower case, no trailing slash, and for `openai` no `/v1` (the
    client adds it): http://HOST:8392, .../ and .../v1 are one server."""
    from urllib.parse import urlsplit, urlunsplit

    parts = urlsplit(url.strip())
    path = parts.path.rstrip("/")
    if backend == "openai":
        path = path.removesuffix("/v1")
    return urlunsplit((parts.scheme.lower(), parts.netloc.lower(), path, parts.query, ""))

"""OpenAI-compatible chat completions: vLLM, llama.cpp server, LM Studio, Ollama's /v1."""

from __future__ import annotations

import base64

from capa.perception.backends.base import KEYWORDS_SCHEMA, BackendError
from capa.perception.backends.http import HttpOptions, JsonClient, StatusError
from capa.perception.frames import Keyframe

DEFAULT_URL = "http://127.0.0.1:8000/v1"


def api_base(url: str) -> str:
    """Accept both http://host:8000 and http://host:8000/v1."""
    url = url.rstrip("/")
    return url if url.endswith("/v1") else url + "/v1"


class OpenAICompatible:
    name = "openai"

    def __init__(self, url: str, model: str, *, api_key: str | None = None, seed: int = 0,
                 max_tokens: int = 512, http: HttpOptions = HttpOptions()) -> None:
        self.url, self.model = api_base(url), model
        self.seed, self.max_tokens = seed, max_tokens
        self.client = JsonClient(self.url, http, api_key=api_key)

    async def _complete(self, content, **extra) -> str:
        payload = {
            "model": self.model,
            "messages": [{"role": "user", "content": content}],
            "temperature": 0,
            "seed": self.seed,
            "max_tokens": self.max_tokens,
            **extra,
        }
        try:
            body = await self.client.request("POST", "/chat/completions", payload)
        except StatusError as err:
            if err.status == 404:
                raise BackendError(f"model '{self.model}' not found at {self.url} ({err})") from None
            if err.status in (401, 403):
                raise BackendError(f"{self.url} refused the request ({err.status}): set CAPA_API_KEY") from None
            raise
        try:
            text = body["choices"][0]["message"]["content"]
        except (KeyError, IndexError, TypeError):
            raise BackendError(f"{self.url}/chat/completions answered without choices[0].message.content") from None
        if not isinstance(text, str):
            raise BackendError(f"{self.url}/chat/completions answered a non-text message")
        return text

    async def describe(self, frame: Keyframe, prompt: str) -> str:
        data_url = "data:image/jpeg;base64," + base64.b64encode(frame.jpeg).decode("ascii")
        return await self._complete([
            {"type": "text", "text": prompt},
            {"type": "image_url", "image_url": {"url": data_url}},
        ])

    async def keywords(self, description: str, prompt: str) -> str:
        fmt = {"type": "json_schema", "json_schema": {"name": "keywords", "strict": True, "schema": KEYWORDS_SCHEMA}}
        return await self._complete(prompt, response_format=fmt)

    async def check(self, need_vision: bool = False) -> None:
        try:
            body = await self.client.request("GET", "/models")
        except StatusError as err:
            if err.status in (401, 403):
                raise BackendError(f"{self.url} refused the request ({err.status}): set CAPA_API_KEY") from None
            if err.status == 404:
                return  # some servers have no model list; the first request will tell
            raise
        served = [str(m["id"]) for m in body.get("data", []) if isinstance(m, dict) and m.get("id")]
        if served and self.model not in served:
            raise BackendError(f"model '{self.model}' is not served at {self.url}; it serves: {', '.join(served[:8])}")

    async def aclose(self) -> None:
        await self.client.aclose()

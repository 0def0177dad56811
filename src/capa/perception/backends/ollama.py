"""Ollama's native API: POST /api/chat (stream off), POST /api/show for capabilities."""

from __future__ import annotations

import base64

from capa.perception.backends.base import KEYWORDS_SCHEMA, BackendError, TokenBudget, Truncated, mark_cut_off
from capa.perception.backends.http import HttpOptions, JsonClient, StatusError
from capa.perception.frames import Keyframe

DEFAULT_URL = "http://127.0.0.1:11434"


class Ollama:
    name = "ollama"

    def __init__(
        self,
        url: str,
        model: str,
        *,
        seed: int = 0,
        tokens: TokenBudget = TokenBudget(),
        keep_alive: str = "10m",
        http: HttpOptions = HttpOptions(),
    ) -> None:
        self.url, self.model = url.rstrip("/"), model
        self.seed, self.tokens, self.keep_alive = seed, tokens, keep_alive
        self.slots: int | None = None  # Ollama does not say; the configured concurrency stands
        self.client = JsonClient(self.url, http)

    def _not_found(self) -> BackendError:
        return BackendError(f"model '{self.model}' not found at {self.url} - run `ollama pull {self.model}`")

    async def _chat(
        self, message: dict, *, num_predict: int, seed: int, temperature: float = 0.0, **extra: object
    ) -> tuple[str, str | None]:
        payload = {
            "model": self.model,
            "messages": [message],
            "stream": False,
            "options": {"temperature": temperature, "seed": seed, "num_predict": num_predict},
            "keep_alive": self.keep_alive,
            **extra,
        }
        try:
            body = await self.client.request("POST", "/api/chat", payload)
        except StatusError as err:
            if err.status == 404:
                raise self._not_found() from None
            raise
        content = (body.get("message") or {}).get("content")
        if not isinstance(content, str):
            raise BackendError(f"{self.url}/api/chat answered without message.content")
        return content, body.get("done_reason")

    async def describe(self, frame: Keyframe, prompt: str) -> str:
        # Raw base64: Ollama rejects a data: URL prefix here.
        image = base64.b64encode(frame.jpeg).decode("ascii")
        text, done = await self._chat(
            {"role": "user", "content": prompt, "images": [image]}, num_predict=self.tokens.description, seed=self.seed
        )
        return mark_cut_off(text, frame, self.tokens.description) if done == "length" else text

    async def keywords(self, description: str, prompt: str, attempt: int = 0) -> str:
        budget = self.tokens.keywords * (2 if attempt else 1)
        text, done = await self._chat(
            {"role": "user", "content": prompt},
            format=KEYWORDS_SCHEMA,
            num_predict=budget,
            seed=self.seed + attempt,
            temperature=0.3 if attempt else 0.0,
        )
        if done == "length":
            raise Truncated(f"the keyword answer was cut off at {budget} tokens (--text-max-tokens)")
        return text

    async def check(self, need_vision: bool = False) -> None:
        try:
            body = await self.client.request("POST", "/api/show", {"model": self.model})
        except StatusError as err:
            if err.status == 404:
                raise self._not_found() from None
            raise
        capabilities = body.get("capabilities")
        if need_vision and isinstance(capabilities, list) and "vision" not in capabilities:
            raise BackendError(
                f"model '{self.model}' at {self.url} cannot see images (capabilities: "
                f"{', '.join(capabilities)}); use a vision model such as llava:7b"
            )

    async def aclose(self) -> None:
        await self.client.aclose()

"""OpenAI-compatible chat completions: vLLM, llama.cpp server, LM Studio, Ollama's /v1."""

from __future__ import annotations

import base64

from capa.perception.backends.base import (
    KEYWORDS_GRAMMAR,
    KEYWORDS_SCHEMA,
    BackendError,
    TokenBudget,
    Truncated,
    mark_cut_off,
)
from capa.perception.backends.http import HttpOptions, JsonClient, StatusError
from capa.perception.frames import Keyframe

DEFAULT_URL = "http://127.0.0.1:8000/v1"


def api_base(url: str) -> str:
    """Accept both http://host:8000 and http://host:8000/v1."""
    url = url.rstrip("/")
    return url if url.endswith("/v1") else url + "/v1"


def input_modalities(models: dict, model: str) -> set[str] | None:
    """What `model` takes as input, as `/v1/models` says: llama.cpp's `architecture.input_modalities`,
    or its Ollama-style list's `capabilities` ("multimodal"); None when the server does not say."""
    for entry in models.get("data", []):
        if isinstance(entry, dict) and entry.get("id") == model:
            arch = entry.get("architecture")
            if isinstance(arch, dict) and isinstance(arch.get("input_modalities"), list):
                return {str(m) for m in arch["input_modalities"]}
    for entry in models.get("models", []):
        if isinstance(entry, dict) and model in (entry.get("name"), entry.get("model")):
            capabilities = entry.get("capabilities")
            if isinstance(capabilities, list):
                return {"text", "image"} if "multimodal" in capabilities else {"text"}
    return None


class OpenAICompatible:
    name = "openai"

    def __init__(
        self,
        url: str,
        model: str,
        *,
        api_key: str | None = None,
        seed: int = 0,
        tokens: TokenBudget = TokenBudget(),
        http: HttpOptions = HttpOptions(),
    ) -> None:
        self.url, self.model = api_base(url), model
        self.seed, self.tokens, self.has_key = seed, tokens, bool(api_key)
        self.slots: int | None = None  # what the server says it serves at once (llama.cpp /props)
        self.llama_cpp = False  # it answered /props as llama.cpp's server does
        self.client = JsonClient(self.url, http, api_key=api_key)
        self.root = JsonClient(self.url.removesuffix("/v1"), http, api_key=api_key)

    def _refused(self, status: int) -> BackendError:
        if self.has_key:
            return BackendError(f"{self.url} refused the key in CAPA_API_KEY ({status}); check it is this server's")
        return BackendError(f"{self.url} wants a key ({status}) and none was sent: set CAPA_API_KEY")

    async def _complete(
        self, content: str | list[dict], *, max_tokens: int, seed: int, temperature: float = 0.0, **extra: object
    ) -> tuple[str, str | None]:
        payload = {
            "model": self.model,
            "messages": [{"role": "user", "content": content}],
            "temperature": temperature,
            "seed": seed,
            "max_tokens": max_tokens,
            **extra,
        }
        try:
            body = await self.client.request("POST", "/chat/completions", payload)
        except StatusError as err:
            if err.status == 404:
                raise BackendError(f"model '{self.model}' not found at {self.url} ({err})") from None
            if err.status in (401, 403):
                raise self._refused(err.status) from None
            raise
        try:
            choice = body["choices"][0]
            text = choice["message"]["content"]
        except (KeyError, IndexError, TypeError):
            raise BackendError(f"{self.url}/chat/completions answered without choices[0].message.content") from None
        if not isinstance(text, str):
            raise BackendError(f"{self.url}/chat/completions answered a non-text message")
        return text, choice.get("finish_reason") if isinstance(choice, dict) else None

    async def describe(self, frame: Keyframe, prompt: str) -> str:
        data_url = "data:image/jpeg;base64," + base64.b64encode(frame.jpeg).decode("ascii")
        text, finish = await self._complete(
            [
                {"type": "text", "text": prompt},
                {"type": "image_url", "image_url": {"url": data_url}},
            ],
            max_tokens=self.tokens.description,
            seed=self.seed,
        )
        return mark_cut_off(text, frame, self.tokens.description) if finish == "length" else text

    async def keywords(self, description: str, prompt: str, attempt: int = 0) -> str:
        if self.llama_cpp:  # its grammar for the schema lets a model loop on white space; this one does not
            shape: dict = {"grammar": KEYWORDS_GRAMMAR}
        else:
            shape = {
                "response_format": {
                    "type": "json_schema",
                    "json_schema": {"name": "keywords", "strict": True, "schema": KEYWORDS_SCHEMA},
                }
            }
        budget = self.tokens.keywords * (2 if attempt else 1)
        text, finish = await self._complete(
            prompt, max_tokens=budget, seed=self.seed + attempt, temperature=0.3 if attempt else 0.0, **shape
        )
        if finish == "length":
            raise Truncated(f"the keyword answer was cut off at {budget} tokens (--text-max-tokens)")
        return text

    async def check(self, need_vision: bool = False) -> None:
        try:
            body = await self.client.request("GET", "/models")
        except StatusError as err:
            if err.status in (401, 403):
                raise self._refused(err.status) from None
            if err.status == 404:
                return  # some servers have no model list; the first request will tell
            raise
        await self._ask_slots()
        served = [str(m["id"]) for m in body.get("data", []) if isinstance(m, dict) and m.get("id")]
        if served and self.model not in served:
            raise BackendError(f"model '{self.model}' is not served at {self.url}; it serves: {', '.join(served[:8])}")
        inputs = input_modalities(body, self.model)
        if need_vision and inputs is not None and "image" not in inputs:
            raise BackendError(
                f"model '{self.model}' at {self.url} takes no images (its inputs: {', '.join(sorted(inputs))}); "
                "serve a vision model (llama.cpp: --mmproj PROJECTOR.gguf)"
            )

    async def _ask_slots(self) -> None:
        """llama.cpp says how many requests it serves at once (`/props`: total_slots); more in
        flight only wait in its queue, where waiting counts toward the read timeout."""
        try:
            props = await self.root.request("GET", "/props")
        except BackendError:
            return  # not llama.cpp, or it does not say: the configured concurrency stands
        slots = props.get("total_slots")
        if isinstance(slots, int) and slots > 0:
            self.slots, self.llama_cpp = slots, True

    async def aclose(self) -> None:
        await self.client.aclose()
        await self.root.aclose()

"""JSON over HTTP to a model server, with explicit timeouts and retries that a user can trust.

Retried (exponential backoff): connection errors, timeouts, 408, 429 and every 5xx (Ollama
answers 503 while busy). Never retried: 400, 401, 403, 404 and other 4xx, which another try
cannot mend. A bearer key, when given, goes in a header and never into a message or a log.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import httpx
from tenacity import AsyncRetrying, retry_if_exception, stop_after_attempt, wait_exponential

from capa.perception.backends.base import BackendError

log = logging.getLogger(__name__)

RETRY_STATUS = frozenset({408, 429})


@dataclass(frozen=True)
class HttpOptions:
    connect_timeout: float = 5.0  # s: a server that is up answers the handshake at once
    read_timeout: float = 300.0  # s: the first request loads the model, tens of seconds; queue time counts
    attempts: int = 4  # tries in all, for the retryable failures above

    def __post_init__(self) -> None:
        from capa.errors import InputError

        if not (self.connect_timeout > 0 and self.read_timeout > 0 and self.attempts >= 1):
            raise InputError("--connect-timeout and --read-timeout must be > 0, --retries >= 0")
    backoff: float = 0.5  # s: waits are backoff * 2^n, at most backoff_max
    backoff_max: float = 8.0


class Unavailable(BackendError):
    """The server could not be reached or did not answer in time, after every retry."""


class StatusError(BackendError):
    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status


def _retryable(error: BaseException) -> bool:
    if isinstance(error, httpx.TransportError):  # connect errors, timeouts, broken reads
        return True
    return isinstance(error, StatusError) and (error.status in RETRY_STATUS or error.status >= 500)


def reason(error: BaseException | None) -> str:
    """A failure in words: httpx's timeouts have empty messages, so the type always comes first."""
    if error is None:
        return "?"
    text = str(error).strip()
    return f"{type(error).__name__}: {text}" if text else type(error).__name__


def error_text(response: httpx.Response) -> str:
    """The server's own words: Ollama's {"error": "..."}, OpenAI's {"error": {"message": ...}}."""
    try:
        body = response.json()
    except ValueError:
        return response.text.strip()[:200] or response.reason_phrase
    err = body.get("error") if isinstance(body, dict) else None
    if isinstance(err, dict):
        err = err.get("message")
    return str(err or body)[:200]


class JsonClient:
    def __init__(self, base_url: str, options: HttpOptions = HttpOptions(), api_key: str | None = None) -> None:
        self.base_url = base_url.rstrip("/")
        self.options = options
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self._client = httpx.AsyncClient(
            base_url=self.base_url,
            headers=headers,
            timeout=httpx.Timeout(options.read_timeout, connect=options.connect_timeout),
        )

    async def request(self, method: str, path: str, payload: dict | None = None) -> dict:
        retrying = AsyncRetrying(
            stop=stop_after_attempt(self.options.attempts),
            wait=wait_exponential(multiplier=self.options.backoff, max=self.options.backoff_max),
            retry=retry_if_exception(_retryable),
            reraise=True,
            before_sleep=lambda state: log.info(
                "%s%s: %s; retrying (attempt %d of %d)", self.base_url, path,
                reason(state.outcome.exception()) if state.outcome else "?", state.attempt_number + 1,
                self.options.attempts,
            ),
        )
        try:
            async for attempt in retrying:
                with attempt:
                    return await self._once(method, path, payload)
        except httpx.ConnectError:
            raise Unavailable(f"cannot connect to {self.base_url} after {self.options.attempts} attempts"
                               " - is the server running?") from None
        except httpx.TimeoutException:
            raise Unavailable(f"{self.base_url}{path} timed out after {self.options.attempts} attempts"
                               f" (read timeout {self.options.read_timeout:g} s)") from None
        except httpx.TransportError as err:
            raise Unavailable(f"{self.base_url}{path}: {type(err).__name__} after {self.options.attempts} attempts") from None
        raise AssertionError("unreachable")  # pragma: no cover

    async def _once(self, method: str, path: str, payload: dict | None) -> dict:
        response = await self._client.request(method, path, json=payload)
        if response.status_code >= 400:
            raise StatusError(response.status_code, f"{self.base_url}{path} answered {response.status_code}: "
                                                    f"{error_text(response)}")
        try:
            body = response.json()
        except ValueError:
            raise BackendError(f"{self.base_url}{path} answered something that is not JSON: "
                               f"{response.text[:80]!r}") from None
        if not isinstance(body, dict):
            raise BackendError(f"{self.base_url}{path} answered JSON that is not an object")
        return body

    async def aclose(self) -> None:
        await self._client.aclose()

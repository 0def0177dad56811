"""JSON over HTTP to a model server, with explicit timeouts and retries that a user can trust.

Retried (exponential backoff): connection errors, timeouts, 408, 429 and every 5xx (Ollama
answers 503 while busy). Never retried: 400, 401, 403, 404 and other 4xx, which another try
cannot mend. A server that has answered once and then refuses connections or answers 503 is
restarting (llama.cpp says "Loading model" for 5-15 s): those are retried for up to
`restart_budget` seconds, past the number of attempts. A `Retry-After` the server sends is
waited for (within the budget). A bearer key, when given, goes in a header and never into a
message or a log.
"""

from __future__ import annotations

import asyncio
import logging
import time
from dataclasses import dataclass

import httpx

from capa.perception.backends.base import BackendError

log = logging.getLogger(__name__)

RETRY_STATUS = frozenset({408, 429})


@dataclass(frozen=True)
class HttpOptions:
    connect_timeout: float = 5.0  # s: a server that is up answers the handshake at once
    read_timeout: float = 300.0  # s: the first request loads the model, tens of seconds; queue time counts
    attempts: int = 4  # tries in all, for the retryable failures above
    restart_budget: float = 30.0  # s: how long a server that answered before may take to come back

    def __post_init__(self) -> None:
        from capa.core.errors import InputError

        if not (self.connect_timeout > 0 and self.read_timeout > 0 and self.attempts >= 1 and self.restart_budget >= 0):
            raise InputError("--connect-timeout and --read-timeout must be > 0, --retries >= 0")

    backoff: float = 0.5  # s: waits are backoff * 2^n, at most backoff_max
    backoff_max: float = 8.0


class Unavailable(BackendError):
    """The server could not be reached or did not answer in time, after every retry."""


class StatusError(BackendError):
    def __init__(self, status: int, message: str, retry_after: float | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.retry_after = retry_after  # s the server asked to wait (Retry-After), if it said


def _retry_after(response: httpx.Response) -> float | None:
    """Retry-After in seconds: a number, or an HTTP date (RFC 9110, 10.2.3)."""
    value = response.headers.get("retry-after")
    if not value:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    from email.utils import parsedate_to_datetime

    try:
        when = parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    import datetime as dt

    return max(0.0, (when - dt.datetime.now(dt.UTC)).total_seconds())


def _restarting(error: BaseException) -> bool:
    return isinstance(error, httpx.ConnectError) or (isinstance(error, StatusError) and error.status == 503)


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
        self._answered = False  # the server answered once: a refusal after it is a restart
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self._client = httpx.AsyncClient(
            base_url=self.base_url,
            headers=headers,
            timeout=httpx.Timeout(options.read_timeout, connect=options.connect_timeout),
        )

    async def request(self, method: str, path: str, payload: dict | None = None) -> dict:
        o = self.options
        first_failure: float | None = None
        attempt = 0
        while True:
            attempt += 1
            try:
                body = await self._once(method, path, payload)
            except (httpx.TransportError, StatusError) as err:
                if not _retryable(err):
                    raise
                now = time.monotonic()
                first_failure = now if first_failure is None else first_failure
                left = o.restart_budget - (now - first_failure)
                bridging = self._answered and _restarting(err) and left > 0
                if attempt >= o.attempts and not bridging:
                    raise self._given_up(err, path, attempt) from None
                wait = min(o.backoff * 2 ** (attempt - 1), o.backoff_max)
                asked = getattr(err, "retry_after", None)
                if asked is not None:
                    wait = max(wait, asked)
                if bridging:
                    wait = min(wait, left)
                log.info(
                    "%s%s: %s; retrying in %.1f s (attempt %d)", self.base_url, path, reason(err), wait, attempt + 1
                )
                await asyncio.sleep(wait)
                continue
            self._answered = True
            return body

    def _given_up(self, err: BaseException, path: str, attempts: int) -> BaseException:
        if isinstance(err, httpx.ConnectError):
            return Unavailable(f"cannot connect to {self.base_url} after {attempts} attempts - is the server running?")
        if isinstance(err, httpx.TimeoutException):
            return Unavailable(
                f"{self.base_url}{path} timed out after {attempts} attempts"
                f" (read timeout {self.options.read_timeout:g} s)"
            )
        if isinstance(err, httpx.TransportError):
            return Unavailable(f"{self.base_url}{path}: {type(err).__name__} after {attempts} attempts")
        return err

    async def _once(self, method: str, path: str, payload: dict | None) -> dict:
        response = await self._client.request(method, path, json=payload)
        if response.status_code >= 400:
            raise StatusError(
                response.status_code,
                f"{self.base_url}{path} answered {response.status_code}: {error_text(response)}",
                _retry_after(response),
            )
        try:
            body = response.json()
        except ValueError:
            raise BackendError(
                f"{self.base_url}{path} answered something that is not JSON: {response.text[:80]!r}"
            ) from None
        if not isinstance(body, dict):
            raise BackendError(f"{self.base_url}{path} answered JSON that is not an object")
        return body

    async def aclose(self) -> None:
        await self._client.aclose()

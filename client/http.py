"""A small HTTP base for the API's clients: base URL, bearer token, timeouts, errors, and
retries with backoff for requests that are safe to repeat.

Retried (transport errors, 500/502/503/504): ``GET``, ``HEAD``, ``PUT``, ``DELETE``,
``OPTIONS``, and a ``POST`` only when the caller marks it ``safe_to_retry`` (the server
dedupes it, as a heartbeat or a state report). Any other ``POST`` is sent once: sending
it again after a lost answer could do the thing twice.

    http = HttpClient("https://cluster.example.org/api/v1", token="tfc_...")
    answer = http.request("GET", "/jobs/42")

The researcher's client (``api.py``) uses ``DEFAULT_RETRY``. The robot's client
(``robot_client.py``) uses ``NO_RETRY``: the worker retries at one level of its own,
with the patience each report deserves.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import httpx

log = logging.getLogger(__name__)

#: Methods that HTTP defines as idempotent: sending them twice does no more than once.
IDEMPOTENT_METHODS = frozenset({"GET", "HEAD", "PUT", "DELETE", "OPTIONS"})
#: Answers after which a repeat may succeed.
RETRY_STATUSES = frozenset({500, 502, 503, 504})

#: A request body: bytes, or a factory giving a fresh iterator of chunks for each try
#: (a streamed file can be read only once).
Body = bytes | Callable[[], Iterable[bytes]]


class ApiError(Exception):
    """The server refused a request: ``status_code`` and the server's ``detail``."""

    def __init__(self, status_code: int, detail: Any, method: str = "", url: str = "") -> None:
        self.status_code = status_code
        self.detail = detail
        self.method = method
        self.url = url
        where = f"{method} {url}: " if method else ""
        super().__init__(f"{where}HTTP {status_code}: {detail}")


class ServerUnreachable(ApiError):
    """No answer from the server (connection refused, timeout, DNS, ...)."""

    def __init__(self, method: str, url: str, cause: str) -> None:
        super().__init__(0, cause, method, url)
        self.cause = cause
        Exception.__init__(self, f"server unreachable: {method} {url}: {cause}")


@dataclass(frozen=True)
class RetryPolicy:
    """``attempts`` tries in all; waits ``backoff_s``, doubling, at most ``max_backoff_s``."""

    attempts: int = 4
    backoff_s: float = 0.5
    max_backoff_s: float = 8.0

    def delays(self) -> list[float]:
        """The waits between tries."""
        return [
            min(self.backoff_s * 2**i, self.max_backoff_s) for i in range(max(self.attempts - 1, 0))
        ]


NO_RETRY = RetryPolicy(attempts=1)
DEFAULT_RETRY = RetryPolicy()
DEFAULT_TIMEOUT = httpx.Timeout(10.0, connect=5.0, read=30.0)


def _detail(response: httpx.Response) -> Any:
    try:
        document = response.json()
    except ValueError:
        return response.text.strip() or response.reason_phrase
    if isinstance(document, dict) and "detail" in document:
        return document["detail"]
    return document


class HttpClient:
    """An ``httpx.Client`` with a base URL, a bearer token, timeouts and safe retries."""

    def __init__(
        self,
        base_url: str,
        token: str | None = None,
        *,
        timeout: httpx.Timeout | float = DEFAULT_TIMEOUT,
        retry: RetryPolicy = DEFAULT_RETRY,
        transport: httpx.BaseTransport | None = None,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.base_url = base_url.rstrip("/")
        self.retry = retry
        self._sleep = sleep
        headers = {"User-Agent": "trifinger-cluster-client"}
        if token:
            headers["Authorization"] = f"Bearer {token}"
        self._client = httpx.Client(
            base_url=self.base_url, headers=headers, timeout=timeout, transport=transport
        )

    def close(self) -> None:
        self._client.close()

    def __enter__(self) -> HttpClient:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def url_of(self, path: str) -> str:
        return f"{self.base_url}/{path.lstrip('/')}"

    def request(
        self,
        method: str,
        path: str,
        *,
        json: Any = None,
        params: Mapping[str, str | int | float | bool] | None = None,
        content: Body | None = None,
        headers: Mapping[str, str] | None = None,
        safe_to_retry: bool | None = None,
        timeout: httpx.Timeout | float | None = None,
    ) -> httpx.Response:
        """Send a request; returns a 2xx/3xx response or raises :class:`ApiError`.

        ``safe_to_retry`` None means: retry exactly the idempotent methods.
        """
        method = method.upper()
        retry = safe_to_retry if safe_to_retry is not None else method in IDEMPOTENT_METHODS
        delays = self.retry.delays() if retry else []
        url = self.url_of(path)
        for attempt in range(len(delays) + 1):
            last_try = attempt == len(delays)
            body: bytes | Iterable[bytes] | None = content() if callable(content) else content
            try:
                response = self._client.request(
                    method,
                    path if path.startswith("/") else f"/{path}",
                    json=json,
                    params=params,
                    content=body,
                    headers=headers,
                    timeout=timeout if timeout is not None else httpx.USE_CLIENT_DEFAULT,
                )
            except httpx.TransportError as error:
                cause = f"{type(error).__name__}: {error}" if str(error) else type(error).__name__
                if last_try:
                    raise ServerUnreachable(method, url, cause) from error
                log.info(
                    "event=http_retry method=%s url=%s cause=%r wait_s=%.1f",
                    method,
                    url,
                    cause,
                    delays[attempt],
                )
                self._sleep(delays[attempt])
                continue
            if response.status_code in RETRY_STATUSES and not last_try:
                log.info(
                    "event=http_retry method=%s url=%s status=%d wait_s=%.1f",
                    method,
                    url,
                    response.status_code,
                    delays[attempt],
                )
                self._sleep(delays[attempt])
                continue
            if response.status_code >= 400:
                raise ApiError(response.status_code, _detail(response), method, url)
            return response
        raise AssertionError("unreachable")  # pragma: no cover

    @contextlib.contextmanager
    def stream(
        self,
        method: str,
        path: str,
        *,
        params: Mapping[str, str | int | float | bool] | None = None,
        headers: Mapping[str, str] | None = None,
        timeout: httpx.Timeout | float | None = None,
    ) -> Iterator[httpx.Response]:
        """One streamed request (no retries: the caller resumes, e.g. with
        ``Last-Event-ID`` or ``Range``). Yields a 2xx/3xx response whose body is not read
        yet; raises :class:`ApiError` for an error answer and :class:`ServerUnreachable`
        when no connection could be made. Errors while reading the body are httpx's own
        ``TransportError`` for the caller to resume from."""
        method = method.upper()
        url = self.url_of(path)
        try:
            with self._client.stream(
                method,
                path if path.startswith("/") else f"/{path}",
                params=params,
                headers=headers,
                timeout=timeout if timeout is not None else httpx.USE_CLIENT_DEFAULT,
            ) as response:
                if response.status_code >= 400:
                    response.read()
                    raise ApiError(response.status_code, _detail(response), method, url)
                yield response
        except (httpx.ConnectError, httpx.ConnectTimeout) as error:
            cause = f"{type(error).__name__}: {error}" if str(error) else type(error).__name__
            raise ServerUnreachable(method, url, cause) from error

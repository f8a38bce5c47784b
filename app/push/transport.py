"""The retrying sender: requests posted strictly in order, what is safe to retry retried.

A 503, a 502/504 from a proxy and a connection that failed before an answer are
retried with exponential backoff; any other error stops the push with a
:class:`PushError` that names the object (stream index and ``source_ref``) and how
many objects the server had acknowledged before it.
"""

from __future__ import annotations

import contextlib
import itertools
import re
import time
from collections.abc import Callable
from typing import Any

import httpx

from .payloads import Item, Request

__all__ = ["PushError"]

# Waits before the 1st, 2nd, … retry of one request (seconds): about 30 s in all,
# long enough to ride out a server restart, short enough to fail visibly.
_BACKOFF_S = (0.5, 1.0, 2.0, 4.0, 8.0, 15.0)
_RETRY_STATUS = frozenset({502, 503, 504})
# Failures where the request most likely never reached the server's handler. A
# read *timeout* is not among them: the server may still be storing the batch,
# and posting it again would insert its objects twice.
_RETRY_ERRORS: tuple[type[Exception], ...] = (
    httpx.ConnectError,
    httpx.ConnectTimeout,
    httpx.PoolTimeout,
    httpx.WriteTimeout,
    httpx.WriteError,
    httpx.ReadError,
    httpx.RemoteProtocolError,
)
# "objects[3]", "objects.3", "object 3", "object #3", "index 3": how a message may name it.
_INDEX_IN_DETAIL = re.compile(r"\b(?:objects?\s*(?:\[|\.|#|index)?|index)\s*(\d+)", re.I)


class PushError(Exception):
    """A push that stopped: the message says why, and which object it stopped at.

    Attributes
    ----------
    acknowledged
        Objects the server acknowledged before the failure; they are stored,
        so a resumed push should start after them.
    status
        The HTTP status of the refusal, or None for a connection failure.
    """

    def __init__(self, message: str, *, acknowledged: int = 0, status: int | None = None) -> None:
        super().__init__(message)
        self.acknowledged = acknowledged
        self.status = status


def _detail(response: httpx.Response) -> Any:
    try:
        return response.json().get("detail", response.text)
    except (ValueError, AttributeError):
        return response.text.strip() or response.reason_phrase


def _detail_text(detail: Any) -> str:
    if isinstance(detail, list):  # FastAPI's validation form: [{"loc": [...], "msg": ...}]
        parts = []
        for err in detail[:3]:
            if isinstance(err, dict):
                loc = ".".join(str(p) for p in err.get("loc", []))
                parts.append(f"{loc}: {err.get('msg', err)}" if loc else str(err.get("msg", err)))
            else:
                parts.append(str(err))
        more = f" (and {len(detail) - 3} more)" if len(detail) > 3 else ""
        return "; ".join(parts) + more
    return str(detail)


def _bad_index(detail: Any, size: int) -> int | None:
    """Which object of a batch the server refused, when its answer says so."""
    if isinstance(detail, list):
        for err in detail:
            loc = err.get("loc", []) if isinstance(err, dict) else []
            for a, b in itertools.pairwise(loc):
                if a == "objects" and isinstance(b, int) and 0 <= b < size:
                    return b
        return None
    m = _INDEX_IN_DETAIL.search(str(detail))
    if m and int(m.group(1)) < size:
        return int(m.group(1))
    return None


def _describe(item: Item) -> str:
    ref = f" (source_ref {item.ref!r})" if item.ref is not None else ""
    return f"object {item.index}{ref}"


class Sender:
    """Posts batches in order, retrying what is safe to retry."""

    def __init__(
        self,
        client: httpx.Client,
        url: str,
        sleep: Callable[[float], None] = time.sleep,
        notice: Callable[[str], None] | None = None,
    ) -> None:
        self.client = client
        self.url = url
        self.sleep = sleep
        self.notice = notice
        self.acknowledged = 0
        self.retries = 0
        self.waited_s = 0.0  # backoff slept for the request in flight

    def post(self, request: Request) -> list[dict[str, Any]]:
        group = request.items
        single = request.route == "/api/v1/objects"
        self.waited_s = 0.0
        for attempt in range(len(_BACKOFF_S) + 1):
            try:
                response = self.client.post(
                    request.route,
                    content=request.body,
                    headers={"Content-Type": "application/json"},
                )
            except _RETRY_ERRORS as exc:
                if attempt == len(_BACKOFF_S):
                    raise PushError(
                        f"cannot reach the server at {self.url} ({type(exc).__name__}: {exc}); "
                        f"gave up after {attempt + 1} tries at {_describe(group[0])} "
                        f"({self.waited_s:.0f} s of retries); {self.acknowledged} objects "
                        "were stored before it",
                        acknowledged=self.acknowledged,
                    ) from None
                self._wait(attempt, None, f"server not reachable at {self.url} ({exc})")
                continue
            except httpx.TimeoutException as exc:
                raise PushError(
                    f"the server at {self.url} did not answer in time ({exc}) for the batch "
                    f"starting at {_describe(group[0])}; those objects may or may not be "
                    "stored (raise --timeout, or lower --batch)",
                    acknowledged=self.acknowledged,
                ) from None
            if response.status_code in _RETRY_STATUS and attempt < len(_BACKOFF_S):
                self._wait(
                    attempt,
                    response.headers.get("Retry-After"),
                    f"server at {self.url} answered {response.status_code}",
                )
                continue
            return self._accept(response, group, single)
        raise AssertionError("unreachable")  # pragma: no cover

    def _wait(self, attempt: int, retry_after: str | None, why: str) -> None:
        delay = _BACKOFF_S[attempt]
        if retry_after is not None:
            # An HTTP-date Retry-After fails to parse: our own backoff stands.
            with contextlib.suppress(ValueError):
                delay = min(max(float(retry_after), 0.0), 60.0)
        self.retries += 1
        if self.notice is not None:
            self.notice(f"{why}, retrying in {delay:g} s ({attempt + 1}/{len(_BACKOFF_S)})")
        self.waited_s += delay
        self.sleep(delay)

    def _accept(
        self, response: httpx.Response, group: list[Item], single: bool
    ) -> list[dict[str, Any]]:
        status = response.status_code
        if status == 201 or status == 200:
            try:
                doc = response.json()
                data = [doc] if single else doc["data"]
            except (ValueError, KeyError, TypeError):
                data = None
            if not isinstance(data, list) or len(data) != len(group):
                raise PushError(
                    f"unexpected answer from {self.url} to the batch starting at "
                    f"{_describe(group[0])}: {response.text[:200]!r}",
                    acknowledged=self.acknowledged,
                    status=status,
                )
            self.acknowledged += len(group)
            return [d if isinstance(d, dict) else {} for d in data]
        raise self._refusal(response, group)

    def _refusal(self, response: httpx.Response, group: list[Item]) -> PushError:
        status = response.status_code
        detail = _detail(response)
        text = _detail_text(detail)
        done = self.acknowledged
        if status in (401, 403):
            what = "rejected the API key" if status == 401 else "refused this API key"
            return PushError(
                f"the server at {self.url} {what} ({status}: {text})",
                acknowledged=done,
                status=status,
            )
        first, last = group[0], group[-1]
        bad = 0 if len(group) == 1 else _bad_index(detail, len(group))
        if status == 413 and bad is None:
            return PushError(
                f"the server refused the request for objects {first.index}–{last.index} as too "
                f"large (413: {text}); use a smaller --batch",
                acknowledged=done,
                status=status,
            )
        if status == 404:
            return PushError(
                f"{self.url} has no oscl objects route (404: {text}); is --url the server's "
                "base address (e.g. http://127.0.0.1:8000)?",
                acknowledged=done,
                status=status,
            )
        where = (
            _describe(group[bad])
            if bad is not None
            else f"the batch of objects {first.index}–{last.index}"
        )
        return PushError(
            f"the server refused {where} ({status}: {text}); {done} objects were stored "
            "before it, nothing of this batch was",
            acknowledged=done,
            status=status,
        )

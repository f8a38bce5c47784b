"""Request bodies, read within bounds: a byte cap per route, and JSON costed while it streams.

Three rules, so that no request can make the server build a large object it will refuse:

- :class:`BodyLimit` caps every body at ``OSCL_SMALL_BODY_BYTES``, and only the routes
  marked :func:`large_body` (the robots' object posts) at ``OSCL_MAX_BODY_BYTES``; a
  declared ``Content-Length`` over the cap is refused before a byte is read, a chunked
  body as soon as it passes it.
- No route declares a JSON body for FastAPI to parse before its dependencies run: the
  small bodies (an answer, a label, an account, a key) are read by :func:`json_body`
  *after* the route's caller check, so an anonymous caller gets its 401 unread.
- A large body is read by :func:`read_json`, which feeds every chunk to
  :class:`JsonBounds` as it arrives: it counts the elements of each JSON container by
  nesting depth and the values of the whole text, without decoding anything, and stops
  the upload with a 413 as soon as a count passes its limit. Only a body within every
  limit is parsed, in a worker thread.
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable, Sequence
from typing import Any, TypeVar

import numpy as np
from fastapi import Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from oscl_core.exceptions import InvalidInputError

from ..errors import PayloadTooLarge

__all__ = ["BodyLimit", "JsonBounds", "json_body", "large_body", "read_json"]

M = TypeVar("M", bound=BaseModel)
F = TypeVar("F", bound=Callable[..., Any])

# The endpoints that may receive up to ``max_body_bytes`` (see :func:`large_body`).
_LARGE: set[Callable[..., Any]] = set()

# Each byte's class for the scan: 0 most bytes, 1 an opening bracket, 2 a closing one,
# 3 a comma, 4 a quote, 5 a backslash (one bytes.translate: C speed).
_OPENS, _CLOSES, _COMMA, _QUOTE, _BACKSLASH = 1, 2, 3, 4, 5
_CLASSES = bytearray(256)
for _b, _c in (
    (b"[{", _OPENS),
    (b"]}", _CLOSES),
    (b",", _COMMA),
    (b'"', _QUOTE),
    (b"\\", _BACKSLASH),
):
    for _x in _b:
        _CLASSES[_x] = _c
_TABLE = bytes(_CLASSES)
_STEP = np.array([0, 1, -1, 0, 0, 0], np.int8)
_STEP_TABLE = bytes(int(_STEP[c]) & 0xFF for c in _CLASSES)
_COMMA_TABLE = bytes(int(c == _COMMA) for c in _CLASSES)


def large_body(endpoint: F) -> F:
    """Mark a route's endpoint as taking bodies up to ``max_body_bytes`` (not the small cap)."""
    _LARGE.add(endpoint)
    return endpoint


class BodyLimit:
    """Refuse request bodies over the route's cap with 413, before reading them whole.

    The cap is chosen at the first read of the body, when the router has put the
    matched route in the scope: ``large`` for :func:`large_body` endpoints, ``small``
    for every other route (the sign-in forms included).
    """

    def __init__(self, app: ASGIApp, large: int, small: int) -> None:
        self.app = app
        self.large = large
        self.small = min(small, large)

    def _limit(self, scope: Scope) -> int:
        endpoint = getattr(scope.get("route"), "endpoint", None)
        return self.large if endpoint in _LARGE else self.small

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = dict(scope["headers"]).get(b"content-length")
        if declared is not None and (not declared.isdigit() or int(declared) > self.large):
            await self._refuse(self.large, scope, receive, send)
            return
        seen = 0
        limit: int | None = None

        async def counted() -> Message:
            nonlocal seen, limit
            if limit is None:
                limit = self._limit(scope)
                if declared is not None and int(declared) > limit:
                    raise _TooLarge(limit)
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > limit:
                    raise _TooLarge(limit)
            return msg

        try:
            await self.app(scope, counted, send)
        except _TooLarge as exc:
            await self._refuse(exc.limit, scope, receive, send)

    async def _refuse(self, limit: int, scope: Scope, receive: Receive, send: Send) -> None:
        response = JSONResponse({"detail": _TooLarge(limit).detail}, status_code=413)
        await response(scope, receive, send)


class _TooLarge(StarletteHTTPException):
    """Raised while the body streams in. An HTTP exception, so that FastAPI, which turns
    any other error raised while it reads a declared body into a 400, passes it on."""

    def __init__(self, limit: int) -> None:
        super().__init__(413, f"request body over the limit of {limit} bytes")
        self.limit = limit


class JsonBounds:
    """Costs a JSON text chunk by chunk, refusing it before it is parsed.

    ``per_depth[k - 1]`` is the most elements (array items or object members) a
    container at nesting depth ``k`` may hold; a container deeper than
    ``len(per_depth)`` is refused (422), as is a text of more than ``max_values``
    values in all (counted as its commas plus its containers; 413). ``names`` say
    what the values at each depth are, for the refusal.

    Only the structure is looked at: the bytes ``[ ] { } ,`` outside strings, with
    strings found by their unescaped quotes (a quote is escaped when an odd run of
    backslashes precedes it). The scan is exact on any valid JSON prefix; where the
    text stops being JSON, the parser that runs afterwards refuses it at that point,
    having built no more than the prefix the scan counted.

    >>> b = JsonBounds((2, 3), max_values=100)
    >>> b.feed(b'{"a": [1, 2, "],,,"], ')
    >>> b.feed(b'"b": [3]}')
    >>> b.values
    6
    >>> JsonBounds((2, 3), 100, ("fields", "values in one list")).feed(b'{"a": [1, 2, 3, 4]}')
    Traceback (most recent call last):
    ...
    app.errors.PayloadTooLarge: more than 3 values in one list; the limit is 3
    """

    def __init__(
        self, per_depth: Sequence[int], max_values: int, names: Sequence[str] = ()
    ) -> None:
        self.per_depth = tuple(per_depth)
        # What the values at each depth are, for the refusal ("objects in one batch").
        self.names = tuple(names) or tuple(
            f"values in one JSON list or object at depth {k}" for k in range(1, len(per_depth) + 1)
        )
        self.max_values = max_values
        self.values = 0
        self._in_string = False
        self._backslashes = 0  # the run of backslashes that ended the previous chunk
        self._commas: list[int] = []  # commas so far in the open container at depth 1, 2, …
        self._broken = False  # not JSON from here on: the parser will stop at this point

    def feed(self, chunk: bytes) -> None:
        if self._broken or not chunk:
            return
        if b'"' not in chunk and b"\\" not in chunk:
            # No string starts or ends here: every byte is structural or not as it stands.
            self._backslashes = 0
            if self._in_string:
                return
            step = np.frombuffer(chunk.translate(_STEP_TABLE), np.int8)
            comma = np.frombuffer(chunk.translate(_COMMA_TABLE), np.bool_)
        else:
            step, comma = self._outside_strings(chunk)
        self._count(step, comma)

    def _outside_strings(self, chunk: bytes) -> tuple[Any, Any]:
        """The step (+1 open, -1 close, 0) and comma flags of the structural bytes."""
        cls = np.frombuffer(chunk.translate(_TABLE), np.uint8)
        at = np.flatnonzero(cls)  # the bytes that matter, in order
        kind = cls[at]
        quote = kind == _QUOTE
        if self._backslashes or (kind == _BACKSLASH).any():
            quote = self._unescaped(cls, at, quote)
        else:
            self._backslashes = 0
        # Inside a string after an odd number of (unescaped) quotes so far.
        inside = (np.cumsum(quote) + self._in_string) % 2 == 1
        self._in_string = bool(inside[-1]) if inside.size else self._in_string
        kind = kind[~inside & (kind <= _COMMA)]
        return _STEP[kind], kind == _COMMA

    def _count(self, step: Any, comma: Any) -> None:
        if not step.size:
            return
        start = len(self._commas)
        # The depth after each byte: a container's own depth at its opening bracket.
        depth = start + np.cumsum(step, dtype=np.int32)
        if int(depth.min()) < 0:
            self._broken = True  # more closing brackets than opening ones
            return
        deepest = int(depth.max())
        if deepest > len(self.per_depth):
            raise InvalidInputError(
                f"the JSON is nested {deepest} deep; the most this route reads is "
                f"{len(self.per_depth)}"
            )
        opens = step > 0
        n_open = int(np.count_nonzero(opens))
        self.values += int(np.count_nonzero(comma)) + n_open
        if self.values > self.max_values:
            raise PayloadTooLarge(
                f"the JSON holds more than {self.max_values} values (the limit of one body)"
            )
        final = int(depth[-1])
        carried = [*self._commas, *[0] * max(0, final - start)]
        depth = depth.astype(np.int8)  # within per_depth now: small, and faster to compare
        for k in range(1, max(deepest, final) + 1):
            at_k = depth == k
            n_commas = int(np.count_nonzero(comma & at_k))
            n_opens = int(np.count_nonzero(opens & at_k)) if n_open else 0
            if not n_opens:
                # All of this chunk's commas at depth k are in the container that was
                # open at depth k when it began.
                if k <= start:
                    n_commas += self._commas[k - 1]
                self._check(k, n_commas)
                if k <= final:
                    carried[k - 1] = n_commas
                continue
            where_comma = np.flatnonzero(comma & at_k)
            where_open = np.flatnonzero(opens & at_k)
            # Each comma belongs to the last container opened at depth k before it
            # (segment 0: the one already open when this chunk began).
            seg = np.searchsorted(where_open, where_comma)
            counts = np.bincount(seg, minlength=n_opens + 1)
            if k <= start:
                counts[0] += self._commas[k - 1]
            self._check(k, int(counts.max()))
            if k <= final:
                carried[k - 1] = int(counts[-1])
        self._commas = carried[:final]

    def _check(self, k: int, commas: int) -> None:
        """Refuse a container at depth ``k`` that has ``commas`` commas (one more value)."""
        limit = self.per_depth[k - 1]
        if commas >= limit:
            raise PayloadTooLarge(f"more than {limit} {self.names[k - 1]}; the limit is {limit}")

    def _unescaped(self, cls: Any, at: Any, quote: Any) -> Any:
        """``quote`` without the escaped quotes (an odd run of backslashes before them)."""
        backslash = cls == _BACKSLASH
        idx = np.arange(cls.size)
        # The index of the last byte at or before each position that is not a backslash.
        last_other = np.maximum.accumulate(np.where(backslash, -1, idx))
        q = at[quote]
        before = np.concatenate(([-1], last_other))[q]
        run = q - 1 - before + np.where(before < 0, self._backslashes, 0)
        kept = quote.copy()
        kept[np.flatnonzero(quote)[run % 2 == 1]] = False
        others = np.flatnonzero(~backslash)
        tail = cls.size - 1 - int(others[-1]) if others.size else -1
        self._backslashes = self._backslashes + cls.size if tail < 0 else tail
        return kept


async def read_json(request: Request, bounds: JsonBounds) -> bytes:
    """The whole body, refused (413/422) the moment ``bounds`` refuses what has arrived."""
    body = bytearray()
    async for chunk in request.stream():
        bounds.feed(chunk)
        body += chunk
    return bytes(body)


def _validation_error(exc: ValidationError, prefix: tuple[str, ...]) -> RequestValidationError:
    errors = exc.errors(include_url=False, include_input=False)
    for e in errors:
        e["loc"] = (*prefix, *e.get("loc", ()))
    return RequestValidationError(errors)


def parse(model: type[M], raw: bytes, prefix: tuple[str, ...] = ()) -> M:
    """``model`` from JSON ``raw``, a validation failure as FastAPI's 422."""
    try:
        return model.model_validate_json(raw)
    except ValidationError as exc:
        raise _validation_error(exc, prefix) from exc


def json_body(model: type[M]) -> Callable[[Request], Awaitable[M]]:
    """A dependency that reads a small JSON body into ``model``.

    Declare it after the route's caller dependency: FastAPI solves dependencies in
    the order of the parameters, so the body is not read before the caller is let in.
    The body is within the small cap of :class:`BodyLimit`, so it is parsed here.
    """

    async def dependency(request: Request) -> M:
        return parse(model, await request.body(), ("body",))

    dependency.__name__ = f"{model.__name__}_body"
    return dependency


def request_body(model: type[BaseModel]) -> dict[str, Any]:
    """The OpenAPI ``requestBody`` of a route that reads ``model`` itself."""
    return {
        "requestBody": {
            "content": {"application/json": {"schema": model.model_json_schema()}},
            "required": True,
        }
    }

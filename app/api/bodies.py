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
  nesting depth and the values of the whole text, without decoding anything (one
  compiled pass over the bytes, ~1 GB/s), and stops the upload with a 413 as soon as a
  count passes its limit. Only a body within every limit is parsed, in a worker thread.
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable, Sequence
from typing import Any, TypeVar

import numba
import numpy as np
from fastapi import Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from oscl_core.exceptions import InvalidInputError

from ..errors import PayloadTooLarge

__all__ = ["BodyLimit", "JsonBounds", "json_body", "large_body", "read_json", "warm_up"]

M = TypeVar("M", bound=BaseModel)
F = TypeVar("F", bound=Callable[..., Any])

# The endpoints that may receive up to ``max_body_bytes`` (see :func:`large_body`).
_LARGE: set[Callable[..., Any]] = set()

# Each byte's class for the scan: 0 most bytes, 1 a quote, 2 a backslash, 3 an opening
# bracket, 4 a closing one, 5 a comma (a table look-up, then one branch for most bytes).
_QUOTE, _BACKSLASH, _OPENS, _CLOSES, _COMMA = 1, 2, 3, 4, 5
_CLASS = np.zeros(256, np.uint8)
for _bytes, _c in (
    (b'"', _QUOTE),
    (b"\\", _BACKSLASH),
    (b"[{", _OPENS),
    (b"]}", _CLOSES),
    (b",", _COMMA),
):
    _CLASS[list(_bytes)] = _c
# What _scan answers: the text is within bounds so far, or the first bound it passes.
_OK, _TOO_DEEP, _TOO_MANY, _TOO_MANY_VALUES, _NOT_JSON = 0, 1, 2, 3, 4


@numba.njit(cache=True, nogil=True)
def _scan(
    data: Any, classes: Any, limits: Any, commas: Any, state: Any, max_values: int
) -> tuple[int, int]:
    """One pass over ``data`` (uint8), carrying ``state`` = [in a string, after an
    escaping backslash, depth, values] and ``commas[k - 1]`` (the commas so far in the
    open container at depth k) from chunk to chunk: ``(_OK, 0)`` or the first bound
    passed, with its depth."""
    in_string, escaped, depth, values = state[0], state[1], state[2], state[3]
    code, where = _OK, 0
    for i in range(data.shape[0]):
        c = classes[data[i]]
        if c == 0:
            escaped = 0
            continue
        if in_string:
            if escaped:
                escaped = 0
            elif c == _BACKSLASH:
                escaped = 1
            elif c == _QUOTE:
                in_string = 0
            continue
        if c == _QUOTE:
            in_string = 1
        elif c == _OPENS:
            depth += 1
            values += 1
            if depth > limits.shape[0]:
                code, where = _TOO_DEEP, depth
                break
            commas[depth - 1] = 0
            if values > max_values:
                code = _TOO_MANY_VALUES
                break
        elif c == _CLOSES:
            depth -= 1
            if depth < 0:
                code = _NOT_JSON
                break
        elif c == _COMMA:
            values += 1
            if depth > 0:
                commas[depth - 1] += 1
                if commas[depth - 1] >= limits[depth - 1]:
                    code, where = _TOO_MANY, depth
                    break
            if values > max_values:
                code = _TOO_MANY_VALUES
                break
    state[0], state[1], state[2], state[3] = in_string, escaped, depth, values
    return code, where


def warm_up() -> None:
    """Compile the scan (or load it from numba's cache) before the first robot posts."""
    JsonBounds((1,), 1).feed(b"[]")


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
    strings found by their unescaped quotes (a backslash in a string escapes the byte
    after it). The scan is exact on any valid JSON prefix, and refuses at the first
    byte that passes a bound; where the text stops being JSON, the parser that runs
    afterwards refuses it at that point, having built no more than the prefix the scan
    counted.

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
        self._limits = np.array(self.per_depth, np.int64)
        # Commas so far in the open container at depth 1, 2, …, and _scan's other state:
        # in a string, after an escaping backslash, the depth, the values so far.
        self._commas = np.zeros(len(self.per_depth) + 1, np.int64)
        self._state = np.zeros(4, np.int64)
        self._broken = False  # not JSON from here on: the parser will stop at this point

    @property
    def values(self) -> int:
        """The values counted so far."""
        return int(self._state[3])

    def feed(self, chunk: bytes) -> None:
        if self._broken or not chunk:
            return
        code, k = _scan(
            np.frombuffer(chunk, np.uint8),
            _CLASS,
            self._limits,
            self._commas,
            self._state,
            self.max_values,
        )
        if code == _TOO_DEEP:
            raise InvalidInputError(
                f"the JSON is nested {k} deep; the most this route reads is {len(self.per_depth)}"
            )
        if code == _TOO_MANY:
            limit = self.per_depth[k - 1]
            raise PayloadTooLarge(f"more than {limit} {self.names[k - 1]}; the limit is {limit}")
        if code == _TOO_MANY_VALUES:
            raise PayloadTooLarge(
                f"the JSON holds more than {self.max_values} values (the limit of one body)"
            )
        if code == _NOT_JSON:
            self._broken = True  # more closing brackets than opening ones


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

"""The one place where errors become HTTP status codes.

A database error that escapes a route (the store unreachable, a sign-in on a
read-only database) is a 503 naming the fault, logged once a minute per kind of
fault rather than once per request; any other database error stays a 500 (a bug).
"""

from __future__ import annotations

import logging
import threading
import time
from urllib.parse import quote

from fastapi import FastAPI, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, RedirectResponse, Response
from sqlalchemy.exc import DBAPIError
from sqlalchemy.exc import TimeoutError as PoolTimeout
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from oscl_core.exceptions import (
    InvalidInputError,
    InvalidParameterError,
    OsclError,
    StateError,
    UnknownVertexError,
)

from ..db.faults import classify, sqlite_folder
from ..errors import (
    AuthError,
    Conflict,
    Forbidden,
    Misconfigured,
    NotFound,
    OutcomeUnknown,
    PayloadTooLarge,
    ServiceError,
    Unavailable,
)
from .deps import sign_in_check

__all__ = ["install_error_handlers", "status_of"]

log = logging.getLogger("oscl.api")
FAULT_LOG_INTERVAL_S = 60.0

_STATUS: tuple[tuple[type[Exception], int], ...] = (
    (NotFound, 404),
    (Conflict, 409),
    (AuthError, 401),
    (Forbidden, 403),
    (PayloadTooLarge, 413),
    (Unavailable, 503),
    (OutcomeUnknown, 504),
    (Misconfigured, 500),
    (UnknownVertexError, 404),
    (InvalidInputError, 422),
    (InvalidParameterError, 422),
    (StateError, 409),
)


def status_of(exc: Exception) -> int:
    from ..services.auth import TooManyAttempts

    if isinstance(exc, TooManyAttempts):
        return 429
    for cls, code in _STATUS:
        if isinstance(exc, cls):
            return code
    return 400


def _slash_twin(request: Request) -> str | None:
    """The same path with its trailing slash added or removed, if a route has it.

    Relative (path and query only): Starlette's own redirect builds an absolute URL
    from the request's ``Host`` header, which a client can set to any site.
    """
    path = request.url.path
    if path == "/":
        return None
    twin = path.rstrip("/") if path.endswith("/") else path + "/"
    scope = {**request.scope, "path": twin}
    if not any(r.matches(scope)[0] is not Match.NONE for r in request.app.router.routes):
        return None
    query = request.url.query
    return quote(twin) + (f"?{query}" if query else "")


def install_error_handlers(app: FastAPI) -> None:
    async def handle(request: Request, exc: Exception) -> JSONResponse:
        code = status_of(exc)
        headers = {"WWW-Authenticate": "Bearer"} if code == 401 else None
        if code == 503:
            headers = {"Retry-After": str(getattr(exc, "retry_after", 1))}
        if code == 429:
            headers = {"Retry-After": str(getattr(exc, "retry_after", 60))}
        return JSONResponse({"detail": str(exc)}, status_code=code, headers=headers)

    async def refused_caller(request: Request) -> JSONResponse | None:
        """The 401/403 a protected route owes this caller, or None if it is let in.

        Checked before reporting a body FastAPI could not decode (see
        :func:`deps.sign_in_check`): a caller who may not use the route learns
        nothing of its request schema, and gets the same answer whatever it sent.
        """
        check = sign_in_check(request)
        if check is None:
            return None
        try:
            await run_in_threadpool(check, request)  # may read the store
        except (AuthError, Forbidden) as refused:
            return await handle(request, refused)
        return None

    async def invalid(request: Request, exc: Exception) -> JSONResponse:
        # Without the offending input: it may be huge, or NaN (not representable in JSON).
        assert isinstance(exc, RequestValidationError)
        refused = await refused_caller(request)
        if refused is not None:
            return refused
        errors = [
            {"loc": list(e.get("loc", ())), "msg": e.get("msg", ""), "type": e.get("type", "")}
            for e in exc.errors()
        ]
        return JSONResponse({"detail": errors}, status_code=422)

    warned: dict[str, float] = {}
    lock = threading.Lock()

    async def store_fault(request: Request, exc: Exception) -> JSONResponse:
        svc = getattr(request.app.state, "oscl", None)
        fault = classify(exc, None if svc is None else sqlite_folder(svc.repo.engine))
        if not fault.storage:
            raise exc
        now = time.monotonic()
        with lock:
            last = warned.get(fault.kind)
            due = last is None or now - last >= FAULT_LOG_INTERVAL_S
            if due:
                warned[fault.kind] = now
        if due:
            log.warning(
                "a request failed on the database: %s",
                fault.words,
                extra={"fault": fault.kind, "path": request.url.path},
            )
        return JSONResponse(
            {"detail": fault.describe("the database is unavailable")},
            status_code=503,
            headers={"Retry-After": str(fault.retry_after)},
        )

    async def http_error(request: Request, exc: Exception) -> Response:
        # FastAPI's 400 for a body it cannot read (a broken form) comes this way.
        assert isinstance(exc, StarletteHTTPException)
        if exc.status_code == 404 and "route" not in request.scope:
            twin = _slash_twin(request)
            if twin is not None:
                return RedirectResponse(twin, status_code=307)
        if exc.status_code == 400:
            refused = await refused_caller(request)
            if refused is not None:
                return refused
        return await http_exception_handler(request, exc)

    app.add_exception_handler(RequestValidationError, invalid)
    app.add_exception_handler(StarletteHTTPException, http_error)
    app.add_exception_handler(DBAPIError, store_fault)
    app.add_exception_handler(PoolTimeout, store_fault)
    app.add_exception_handler(ServiceError, handle)
    app.add_exception_handler(OsclError, handle)

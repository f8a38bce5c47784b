"""The one place where errors become HTTP status codes (STYLE 8)."""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

from oscl_core.exceptions import (
    InvalidInputError,
    InvalidParameterError,
    OsclError,
    StateError,
    UnknownVertexError,
)

from ..errors import (
    AuthError,
    Conflict,
    Forbidden,
    NotFound,
    PayloadTooLarge,
    ServiceError,
    Unavailable,
)

__all__ = ["install_error_handlers", "status_of"]

log = logging.getLogger("oscl.api")

_STATUS: tuple[tuple[type[Exception], int], ...] = (
    (NotFound, 404),
    (Conflict, 409),
    (AuthError, 401),
    (Forbidden, 403),
    (PayloadTooLarge, 413),
    (Unavailable, 503),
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


def install_error_handlers(app: FastAPI) -> None:
    async def handle(request: Request, exc: Exception) -> JSONResponse:
        code = status_of(exc)
        headers = {"WWW-Authenticate": "Bearer"} if code == 401 else None
        if code == 503:
            headers = {"Retry-After": "1"}
        if code == 429:
            headers = {"Retry-After": str(getattr(exc, "retry_after", 60))}
        return JSONResponse({"detail": str(exc)}, status_code=code, headers=headers)

    async def invalid(request: Request, exc: Exception) -> JSONResponse:
        # Without the offending input: it may be huge, or NaN (not representable in JSON).
        assert isinstance(exc, RequestValidationError)
        errors = [
            {"loc": list(e.get("loc", ())), "msg": e.get("msg", ""), "type": e.get("type", "")}
            for e in exc.errors()
        ]
        return JSONResponse({"detail": errors}, status_code=422)

    app.add_exception_handler(RequestValidationError, invalid)
    app.add_exception_handler(ServiceError, handle)
    app.add_exception_handler(OsclError, handle)

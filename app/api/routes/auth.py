"""Signing in: bearer tokens for API clients, a session cookie for the browser."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Form, Request, Response
from starlette.concurrency import run_in_threadpool

from ..deps import CSRF_COOKIE, SESSION_COOKIE, Services, SignedIn
from ..schemas import TokenPublic

__all__ = ["router"]

router = APIRouter(prefix="/api/v1/auth", tags=["auth"])

Username = Annotated[str, Form(min_length=1, max_length=100)]
Password = Annotated[str, Form(min_length=1, max_length=1000)]


@router.post("/token")
async def token(username: Username, password: Password, svc: Services) -> TokenPublic:
    """Exchange a supervisor's user name and password for a bearer token."""
    tok, expires, _ = await run_in_threadpool(svc.auth.login, username, password, "bearer")
    return TokenPublic(access_token=tok, expires_at=expires.isoformat())


@router.delete("/token", status_code=204)
def revoke_token(request: Request, svc: Services, who: SignedIn) -> Response:
    """Sign out a bearer token (the one sent with this request)."""
    authz = request.headers.get("authorization", "")
    if authz.lower().startswith("bearer "):
        svc.auth.logout(authz[7:].strip())
    return Response(status_code=204)


@router.post("/session")
async def session(
    username: Username, password: Password, svc: Services, response: Response
) -> dict[str, Any]:
    """Sign a browser in: sets the HttpOnly session cookie and the CSRF cookie.

    Unsafe requests made with the cookie must echo the CSRF token in ``X-CSRF-Token``.
    """
    tok, expires, csrf = await run_in_threadpool(svc.auth.login, username, password, "session")
    secure = svc.settings.cookie_secure
    max_age = int(svc.settings.token_ttl_s)
    response.set_cookie(
        SESSION_COOKIE, tok, max_age=max_age, httponly=True, samesite="strict", secure=secure
    )
    response.set_cookie(CSRF_COOKIE, csrf or "", max_age=max_age, samesite="strict", secure=secure)
    return {"csrf_token": csrf, "expires_at": expires.isoformat()}


@router.delete("/session", status_code=204)
def end_session(request: Request, svc: Services, who: SignedIn) -> Response:
    tok = request.cookies.get(SESSION_COOKIE)
    if tok:
        svc.auth.logout(tok)
    response = Response(status_code=204)
    response.delete_cookie(SESSION_COOKIE)
    response.delete_cookie(CSRF_COOKIE)
    return response


@router.get("/me")
def me(who: SignedIn) -> dict[str, Any]:
    """Who this request is signed in as."""
    return {"kind": who.kind, "id": who.id, "name": who.name, "role": who.role, "via": who.via}

"""Signing in: bearer tokens for API clients, a session cookie for the browser."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Form, Request, Response

from ...errors import Forbidden
from ...security import digest
from ..deps import (
    SESSION_COOKIE,
    Services,
    SignedIn,
    clear_session_cookies,
    client_address,
    from_this_site,
    set_session_cookies,
)
from ..schemas import NAME_PATTERN, TokenPublic

__all__ = ["router"]

router = APIRouter(prefix="/api/v1/auth", tags=["auth"])

# An account name is what ``POST /users`` accepts; a password has no control characters.
Username = Annotated[str, Form(min_length=1, max_length=100, pattern=NAME_PATTERN)]
Password = Annotated[str, Form(min_length=1, max_length=1000, pattern=r"^[^\x00-\x1f\x7f-\x9f]*$")]


@router.post("/token")
async def token(
    request: Request, username: Username, password: Password, svc: Services
) -> TokenPublic:
    """Exchange a supervisor's user name and password for a bearer token."""
    tok, expires, _ = await svc.auth.sign_in(username, password, "bearer", client_address(request))
    return TokenPublic(access_token=tok, expires_at=expires.isoformat())


@router.delete("/token", status_code=204)
def revoke_token(request: Request, svc: Services, who: SignedIn) -> Response:
    """Sign out a bearer token (the one sent with this request); its WebSockets close."""
    authz = request.headers.get("authorization", "")
    if authz.lower().startswith("bearer "):
        tok = authz[7:].strip()
        svc.auth.logout(tok)
        svc.hub.end("signed out", credential=digest(tok))
    return Response(status_code=204)


@router.post("/session")
async def session(
    request: Request, username: Username, password: Password, svc: Services, response: Response
) -> dict[str, Any]:
    """Sign a browser in: sets the HttpOnly session cookie and the CSRF cookie.

    Unsafe requests made with the cookie must echo the CSRF token in ``X-CSRF-Token``.
    A sign-in posted by another site's page is refused (no login CSRF).
    """
    if not from_this_site(request):
        raise Forbidden("a sign-in from another site's page")
    tok, expires, csrf = await svc.auth.sign_in(
        username, password, "session", client_address(request)
    )
    set_session_cookies(request, response, tok, csrf, svc.settings)
    return {"csrf_token": csrf, "expires_at": expires.isoformat()}


@router.delete("/session", status_code=204)
def end_session(request: Request, svc: Services, who: SignedIn) -> Response:
    tok = request.cookies.get(SESSION_COOKIE)
    if tok:
        svc.auth.logout(tok)
        svc.hub.end("signed out", credential=digest(tok))
    response = Response(status_code=204)
    clear_session_cookies(response)
    return response


@router.get("/me")
def me(who: SignedIn) -> dict[str, Any]:
    """Who this request is signed in as."""
    return {"kind": who.kind, "id": who.id, "name": who.name, "role": who.role, "via": who.via}

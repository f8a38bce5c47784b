"""Signing in and out in the browser: ``/login`` and ``/logout``.

The session and CSRF cookies are those of ``POST /api/v1/auth/session``
(:func:`~app.api.deps.set_session_cookies`); signing out is a POST with the CSRF
token, from one of our own pages.
"""

from __future__ import annotations

import re
from typing import Annotated

from fastapi import APIRouter, Form, Request, Response
from fastapi.responses import RedirectResponse

from ..api.deps import (
    SESSION_COOKIE,
    ServiceState,
    clear_session_cookies,
    client_address,
    csrf_matches,
    from_this_site,
    get_services,
    set_session_cookies,
)
from ..api.schemas import NAME_PATTERN
from ..errors import AuthError, Unavailable
from ..security import digest
from ..services.auth import TooManyAttempts
from .shell import CONTROL, PAGE_ROLES, safe_next, show_page, signed_in

__all__ = ["router"]

router = APIRouter(include_in_schema=False)


@router.get("/login")
def login_form(request: Request, next: str | None = None) -> Response:
    who = signed_in(request)
    if who is not None and who.role in PAGE_ROLES:
        return RedirectResponse(safe_next(next), status_code=303)
    return show_page(request, "login.html", None, next=safe_next(next), username="", error=None)


@router.post("/login")
async def login(
    request: Request,
    username: Annotated[str, Form(max_length=100)] = "",
    password: Annotated[str, Form(max_length=1000)] = "",
    next: Annotated[str, Form(max_length=2000)] = "/",
) -> Response:
    """Check the password, set the session and CSRF cookies, go where the user was going."""
    svc: ServiceState = get_services(request)
    target = safe_next(next)
    if not from_this_site(request):
        # Login CSRF: another site's page would sign this browser in as its own account.
        return show_page(
            request,
            "error.html",
            None,
            status_code=403,
            title="Could not sign in",
            message="The form was not sent by this site. Open the sign-in page and try again.",
        )
    problem = None
    if not username.strip() or not password:
        problem = "Enter your user name and password."
    elif not re.fullmatch(NAME_PATTERN, username):
        problem = "A user name has only letters, digits and . _ @ - (user name)."
    elif CONTROL.search(password):
        problem = "A password cannot hold control characters (password)."
    if problem is not None:
        return show_page(
            request,
            "login.html",
            None,
            status_code=422,
            next=target,
            username="" if CONTROL.search(username) else username,
            error=problem,
        )
    try:
        tok, _, csrf = await svc.auth.sign_in(
            username, password, "session", client_address(request)
        )
    except TooManyAttempts as exc:
        return show_page(
            request, "login.html", None, 429, next=target, username=username, error=str(exc)
        )
    except Unavailable as exc:
        return show_page(
            request, "login.html", None, 503, next=target, username=username, error=str(exc)
        )
    except AuthError:
        return show_page(
            request,
            "login.html",
            None,
            status_code=401,
            next=target,
            username=username,
            error="Wrong user name or password.",
        )
    response = RedirectResponse(target, status_code=303)
    set_session_cookies(request, response, tok, csrf, svc.settings)  # as POST /auth/session
    return response


@router.get("/logout")
def logout_form(request: Request) -> Response:
    """A confirmation form: signing out is a POST (with the CSRF token)."""
    who = signed_in(request)
    if who is None:
        return RedirectResponse("/login", status_code=303)
    return show_page(request, "logout.html", who)


@router.post("/logout")
def logout(request: Request, csrf: Annotated[str, Form(max_length=200)] = "") -> Response:
    """Sign out: the form's CSRF token, from one of our own pages.

    The token alone is not enough: a page of this host on another port can read the
    ``oscl_csrf`` cookie (cookies do not keep ports apart) and post it as a form field,
    so the browser's ``Sec-Fetch-Site`` / ``Origin`` must say the form is ours.
    """
    svc = get_services(request)
    token = request.cookies.get(SESSION_COOKIE)
    if token and not from_this_site(request):
        return show_page(
            request,
            "error.html",
            None,
            status_code=403,
            title="Could not sign out",
            message="The form was not sent by this site. Reload and try again.",
        )
    if token:
        try:
            _, csrf_hash = svc.auth.user(token, "session")
        except AuthError:
            csrf_hash = None  # already signed out or expired: just clear the cookies
        else:
            if not csrf_matches(csrf, csrf_hash):
                return show_page(
                    request,
                    "error.html",
                    None,
                    status_code=403,
                    title="Could not sign out",
                    message="The form was stale or not sent by this site. Reload and try again.",
                )
            svc.auth.logout(token)
            svc.hub.end("signed out", credential=digest(token))
    response = RedirectResponse("/login", status_code=303)
    clear_session_cookies(response)
    return response

"""What every page shares: the templates and their filters, who is signed in, the
redirect to the sign-in page, the role check and the page shell itself.

Pages are server-rendered shells (Jinja2, autoescaped); the scripts in ``static/js``
then talk to the REST API and the WebSocket with the session cookie (and the CSRF
token from the ``oscl_csrf`` cookie on unsafe requests). A page request without a
valid session is redirected to ``/login?next=<page>``; pages need the role
``supervisor`` or ``admin`` unless they say otherwise.
"""

from __future__ import annotations

import os
import re
from datetime import UTC
from typing import Any
from urllib.parse import quote

from fastapi import Request, Response
from fastapi.responses import RedirectResponse
from fastapi.templating import Jinja2Templates

from ..api.deps import CSRF_COOKIE, ServiceState, authenticate, get_services
from ..clock import aware, iso
from ..errors import ServiceError
from ..security import Principal
from . import STATIC, TEMPLATES

__all__ = [
    "CONTROL",
    "PAGE_ROLES",
    "guard",
    "safe_next",
    "show_page",
    "signed_in",
    "static_url",
    "stream_choice",
    "templates",
]

templates = Jinja2Templates(directory=TEMPLATES)
_versions: dict[str, str] = {}
PAGE_ROLES = ("supervisor", "admin")
CONTROL = re.compile(r"[\x00-\x1f\x7f-\x9f]")


def static_url(path: str) -> str:
    """``/static/<path>?v=<mtime>``: a new URL when the file changes, so caches never go stale."""
    if path not in _versions:
        try:
            _versions[path] = format(int(os.stat(STATIC / path).st_mtime), "x")
        except OSError:
            _versions[path] = "0"
    return f"/static/{path}?v={_versions[path]}"


templates.env.globals["static"] = static_url


# A stored time in ISO 8601 (app.clock.iso); blank for none.
templates.env.filters["iso"] = lambda t: iso(t) or ""


def _when(t: Any) -> str:
    """A time for people, to the second, in UTC: ``17 Dec 2026, 12:04:31 UTC``.

    The pages' scripts rewrite it in the reader's own time zone (``localTimes`` in
    ``static/js/dom.js``); this is what a page shows before that, or without scripts.
    """
    if t is None:
        return ""
    u = aware(t).astimezone(UTC)  # type: ignore[union-attr]
    return f"{u.day} {u:%b %Y, %H:%M:%S} UTC"


templates.env.filters["when"] = _when


def safe_next(target: str | None) -> str:
    """Only a path on this site (no open redirect through ``next``)."""
    if not target or not target.startswith("/") or target.startswith(("//", "/\\")):
        return "/"
    if CONTROL.search(target):
        return "/"
    return target


def _to_login(request: Request) -> RedirectResponse:
    here = request.url.path + (f"?{request.url.query}" if request.url.query else "")
    return RedirectResponse(f"/login?next={quote(here, safe='/')}", status_code=303)


def signed_in(request: Request) -> Principal | None:
    try:
        return authenticate(request, "GET")
    except ServiceError:
        return None


def stream_choice(svc: ServiceState, stream: str | None) -> tuple[list[str], str | None]:
    """A page's stream selector (archived streams hidden) and the chosen stream, which
    may be an archived one named in the address (it then joins the selector)."""
    streams = svc.repo.stream_names()
    if stream is None or stream in streams:
        return streams, stream
    if stream in svc.repo.stream_names(archived=True):
        return sorted([*streams, stream]), stream
    return streams, None


def guard(request: Request, *roles: str) -> Principal | Response:
    """The signed-in user of a page, or the response that sends them elsewhere."""
    who = signed_in(request)
    if who is None:
        return _to_login(request)
    if who.role not in (roles or PAGE_ROLES):
        return show_page(
            request,
            "error.html",
            who,
            status_code=403,
            title="Not for your role",
            message=f"This page is for {' or '.join(roles or PAGE_ROLES)}; "
            f"you are signed in as {who.role}.",
        )
    return who


def show_page(
    request: Request, name: str, who: Principal | None, status_code: int = 200, **context: Any
) -> Response:
    svc = get_services(request)
    base = {
        "user": who,
        "csrf": request.cookies.get(CSRF_COOKIE, ""),
        "last_event_id": svc.reads.events.last_event_id() if who is not None else 0,
        "path": request.url.path,
    }
    return templates.TemplateResponse(
        request,
        name,
        {**base, **context},
        status_code=status_code,
        headers={"Cache-Control": "no-store"},
    )

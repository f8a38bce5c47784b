"""The page routes: sign-in, labelling, clusters, dashboard, streams, admin.

Pages are server-rendered shells (Jinja2, autoescaped); the scripts in ``static/js``
then talk to the REST API and the WebSocket with the session cookie (and the CSRF
token from the ``oscl_csrf`` cookie on unsafe requests). A page request without a
valid session is redirected to ``/login?next=<page>``; pages need the role
``supervisor`` or ``admin``, and ``/admin`` and ``/streams`` need ``admin``.
"""

from __future__ import annotations

import os
import re
import statistics
from datetime import UTC
from typing import Annotated, Any
from urllib.parse import quote

from fastapi import APIRouter, Form, Request, Response
from fastapi.responses import RedirectResponse
from fastapi.templating import Jinja2Templates

from ..api.deps import (
    CSRF_COOKIE,
    INT64_MAX,
    SESSION_COOKIE,
    ServiceState,
    authenticate,
    clear_session_cookies,
    client_address,
    csrf_matches,
    from_this_site,
    get_services,
    set_session_cookies,
)
from ..api.public import object_views
from ..api.schemas import NAME_PATTERN
from ..api.views_schemas import FAR_RATIO
from ..clock import aware, iso
from ..errors import AuthError, ServiceError, Unavailable
from ..security import Principal, digest
from ..services.auth import TooManyAttempts
from . import STATIC, TEMPLATES

__all__ = ["router", "templates"]

router = APIRouter(include_in_schema=False)
templates = Jinja2Templates(directory=TEMPLATES)
_versions: dict[str, str] = {}
PAGE_ROLES = ("supervisor", "admin")
SORTS = {"size": "largest first", "pending": "most unlabelled first", "recent": "recently grown"}
# A center's own label source: a human answer, the default learner's prediction, or
# none yet (the service's learners give satellites, not centers, propagated labels).
SOURCES = {
    "human": "labelled by a human",
    "predicted": "predicted by the learner",
    "pending": "waiting for an answer",
}
CLUSTERS_PER_PAGE = 50
MEMBERS_PER_PAGE = 100
# The last page whose offset is still a 64-bit integer (the stores' OFFSET).
MAX_PAGE = INT64_MAX // CLUSTERS_PER_PAGE
_CONTROL = re.compile(r"[\x00-\x1f\x7f-\x9f]")


def static_url(path: str) -> str:
    """``/static/<path>?v=<mtime>``: a new URL when the file changes, so caches never go stale."""
    if path not in _versions:
        try:
            _versions[path] = format(int(os.stat(STATIC / path).st_mtime), "x")
        except OSError:
            _versions[path] = "0"
    return f"/static/{path}?v={_versions[path]}"


templates.env.globals["static"] = static_url


def _iso(t: Any) -> str:
    return iso(t) or ""


templates.env.filters["iso"] = _iso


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

# A satellite less similar to its center than FAR_RATIO x the cluster's median is "far"
# (the label card's rule); "close" is at least the median.


def closeness(similarity: float | None, median: float | None) -> str | None:
    """A satellite's similarity to its center in words, against its cluster's median.

    >>> [closeness(s, 0.02) for s in (0.03, 0.02, 0.015, 0.0099, None)]
    ['close', 'close', 'farther than most', 'far', None]
    """
    if similarity is None or median is None:
        return None
    if similarity >= median:
        return "close"
    return "far" if similarity < FAR_RATIO * median else "farther than most"


def _safe_next(target: str | None) -> str:
    """Only a path on this site (no open redirect through ``next``)."""
    if not target or not target.startswith("/") or target.startswith(("//", "/\\")):
        return "/"
    if _CONTROL.search(target):
        return "/"
    return target


def _to_login(request: Request) -> RedirectResponse:
    here = request.url.path + (f"?{request.url.query}" if request.url.query else "")
    return RedirectResponse(f"/login?next={quote(here, safe='/')}", status_code=303)


def _signed_in(request: Request) -> Principal | None:
    try:
        return authenticate(request, "GET")
    except ServiceError:
        return None


def _stream_choice(svc: ServiceState, stream: str | None) -> tuple[list[str], str | None]:
    """A page's stream selector (archived streams hidden) and the chosen stream, which
    may be an archived one named in the address (it then joins the selector)."""
    streams = svc.repo.stream_names()
    if stream is None or stream in streams:
        return streams, stream
    if stream in svc.repo.stream_names(archived=True):
        return sorted([*streams, stream]), stream
    return streams, None


def _guard(request: Request, *roles: str) -> Principal | Response:
    """The signed-in user of a page, or the response that sends them elsewhere."""
    who = _signed_in(request)
    if who is None:
        return _to_login(request)
    if who.role not in (roles or PAGE_ROLES):
        return _page(
            request,
            "error.html",
            who,
            status_code=403,
            title="Not for your role",
            message=f"This page is for {' or '.join(roles or PAGE_ROLES)}; "
            f"you are signed in as {who.role}.",
        )
    return who


def _page(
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


# ------------------------------------------------------------------ sign in
@router.get("/login")
def login_form(request: Request, next: str | None = None) -> Response:
    who = _signed_in(request)
    if who is not None and who.role in PAGE_ROLES:
        return RedirectResponse(_safe_next(next), status_code=303)
    return _page(request, "login.html", None, next=_safe_next(next), username="", error=None)


@router.post("/login")
async def login(
    request: Request,
    username: Annotated[str, Form(max_length=100)] = "",
    password: Annotated[str, Form(max_length=1000)] = "",
    next: Annotated[str, Form(max_length=2000)] = "/",
) -> Response:
    """Check the password, set the session and CSRF cookies, go where the user was going."""
    svc: ServiceState = get_services(request)
    target = _safe_next(next)
    if not from_this_site(request):
        # Login CSRF: another site's page would sign this browser in as its own account.
        return _page(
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
    elif _CONTROL.search(password):
        problem = "A password cannot hold control characters (password)."
    if problem is not None:
        return _page(
            request,
            "login.html",
            None,
            status_code=422,
            next=target,
            username="" if _CONTROL.search(username) else username,
            error=problem,
        )
    try:
        tok, _, csrf = await svc.auth.sign_in(
            username, password, "session", client_address(request)
        )
    except TooManyAttempts as exc:
        return _page(
            request, "login.html", None, 429, next=target, username=username, error=str(exc)
        )
    except Unavailable as exc:
        return _page(
            request, "login.html", None, 503, next=target, username=username, error=str(exc)
        )
    except AuthError:
        return _page(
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
    who = _signed_in(request)
    if who is None:
        return RedirectResponse("/login", status_code=303)
    return _page(request, "logout.html", who)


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
        return _page(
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
                return _page(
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


# ------------------------------------------------------------------- pages
@router.get("/")
def label_page(request: Request, stream: str | None = None) -> Response:
    """Label the most valuable pending query; the next one is prefetched."""
    who = _guard(request)
    if isinstance(who, Response):
        return who
    svc = get_services(request)
    streams, chosen = _stream_choice(svc, stream)
    _, pending = svc.reads.queries.list_queries(status="pending", stream=chosen, limit=1, offset=0)
    boot = {
        "stream": chosen,
        "labels": [{"label": lab, "count": n} for lab, n in svc.reads.objects.known_labels(chosen)],
        "user": who.name,
        "pending": pending,
    }
    return _page(request, "label.html", who, streams=streams, stream=boot["stream"], boot=boot)


@router.get("/clusters")
def clusters_page(
    request: Request,
    sort: str = "size",
    label_source: str = "",
    stream: str = "",
    page: int = 1,
) -> Response:
    """Browse clusters by size and label source."""
    who = _guard(request)
    if isinstance(who, Response):
        return who
    svc = get_services(request)
    sort = sort if sort in SORTS else "size"
    source = label_source if label_source in SOURCES else None
    streams, chosen = _stream_choice(svc, stream)
    page = min(max(page, 1), MAX_PAGE)  # a page beyond the last shows none
    rows, total = svc.reads.clusters.list_clusters(
        stream=chosen,
        label_source=source,
        sort=sort,
        limit=CLUSTERS_PER_PAGE,
        offset=(page - 1) * CLUSTERS_PER_PAGE,
    )
    pages = max(1, -(-total // CLUSTERS_PER_PAGE))
    return _page(
        request,
        "clusters.html",
        who,
        rows=rows,
        total=total,
        page=min(page, pages),
        pages=pages,
        sort=sort,
        sorts=SORTS,
        label_source=source or "",
        sources=SOURCES,
        streams=streams,
        stream=chosen or "",
    )


@router.get("/clusters/{center_id}")
def cluster_page(request: Request, center_id: int) -> Response:
    """One cluster: its center, its members, relabelling (a human correction)."""
    who = _guard(request)
    if isinstance(who, Response):
        return who
    svc = get_services(request)
    # Ids are 64-bit in both stores; a larger number names nothing (and cannot be bound).
    objects, clusters = svc.reads.objects, svc.reads.clusters
    row = objects.get_object(center_id) if -(2**63) <= center_id < 2**63 else None
    if row is None:
        return _page(
            request,
            "error.html",
            who,
            status_code=404,
            title="No such cluster",
            message=f"There is no object {center_id}.",
        )
    if row["role"] != 1:
        # A satellite's id: show the cluster it belongs to, scrolled to it.
        return RedirectResponse(f"/clusters/{row['center_id']}#object-{center_id}", status_code=303)
    media = objects.media_names(center_id)
    # The center, then one satellite more than a page: is there a next page?
    satellites = objects.cluster_members(center_id, MEMBERS_PER_PAGE + 2)[1:]
    has_more = len(satellites) > MEMBERS_PER_PAGE
    satellites = satellites[:MEMBERS_PER_PAGE]
    counts = clusters.cluster_counts(center_id)
    sims = dict(clusters.satellites_by_similarity(center_id))
    similarity = {k: (1.0 / v if v else None) for k, v in sims.items()}
    known = sorted(x for x in similarity.values() if x is not None)
    median = statistics.median(known) if known else None
    data = {
        "center": center_id,
        "has_more": has_more,
        "after": satellites[-1]["id"] if satellites else 0,
    }
    return _page(
        request,
        "cluster.html",
        who,
        center=row,
        views=object_views(center_id, row["kind"], media),
        satellites=satellites,
        similarity=similarity,
        median_similarity=median,
        closeness=closeness,
        counts=counts,
        size=sum(counts.values()),
        history=objects.answers_of(center_id),
        data=data,
    )


@router.get("/dashboard")
def dashboard_page(request: Request, stream: str = "") -> Response:
    """How the stream and the labelling go: rates, queue, label sources, quality; of
    every stream, or of ``?stream=`` only (an unknown name shows them all)."""
    who = _guard(request)
    if isinstance(who, Response):
        return who
    svc = get_services(request)
    streams, chosen = _stream_choice(svc, stream)
    return _page(
        request,
        "dashboard.html",
        who,
        stats=svc.reads.streams.stats(chosen),
        streams=streams,
        stream=chosen or "",
    )


@router.get("/streams")
def streams_page(request: Request, stream: str = "") -> Response:
    """Streams and their label sets (admins only): create, archive, edit, rename, merge."""
    who = _guard(request, "admin")
    if isinstance(who, Response):
        return who
    svc = get_services(request)
    names = {r["name"] for r in svc.repo.streams()}
    # (Not ``stream`` in the context: the base template would make the page's live
    # connection listen to that stream only, and this page lists them all.)
    page_data = {"selected": stream if stream in names else None}
    return _page(request, "streams.html", who, page_data=page_data)


@router.get("/admin")
def admin_page(request: Request) -> Response:
    """Supervisors' accounts and robots' API keys (admins only)."""
    who = _guard(request, "admin")
    if isinstance(who, Response):
        return who
    svc = get_services(request)
    accounts = svc.accounts
    return _page(request, "admin.html", who, users=accounts.list_users(), keys=accounts.list_keys())

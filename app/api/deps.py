"""The dependency vocabulary of the routes: the app's services and who is calling.

The long-lived objects are built once in the lifespan (:mod:`app.main`) and kept on
``app.state.oscl`` (:class:`ServiceState`); a route names the ones it uses as
``Annotated`` parameters (``Services``, ``ObjectsDB``, ``AccountsDB``, ...). The
session and CSRF cookies are set, cleared and checked here only.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Any
from urllib.parse import urlsplit

from fastapi import Depends, Path, Query, Request, Response
from starlette.requests import HTTPConnection

from ..db.accounts import Accounts
from ..db.engine import Checkpointer
from ..db.reads import ClusterReads, EventReads, ObjectReads, QueryReads, Reads, StreamReads
from ..db.repository import Repository
from ..errors import AuthError, Forbidden, NotFound
from ..security import Principal, digest, same_digest
from ..services.auth import AuthService
from ..services.features import FeatureService
from ..services.forward import Forwarder
from ..services.notifier import Hub
from ..services.remote import RemoteFeatureService
from ..services.writer import Writer
from ..settings import Settings
from ..web.pictures import Pictures
from ..web.timeline import Timelines
from .schemas import STREAM_PATTERN

__all__ = [
    "CSRF_COOKIE",
    "INT64_MAX",
    "SESSION_COOKIE",
    "AccountsDB",
    "Admin",
    "ClustersDB",
    "EventsDB",
    "ObjectsDB",
    "PathId",
    "QueriesDB",
    "Robot",
    "ServiceState",
    "Services",
    "SignedIn",
    "StreamFilter",
    "StreamsDB",
    "Supervisor",
    "authenticate",
    "clear_session_cookies",
    "client_address",
    "credential_digest",
    "csrf_matches",
    "from_this_site",
    "get_services",
    "is_https",
    "known_stream",
    "may_post",
    "one_stream",
    "read_streams",
    "set_session_cookies",
    "sign_in_check",
    "visible",
    "visible_stream",
]

SESSION_COOKIE = "oscl_session"
CSRF_COOKIE = "oscl_csrf"
CSRF_HEADER = "x-csrf-token"
_SAFE = {"GET", "HEAD", "OPTIONS"}

# Ids and cursors are 64-bit signed integers in both stores (SQLite INTEGER, PostgreSQL
# BIGINT): a larger number names nothing, and SQLite's driver cannot even bind it (an
# OverflowError, a 500), so it is refused at the door with a 422.
INT64_MAX = 2**63 - 1
PathId = Annotated[int, Path(ge=-INT64_MAX - 1, le=INT64_MAX)]
# A stream filter is a stream name or nothing: a NUL or any other odd character is a 422
# naming the parameter (PostgreSQL cannot even bind a NUL: a 500 before).
StreamFilter = Annotated[
    str | None, Query(pattern=STREAM_PATTERN, description="only this stream's")
]


@dataclass
class ServiceState:
    """The long-lived objects built in the lifespan and kept on ``app.state.oscl``."""

    settings: Settings
    repo: Repository  # the writer's persistence
    reads: Reads
    accounts: Accounts
    auth: AuthService
    writer: Writer | Forwarder  # Forwarder: the api and writer roles
    features: FeatureService | RemoteFeatureService
    hub: Hub
    pictures: Pictures
    timelines: Timelines
    checkpointer: Checkpointer | None = None  # SQLite only


def get_services(conn: HTTPConnection) -> ServiceState:
    state: ServiceState = conn.app.state.oscl
    return state


async def _services(conn: HTTPConnection) -> ServiceState:
    # A coroutine: FastAPI runs a plain function dependency in the thread pool, and
    # that hop (a GIL hand-over each way) was most of a fast refusal's time under load.
    return get_services(conn)


Services = Annotated[ServiceState, Depends(_services)]


# The store's reads, by concern (coroutines, as ``_services``).
async def _objects(conn: HTTPConnection) -> ObjectReads:
    return get_services(conn).reads.objects


async def _queries(conn: HTTPConnection) -> QueryReads:
    return get_services(conn).reads.queries


async def _clusters(conn: HTTPConnection) -> ClusterReads:
    return get_services(conn).reads.clusters


async def _events(conn: HTTPConnection) -> EventReads:
    return get_services(conn).reads.events


async def _streams(conn: HTTPConnection) -> StreamReads:
    return get_services(conn).reads.streams


async def _accounts(conn: HTTPConnection) -> Accounts:
    return get_services(conn).accounts


ObjectsDB = Annotated[ObjectReads, Depends(_objects)]
QueriesDB = Annotated[QueryReads, Depends(_queries)]
ClustersDB = Annotated[ClusterReads, Depends(_clusters)]
EventsDB = Annotated[EventReads, Depends(_events)]
StreamsDB = Annotated[StreamReads, Depends(_streams)]
AccountsDB = Annotated[Accounts, Depends(_accounts)]


def known_stream(svc: ServiceState, name: str | None) -> None:
    """404 unless ``name`` (when given) names a stream, archived or not."""
    if name is not None and name not in svc.writer.stream_names():
        raise NotFound(f"no stream {name!r}")


# A robot key may be scoped to streams (``Principal.streams``): it posts to those only
# (403 naming them) and reads only theirs. Outside its scope a stream or an object is
# answered as if it did not exist (404), so ids and names do not leak existence.
def may_post(who: Principal, stream: str, at: str = "") -> None:
    """403 unless ``who`` may post to ``stream`` (any stream for an unscoped caller)."""
    if who.streams is not None and stream not in who.streams:
        scope = ", ".join(repr(s) for s in who.streams)
        raise Forbidden(
            f"{at}this API key may post to stream(s) {scope} only, not to stream {stream!r}"
        )


def visible_stream(who: Principal, name: str | None) -> None:
    """404 for a stream outside a scoped key's streams, as for one that does not exist."""
    if name is not None and who.streams is not None and name not in who.streams:
        raise NotFound(f"no stream {name!r}")


def read_streams(who: Principal, stream: str | None) -> tuple[str, ...] | None:
    """What a listing may show: ``stream`` (404 outside the key's scope), else the key's
    streams; None: every stream."""
    visible_stream(who, stream)
    return (stream,) if stream is not None else who.streams


def one_stream(who: Principal, stream: str | None) -> str | None:
    """The stream a summary (counts, timeline) covers: ``stream`` (404 outside the key's
    scope), else a scoped key's one stream; a key scoped to several must name one (403)."""
    scope = read_streams(who, stream)
    if scope is None or len(scope) == 1:
        return None if scope is None else scope[0]
    names = ", ".join(repr(s) for s in scope)
    raise Forbidden(f"this API key reads stream(s) {names} only: name one with ?stream=")


def visible(who: Principal, row: dict[str, Any] | None, what: str) -> dict[str, Any]:
    """An object's row, or 404 if there is none or it is outside the key's streams."""
    if row is None or (who.streams is not None and row["stream"] not in who.streams):
        raise NotFound(f"no {what}")
    return row


def client_address(conn: HTTPConnection) -> str | None:
    """The caller's address (a trusted proxy's ``X-Forwarded-For`` is applied in app.main)."""
    return conn.client.host if conn.client else None


def is_https(conn: HTTPConnection) -> bool:
    """Whether the request came over TLS (to us, or to a trusted proxy that says so)."""
    return conn.url.scheme in ("https", "wss")


def from_this_site(conn: HTTPConnection) -> bool:
    """Whether a browser says the request comes from one of our own pages.

    ``Sec-Fetch-Site`` when the browser sends it (``same-origin``, or ``none`` for what
    the user typed), else ``Origin`` against ``Host``: a page of another site — or of
    this host on another port, which may read our cookies — is refused. A request with
    neither header is not from a modern browser's page and is let through.
    """
    site = conn.headers.get("sec-fetch-site")
    if site is not None:
        return site in ("same-origin", "none")
    origin = conn.headers.get("origin")
    if origin is None:
        return True
    return urlsplit(origin).netloc == conn.headers.get("host", "")


def credential_digest(conn: HTTPConnection) -> str | None:
    """The digest of the token or session this request signed in with (None for a key)."""
    if conn.headers.get("x-api-key"):
        return None
    scheme, _, token = (conn.headers.get("authorization") or "").partition(" ")
    if scheme.lower() == "bearer" and token.strip():
        return digest(token.strip())
    session = conn.cookies.get(SESSION_COOKIE)
    return digest(session) if session else None


def csrf_matches(sent: str | None, csrf_hash: str | None) -> bool:
    """Whether ``sent`` is the CSRF token of the session whose stored hash is ``csrf_hash``."""
    return bool(csrf_hash and sent and same_digest(sent, csrf_hash))


def set_session_cookies(
    conn: HTTPConnection, response: Response, token: str, csrf: str | None, settings: Settings
) -> None:
    """The HttpOnly session cookie and the CSRF cookie, ``Secure`` over HTTPS."""
    secure = settings.cookie_secure or is_https(conn)
    max_age = int(settings.token_ttl_s)
    response.set_cookie(
        SESSION_COOKIE, token, max_age=max_age, httponly=True, samesite="strict", secure=secure
    )
    response.set_cookie(CSRF_COOKIE, csrf or "", max_age=max_age, samesite="strict", secure=secure)


def clear_session_cookies(response: Response) -> None:
    response.delete_cookie(SESSION_COOKIE)
    response.delete_cookie(CSRF_COOKIE)


def authenticate(conn: HTTPConnection, method: str) -> Principal:
    """The caller of a request or WebSocket handshake; raises :class:`AuthError`.

    Robots send ``X-API-Key``; supervisors ``Authorization: Bearer``; browsers the
    session cookie, with the CSRF token in ``X-CSRF-Token`` on unsafe methods (only
    there: never from a form field, which a page of a neighbouring port could post),
    from one of our own pages (:func:`from_this_site`).
    """
    svc = get_services(conn)
    key = conn.headers.get("x-api-key")
    if key:
        return svc.auth.robot(key)
    authz = conn.headers.get("authorization")
    if authz:
        scheme, _, token = authz.partition(" ")
        if scheme.lower() != "bearer" or not token.strip():
            raise AuthError("the Authorization header must be 'Bearer <token>'")
        return svc.auth.user(token.strip(), "bearer")[0]
    session = conn.cookies.get(SESSION_COOKIE)
    if session:
        principal, csrf_hash = svc.auth.user(session, "session")
        if method not in _SAFE:
            if not from_this_site(conn):
                raise Forbidden("a cookie-authenticated request from another site's page")
            if not csrf_matches(conn.headers.get(CSRF_HEADER), csrf_hash):
                raise Forbidden("missing or wrong X-CSRF-Token for a cookie-authenticated request")
        return principal
    raise AuthError("sign in: send X-API-Key (robots) or Authorization: Bearer (supervisors)")


# The dependencies made by require(): a route that uses one is for signed-in callers.
_SIGN_IN: set[Callable[..., Any]] = set()


def require(*roles: str) -> Callable[[Request], Principal]:
    def dependency(request: Request) -> Principal:
        principal = authenticate(request, request.method)
        if principal.role not in roles:
            raise Forbidden(
                f"this route is for {' or '.join(roles)}; you are signed in as {principal.role}"
            )
        return principal

    _SIGN_IN.add(dependency)
    return dependency


def sign_in_check(conn: HTTPConnection) -> Callable[[Request], Principal] | None:
    """The :func:`require` dependency of the route this request matched, if it has one.

    For the error handlers: FastAPI decodes a declared body before it runs the
    route's dependencies, so without this check a body it cannot parse would get
    a 400/422 before the caller's credentials and role are looked at.
    """
    dependant = getattr(conn.scope.get("route"), "dependant", None)
    stack = [dependant] if dependant is not None else []
    while stack:
        d = stack.pop()
        if d.call in _SIGN_IN:
            check: Callable[[Request], Principal] = d.call
            return check
        stack.extend(d.dependencies)
    return None


SignedIn = Annotated[Principal, Depends(require("admin", "supervisor", "robot"))]
Robot = Annotated[Principal, Depends(require("robot", "admin"))]
Supervisor = Annotated[Principal, Depends(require("supervisor", "admin"))]
Admin = Annotated[Principal, Depends(require("admin"))]

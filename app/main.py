"""The FastAPI application: ``create_app(settings)`` builds it; the lifespan owns its state.

Start-up migrates the database (Alembic), builds the long-lived state once (the
writer's repository, the store's reads and the accounts, the auth service, the push
hub, the feature service, the picture cache and the timelines: ``app.state.oscl``,
:class:`~app.api.deps.ServiceState`), loads every stream's graph (no insertion is
re-run) and starts the single writer. Shutdown lets the writer finish what was queued.

That is role ``all``. The writer and api roles (PostgreSQL, ``settings.role``) build
the same state without loading any graph: ``ServiceState.writer`` is a
:class:`~app.services.forward.Forwarder` that sends each write through the store's inbox
to its stream's owner, and a writer process also runs a
:class:`~app.services.owner.StreamOwner`, which claims streams by lease and applies them.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import TYPE_CHECKING, Any

from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles
from starlette.types import ASGIApp, Message, Receive, Scope, Send
from uvicorn.middleware.proxy_headers import ProxyHeadersMiddleware

from .api.bodies import BodyLimit, warm_up
from .api.deps import ServiceState
from .api.docs import install_docs
from .api.errors import install_error_handlers
from .api.routes import ROUTERS
from .db.accounts import Accounts
from .db.engine import Checkpointer, make_engine, migrate
from .db.ownership import Ownership, migration_lock
from .db.reads import Reads
from .db.repository import Repository
from .logs import configure_logging
from .services.auth import AuthService
from .services.features import FeatureService
from .services.notifier import Hub
from .services.relay import Relay
from .services.remote import RemoteFeatureService
from .services.writer import Writer
from .settings import Settings, get_settings
from .web import STATIC, pages, signin
from .web.headers import SecurityHeaders
from .web.pictures import Pictures
from .web.timeline import Timelines

if TYPE_CHECKING:
    from sqlalchemy.engine import Engine

    from .services.forward import Forwarder

__all__ = ["create_app"]

log = logging.getLogger("oscl.app")


class AccessLog:
    """One structured log line per request, and ``X-Content-Type-Options`` on every response.

    A plain ASGI middleware: Starlette's ``BaseHTTPMiddleware`` costs a task per request.
    """

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        status = 500

        async def sending(msg: Message) -> None:
            nonlocal status
            if msg["type"] == "http.response.start":
                status = msg["status"]
                msg["headers"] = [*msg.get("headers", []), (b"x-content-type-options", b"nosniff")]
            await send(msg)

        try:
            await self.app(scope, receive, sending)
        finally:
            if log.isEnabledFor(logging.INFO):
                log.info(
                    "request",
                    extra={
                        "method": scope["method"],
                        "path": scope["path"],
                        "status": status,
                        "ms": round((time.perf_counter() - t0) * 1000, 2),
                    },
                )


def create_app(settings: Settings | None = None, ownership: Ownership | None = None) -> FastAPI:
    """The application; its lifespan owns the store (``ownership``: one taken already,
    which ``oscl serve`` does to refuse a second server with one line)."""
    settings = settings or get_settings()
    configure_logging(settings.log_level, settings.log_format)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        # The store is this process's before it is migrated or loaded: a second
        # server on it stops here (NotOwner), and one that was taken over is fenced.
        owner = ownership or Ownership(settings.url, shared=settings.role != "all")
        owner.acquire()
        try:
            serving = _serving if settings.role == "all" else _serving_role
            async with serving(app, owner):
                yield
        finally:
            if ownership is None:
                owner.release()

    @asynccontextmanager
    async def _serving(app: FastAPI, owner: Ownership) -> AsyncIterator[None]:
        engine = make_engine(
            settings.url, sqlite_synchronous=settings.sqlite_synchronous, auto_checkpoint=False
        )
        migrate(engine)
        checkpointer = Checkpointer(engine) if settings.is_sqlite else None
        if checkpointer is not None:
            checkpointer.start()
        repo = Repository(engine, epoch=owner.claim(engine))
        hub = Hub(asyncio.get_running_loop(), settings.ws_queue)
        writer = Writer(repo, settings, publish=hub.publish_threadsafe)
        writer.load()
        writer.start()
        log.info(
            "graph loaded",
            extra={"streams": len(writer.stream_names()), "load_s": round(writer.loaded_s, 3)},
        )
        state = _state(settings, engine, repo, writer, hub, checkpointer)
        app.state.oscl = state
        try:
            yield
        finally:
            writer.stop()
            state.features.close()
            if checkpointer is not None:
                checkpointer.stop()
            engine.dispose()

    @asynccontextmanager
    async def _serving_role(app: FastAPI, owner: Ownership) -> AsyncIterator[None]:
        # --role writer / api (PostgreSQL): app.services.owner, app.services.forward.
        from .services.forward import Forwarder
        from .services.owner import LeasedRepository, StreamOwner

        engine = make_engine(settings.url)
        if settings.role == "writer":
            # A writer stopped inside a transaction would hold its leases' rows, and so
            # block their takeover, forever: the server ends such a session.
            _idle_in_transaction_timeout(engine, settings.stream_lease_s)
        with migration_lock(settings.url):
            migrate(engine)
        repo = LeasedRepository(engine)
        hub = Hub(asyncio.get_running_loop(), settings.ws_queue)
        # The hub of every process of a fleet is fed from the store's event log, in id
        # order, whoever committed the events (app.services.relay); a writer's own events
        # come that way too, so that its clients see the one order of every stream.
        relay = Relay(engine, hub.publish_threadsafe)
        relay.start()
        stream_owner: StreamOwner | None = None
        if settings.role == "writer":
            owner.claim(engine)  # fences a role-all process that lost its lock unawares
            stream_owner = StreamOwner(repo, settings)
            stream_owner.start()
        forwarder = Forwarder(engine, settings, owner=stream_owner)
        forwarder.start()
        log.info("serving", extra={"role": settings.role})
        state = _state(settings, engine, repo, forwarder, hub)
        app.state.oscl = state
        try:
            yield
        finally:
            forwarder.stop()
            if stream_owner is not None:
                stream_owner.stop()
            relay.stop()
            state.features.close()
            engine.dispose()

    app = FastAPI(
        title="oscl",
        version="0.1.0",
        summary="Label a live stream of 3D objects by asking only about exemplars",
        lifespan=lifespan,
        docs_url=None,  # served by install_docs with local assets
        redoc_url=None,
        # Starlette's own redirect names the request's Host header in Location; the
        # error handlers redirect a path's slash twin with a relative Location instead.
        redirect_slashes=False,
    )
    install_docs(app)
    install_error_handlers(app)
    for router in (*ROUTERS, signin.router, pages.router):
        app.include_router(router)
    # check_dir=False: a deployment without the UI's assets still serves the API.
    app.mount("/static", StaticFiles(directory=STATIC, check_dir=False), name="static")

    app.add_middleware(SecurityHeaders)

    app.add_middleware(BodyLimit, large=settings.max_body_bytes, small=settings.small_body_bytes)
    app.add_middleware(AccessLog)
    if settings.proxies:
        # Outermost: the client address and scheme are the proxy's word only when the
        # connection comes from one of the trusted proxies (`oscl serve` turns uvicorn's
        # own handling off, which would trust 127.0.0.1 by default).
        app.add_middleware(ProxyHeadersMiddleware, trusted_hosts=settings.proxies)
    return app


def _state(
    settings: Settings,
    engine: Engine,
    repo: Repository,
    writer: Writer | Forwarder,
    hub: Hub,
    checkpointer: Checkpointer | None = None,
) -> ServiceState:
    """What every role serves from: accounts (the dev account in --dev), features (local
    or the worker pool), reads; and the kernels compiled off the start-up path, where
    the first robot body would otherwise wait for them."""
    accounts = Accounts(engine)
    auth_service = AuthService(accounts, settings)
    if settings.dev:
        log.warning("development mode: account dev/dev and robot key oscl-dev-key exist")
        auth_service.ensure_dev()
    threading.Thread(target=warm_up, name="oscl-warm-up", daemon=True).start()
    features: FeatureService | RemoteFeatureService = (
        RemoteFeatureService(settings) if settings.broker_url else FeatureService(settings)
    )
    return ServiceState(
        settings=settings,
        repo=repo,
        reads=Reads.of(engine),
        accounts=accounts,
        auth=auth_service,
        writer=writer,
        features=features,
        hub=hub,
        pictures=Pictures(),
        timelines=Timelines(),
        checkpointer=checkpointer,
    )


def _idle_in_transaction_timeout(engine: Any, seconds: float) -> None:
    """Every connection of ``engine`` ends a transaction left idle longer than ``seconds``."""
    from sqlalchemy import event

    ms = max(1000, int(seconds * 1000))

    @event.listens_for(engine, "connect")
    def _timeout(dbapi_conn: Any, _record: Any) -> None:
        cur = dbapi_conn.cursor()
        cur.execute(f"SET idle_in_transaction_session_timeout = {ms}")
        cur.close()
        dbapi_conn.commit()


def app_factory() -> Any:
    """For ``uvicorn --factory app.main:app_factory`` (settings from the environment)."""
    return create_app()

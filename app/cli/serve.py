"""``oscl serve``: the labelling service on a socket bound before anything slow is loaded."""

from __future__ import annotations

import argparse
import errno
import sys
from typing import Any

from .common import add_data_dir_argument, service_settings

__all__ = ["add_commands"]


def _listen(host: str, port: int) -> Any:
    """A socket bound to ``host:port`` (uvicorn listens on it), or None after one error line.

    Bound before anything is loaded: a busy port is said at once, not after the
    store is migrated and every stream's graph read.
    """
    import socket

    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        why = "is in use" if exc.errno == errno.EADDRINUSE else f"cannot be bound ({exc.strerror})"
        print(f"oscl: error: cannot serve: {host}:{port} {why}", file=sys.stderr)
        return None
    sock.set_inheritable(True)
    return sock


def _cmd_serve(args: argparse.Namespace) -> int:
    sock = _listen(args.host, args.port)  # first: before the slow imports and the store
    if sock is None:
        return 1
    import signal

    import uvicorn
    from pydantic import ValidationError

    from app.main import create_app

    extra: dict[str, Any] = {}
    if args.dev:
        extra["dev"] = True
    if args.role is not None:
        extra["role"] = args.role
    try:
        settings = service_settings(args, **extra)
    except ValidationError as exc:
        sock.close()
        why = "; ".join(str(e["msg"]).removeprefix("Value error, ") for e in exc.errors())
        print(f"oscl: error: cannot serve: {why}", file=sys.stderr)
        return 2
    # A store that another oscl serve owns, or that cannot take writes (full, read-only,
    # unreachable), stops the start-up here with one line naming the cause, not with a
    # traceback from the lifespan. The ownership is held until the process exits.
    from contextlib import nullcontext

    from app.db.engine import check_store
    from app.db.ownership import Ownership, migration_lock
    from app.errors import Unavailable

    # The writer and api roles share the store (app.db.ownership); role all owns it.
    ownership = Ownership(settings.url, shared=settings.role != "all")
    try:
        ownership.acquire()
        # Processes of the writer and api roles that start at once migrate one by one.
        with nullcontext() if settings.role == "all" else migration_lock(settings.url):
            check_store(settings.url, sqlite_synchronous=settings.sqlite_synchronous)
    except Unavailable as exc:
        ownership.release()
        sock.close()
        print(f"oscl: error: cannot serve: {exc}", file=sys.stderr)
        return 1
    app = create_app(settings, ownership)
    role = "" if settings.role == "all" else f", role {settings.role}"
    print(
        f"oscl serving on http://{args.host}:{args.port} (store: {settings.url}{role})",
        file=sys.stderr,
    )
    # One process: the clusterer of a stream has one writer (see app.services.writer),
    # and the store one owner (app.db.ownership).
    # A long keep-alive: a robot posting every few seconds keeps its connection, and the
    # race of a client reusing a connection the server is closing becomes rare.
    config = uvicorn.Config(
        app,
        host=args.host,
        port=args.port,
        log_level="warning",
        access_log=False,
        timeout_keep_alive=75,
        # Forwarded headers are believed only from OSCL_TRUSTED_PROXIES (app.main),
        # not from uvicorn's default of 127.0.0.1.
        proxy_headers=False,
    )

    class Server(uvicorn.Server):
        def handle_exit(self, sig: int, frame: Any) -> None:
            if not self.should_exit:  # a second Ctrl-C forces the exit, said by uvicorn
                name = signal.Signals(sig).name
                print(f"oscl: {name} received, shutting down", file=sys.stderr, flush=True)
            super().handle_exit(sig, frame)

        async def shutdown(self, sockets: list[Any] | None = None) -> None:
            await super().shutdown(sockets)
            # uvicorn then re-raises the signal: this process ends without unwinding.
            print("oscl: stopped", file=sys.stderr, flush=True)

    try:
        Server(config).run(sockets=[sock])
    finally:
        sock.close()
        ownership.release()
    return 0


def add_commands(sub: Any) -> None:
    """Add ``serve`` to the ``oscl`` subcommands."""
    p = sub.add_parser(
        "serve",
        help="run the labelling service",
        description="Run the labelling service (REST, WebSocket, OpenAPI at /docs). "
        "Settings come from OSCL_* environment variables (see the README).",
    )
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    add_data_dir_argument(p)
    p.add_argument(
        "--dev",
        action="store_true",
        help="development mode: creates the admin dev/dev and the robot key oscl-dev-key",
    )
    p.add_argument(
        "--role",
        choices=("all", "api", "writer"),
        default=None,
        help="all: the whole service in this one process (the default, $OSCL_ROLE); "
        "with PostgreSQL also api (stateless: auth, reads, pages, WebSocket; writes are "
        "forwarded to their stream's owner) or writer (owns streams by leases)",
    )
    p.set_defaults(func=_cmd_serve)

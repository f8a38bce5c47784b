"""What the multi-process suites share (roles, fan-out): start a fleet, read its store."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

import httpx

if TYPE_CHECKING:
    from .conftest import Backend, LiveServer

START_S = 300.0  # several processes importing at once on a shared 2-core machine


def start_all(*servers: LiveServer) -> None:
    """Start the processes at once (they migrate one by one), then wait until each answers
    ``/healthz``: on a loaded machine one start takes tens of seconds."""
    for s in servers:
        s.start(wait=False)
    deadline = time.monotonic() + START_S
    for s in servers:
        while True:
            assert s.proc is not None
            assert s.proc.poll() is None, f"{s.data_dir.name} exited:\n{s.log_text()}"
            try:
                if httpx.get(f"{s.url}/healthz", timeout=2.0).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline, f"{s.data_dir.name} never healthy:\n{s.log_text()}"
            time.sleep(0.2)


def sql(backend: Backend, query: str) -> list[tuple[Any, ...]]:
    """Rows of ``query`` on the backend's PostgreSQL database, read directly."""
    import psycopg

    url = backend.env["OSCL_DATABASE_URL"].replace("postgresql+psycopg://", "postgresql://")
    with psycopg.connect(url) as conn:
        return list(conn.execute(query).fetchall())

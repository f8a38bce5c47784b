"""A throw-away PostgreSQL database on the local server, for the tests that run on both stores.

The local server is at 127.0.0.1:5432, user ``postgres``, trust auth. A test that needs it
skips with the reason when it is unreachable, and fails instead when
``OSCL_REQUIRE_POSTGRES=1`` (as ``.ci/run`` sets).
"""

from __future__ import annotations

import contextlib
import os
import secrets
from collections.abc import Iterator

import pytest

PG_ADMIN_URL = "postgresql://postgres@127.0.0.1:5432/postgres"
PG_SERVER_URL = "postgresql+psycopg://postgres@127.0.0.1:5432/{db}"


def postgres_unreachable() -> str | None:
    """Why the local PostgreSQL cannot be used, or None."""
    try:
        import psycopg
    except ImportError as exc:  # pragma: no cover - psycopg is a dev dependency
        return f"psycopg is not installed: {exc}"
    try:
        with psycopg.connect(PG_ADMIN_URL, connect_timeout=5) as conn:
            conn.execute("SELECT 1")
    except psycopg.Error as exc:
        return f"PostgreSQL at {PG_ADMIN_URL} is unreachable: {' '.join(str(exc).split())}"
    return None


def require_postgres() -> None:
    """Skip the calling test if PostgreSQL is unreachable (fail under OSCL_REQUIRE_POSTGRES=1)."""
    reason = postgres_unreachable()
    if reason is not None:
        if os.environ.get("OSCL_REQUIRE_POSTGRES") == "1":
            pytest.fail(f"OSCL_REQUIRE_POSTGRES=1 but {reason}")
        pytest.skip(reason)


@contextlib.contextmanager
def postgres_database(prefix: str = "oscl_it") -> Iterator[str]:
    """The name of a fresh database, dropped (connections and all) on exit."""
    import psycopg

    name = f"{prefix}_{secrets.token_hex(6)}"
    with psycopg.connect(PG_ADMIN_URL, autocommit=True, connect_timeout=5) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    try:
        yield name
    finally:
        with psycopg.connect(PG_ADMIN_URL, autocommit=True, connect_timeout=5) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')

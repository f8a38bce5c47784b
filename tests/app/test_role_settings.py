"""The role setting (``OSCL_ROLE`` / ``oscl serve --role``): all by default, the others
on PostgreSQL only, refused with one line before anything is loaded."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import ValidationError

from app.settings import Settings
from tests.support.live import free_port, run_oscl

PG = "postgresql+psycopg://postgres@127.0.0.1:5432/nowhere"


def test_the_default_role_is_the_single_process_on_either_store() -> None:
    assert Settings().role == "all"
    assert Settings(database_url=PG).role == "all"
    # The lease settings do not concern it.
    assert Settings(stream_lease_s=0.5, heartbeat_s=1.0).role == "all"


@pytest.mark.parametrize("role", ["api", "writer"])
def test_the_other_roles_need_postgresql(role: str) -> None:
    with pytest.raises(ValidationError, match=f"role '{role}' needs PostgreSQL"):
        Settings(role=role)
    assert Settings(role=role, database_url=PG).role == role


def test_a_writer_renews_its_leases_within_their_lifetime() -> None:
    with pytest.raises(ValidationError, match="heartbeat_s must be shorter than stream_lease_s"):
        Settings(role="writer", database_url=PG, stream_lease_s=1.0, heartbeat_s=1.0)


def test_oscl_serve_role_api_on_sqlite_exits_with_one_line(tmp_path: Path) -> None:
    import os

    env = {k: v for k, v in os.environ.items() if not k.startswith("OSCL_")}
    done = run_oscl(tmp_path, env, "serve", "--port", str(free_port()), "--role", "api")
    assert done.returncode == 2
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert lines == [
        "oscl: error: cannot serve: role 'api' needs PostgreSQL (OSCL_DATABASE_URL); "
        "an SQLite store is served by one process, role all"
    ]

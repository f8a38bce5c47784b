"""Two real ``oscl serve`` processes on one store: the second refuses to start.

Issue 14 measured two servers on one store both healthy, then losing acknowledged
objects (each handed out ids from its own ``max(id) + 1``). Now the store has one
owner (``app.db.ownership``): a second ``oscl serve`` on the same SQLite data folder,
or the same PostgreSQL database, exits with one line before it loads anything, the
first keeps serving, and once the first has stopped the second starts on its data.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import TYPE_CHECKING

import pytest
from sqlalchemy import select

from app.db.engine import make_engine, migrate
from app.db.models import Event
from app.db.ownership import Ownership
from app.db.repository import Repository, WriteSet
from app.errors import NotOwner
from tests.support.api import clustered, credentials, post_all, stats, with_refs
from tests.support.postgres import PG_ADMIN_URL

from .conftest import ServerError

if TYPE_CHECKING:
    from .conftest import Backend, Live

pytestmark = pytest.mark.slow


def test_a_second_oscl_serve_on_the_same_store_refuses_to_start(live: Live) -> None:
    first = live.server("store")
    key = credentials(first)
    first.start()
    items = with_refs(clustered(30, seed=91), "o")
    recs = post_all(first, key, items[:10])

    # The same --data-dir (and, on PostgreSQL, the same database).
    second = live.server("store")
    second.starts = 100  # its own log file beside the first's
    with pytest.raises(ServerError):
        second.start()
    assert second.proc is not None
    assert second.proc.returncode == 1
    assert first.proc is not None
    lines = [line for line in second.log_text().splitlines() if line.strip()]
    assert len(lines) == 1, lines
    [line] = lines
    assert line.startswith("oscl: error: cannot serve: the store at "), line
    assert f"is served by another oscl serve (oscl serve pid {first.proc.pid} on " in line, line
    assert line.endswith("; run one oscl serve per database"), line

    # The first keeps serving, its ids unbroken.
    assert first.running
    recs += post_all(first, key, items[10:20])
    assert [r["id"] for r in recs] == list(range(1, 21))
    sup = first.supervisor("sup")
    assert stats(sup)["objects"] == 20

    # Once the first has let go, the second owns the store and continues it.
    first.stop()
    second.start()
    recs += post_all(second, key, items[20:])
    assert [r["id"] for r in recs] == list(range(1, 31))
    assert stats(second.supervisor("sup"))["objects"] == 30


@pytest.mark.parametrize("backend", ["postgres"], indirect=True)
def test_on_postgresql_a_writer_that_lost_its_lock_is_fenced_by_the_epoch(
    backend: Backend,
) -> None:
    """The advisory lock refuses a second owner; once the first's session is cut, a
    second one may take the store, and the first's commits are refused (epoch)."""
    import psycopg

    url = backend.env["OSCL_DATABASE_URL"]
    engine = make_engine(url)
    migrate(engine)
    first = Ownership(url, owner="oscl serve first")
    second = Ownership(url, owner="oscl serve second")
    try:
        first.acquire()
        with pytest.raises(NotOwner) as caught:
            second.acquire()
        assert "is served by another oscl serve (oscl serve first from " in str(caught.value)
        repo = Repository(engine, epoch=first.claim(engine))
        repo.write(WriteSet(events=[_event(1)]))

        # The first's lock session is cut (a network partition, pg_terminate_backend).
        with psycopg.connect(PG_ADMIN_URL, autocommit=True) as admin:
            admin.execute(
                "SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
                "WHERE application_name = 'oscl serve first'"
            )
        second.acquire()
        assert second.claim(engine) == repo.epoch + 1  # type: ignore[operator]
        with pytest.raises(NotOwner) as fenced:
            repo.write(WriteSet(events=[_event(2)]))
        assert "is oscl serve second's" in str(fenced.value)
        with engine.connect() as conn:
            ids = conn.execute(select(Event.id)).scalars().all()
        assert ids == [1]  # nothing of the fenced commit
    finally:
        first.release()
        second.release()
        engine.dispose()


def _event(event_id: int) -> dict[str, object]:
    return {
        "id": event_id,
        "stream_id": None,
        "type": "test.marker",
        "data": "{}",
        "created_at": datetime.now(UTC),
    }

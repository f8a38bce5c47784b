"""Event ids increase in commit order across writers (PostgreSQL), so ``?after=`` skips nothing.

Two writers stage their events with ids drawn ahead from the events sequence in
blocks; without the numbering inside the commit (``app.db.repository._insert_events_ordered``,
under an advisory lock held until the commit) the one that commits second can store
smaller ids than the first, and a reader that follows ``?after=<last id>`` never sees
them. (The writer's own ``StoreIds`` draws none ahead: it hands out placeholders.) The cases
run on a fresh database on ``127.0.0.1:5432`` and skip without one, unless
``OSCL_REQUIRE_POSTGRES=1``.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Callable, Iterator
from datetime import UTC, datetime
from typing import Any

import pytest
from sqlalchemy import Engine, insert, text

from app.db.engine import make_engine, migrate
from app.db.ids import StoreIds
from app.db.reads.events import EventReads
from app.db.repository import Repository, WriteSet
from app.db.tables import streams_t
from tests.support.postgres import PG_SERVER_URL, postgres_database, require_postgres

WAIT_S = 60.0


@pytest.fixture
def pg_engine() -> Iterator[Engine]:
    """A migrated fresh PostgreSQL database with streams ``s1`` and ``s2`` (ids 1, 2)."""
    require_postgres()
    with postgres_database("oscl_events") as name:
        engine = make_engine(PG_SERVER_URL.format(db=name))
        try:
            migrate(engine)
            add_streams(engine, "s1", "s2")
            yield engine
        finally:
            engine.dispose()


def add_streams(engine: Engine, *names: str) -> None:
    """Stream rows with ids 1, 2, … (the events' foreign key), and the sequence past them."""
    now = datetime.now(UTC)
    with engine.begin() as conn:
        conn.execute(
            insert(streams_t),
            [
                {"id": i, "name": n, "params": "{}", "dim": 4, "created_at": now}
                for i, n in enumerate(names, start=1)
            ],
        )
        conn.execute(text("SELECT setval('streams_id_seq', :n)"), {"n": len(names)})


def drawn_ahead(repo: Repository, block: int) -> Callable[[str], int]:
    """Event ids drawn ahead from the sequence in blocks, as a writer would stage them
    without the numbering in the commit (the scheme the ordering must survive)."""
    held: list[int] = []

    def next_id(table: str) -> int:
        if not held:
            held.extend(repo.reserve_ids(table, block))
        return held.pop(0)

    return next_id


def event_batch(
    ids: Callable[[str], int], stream_id: int, stream: str, n: int, tag: str
) -> WriteSet:
    """A group commit of ``n`` events, staged with the ids ``ids("events")`` hands out."""
    ws = WriteSet()
    now = datetime.now(UTC)
    for k in range(n):
        event_id = ids("events")
        data = {"tag": tag, "k": k}
        ws.events.append(
            {
                "id": event_id,
                "stream_id": stream_id,
                "type": "test.event",
                "data": json.dumps(data),
                "created_at": now,
            }
        )
        ws.pushed.append(
            {
                "id": event_id,
                "type": "test.event",
                "stream": stream,
                "time": now.isoformat(),
                "data": data,
            }
        )
    return ws


def follow(reads: EventReads, after: int, stream: str | None = None) -> list[dict[str, Any]]:
    """Every event after ``after``, as a client following ``?after=`` pages through them."""
    out: list[dict[str, Any]] = []
    while True:
        rows = reads.events_after(after, 3, stream)
        out += rows
        if len(rows) < 3:
            return out
        after = rows[-1]["id"]


def stored_ids(engine: Engine) -> list[int]:
    with engine.connect() as conn:
        return [int(i) for i in conn.execute(text("SELECT id FROM events ORDER BY id")).scalars()]


def test_a_second_writers_earlier_block_is_not_skipped_by_a_reader(pg_engine: Engine) -> None:
    a, b = Repository(pg_engine), Repository(pg_engine)
    ids_a, ids_b = drawn_ahead(a, 8), drawn_ahead(b, 8)
    # A stages first (its block is 1-8), B second (9-16); B commits first.
    batch_a = event_batch(ids_a, 1, "s1", 2, "a")
    batch_b = event_batch(ids_b, 2, "s2", 2, "b")
    assert [e["id"] for e in batch_a.events] < [e["id"] for e in batch_b.events]
    reads = EventReads(pg_engine)
    b.write(batch_b)
    seen = follow(reads, 0)
    a.write(batch_a)
    seen += follow(reads, seen[-1]["id"])
    assert [e["data"]["tag"] for e in seen] == ["b", "b", "a", "a"]
    assert [e["id"] for e in seen] == stored_ids(pg_engine)
    # The ids pushed are the ids stored.
    assert [e["id"] for e in batch_b.pushed + batch_a.pushed] == [e["id"] for e in seen]
    assert [e["id"] for e in batch_b.events + batch_a.events] == [e["id"] for e in seen]


def test_concurrent_writers_a_follower_of_after_sees_every_event_once(pg_engine: Engine) -> None:
    """Two writers commit concurrently (each from its own blocks); a reader follows
    ``?after=`` globally and one per stream, all along: none misses an event."""
    batches = 60
    stop = threading.Event()
    errors: list[BaseException] = []
    seen: dict[str | None, list[int]] = {None: [], "s1": [], "s2": []}
    reads = EventReads(pg_engine)

    def writer(stream_id: int, stream: str) -> None:
        repo = Repository(pg_engine)
        ids = drawn_ahead(repo, 16)
        try:
            for i in range(batches):
                repo.write(event_batch(ids, stream_id, stream, 1 + i % 3, stream))
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)

    def reader() -> None:
        try:
            while True:
                done = stop.is_set()  # read once more after the writers are done
                for stream, got in seen.items():
                    got += [e["id"] for e in follow(reads, got[-1] if got else 0, stream)]
                if done:
                    return
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [
        threading.Thread(target=writer, args=(1, "s1")),
        threading.Thread(target=writer, args=(2, "s2")),
    ]
    follower = threading.Thread(target=reader)
    follower.start()
    for t in threads:
        t.start()
    for t in threads:
        t.join(WAIT_S)
    stop.set()
    follower.join(WAIT_S)
    assert not errors, errors
    every = stored_ids(pg_engine)
    assert len(every) == 2 * sum(1 + i % 3 for i in range(batches))
    assert seen[None] == every
    with pg_engine.connect() as conn:
        for stream in ("s1", "s2"):
            ids = conn.execute(
                text(
                    "SELECT e.id FROM events e JOIN streams s ON s.id = e.stream_id"
                    " WHERE s.name = :s ORDER BY e.id"
                ),
                {"s": stream},
            ).scalars()
            assert seen[stream] == [int(i) for i in ids]


def test_each_commit_notifies_its_last_event_id_and_streams(pg_engine: Engine) -> None:
    import psycopg

    from app.db.repository import EVENTS_CHANNEL
    from app.services.relay import conninfo

    repo = Repository(pg_engine)
    ids = StoreIds(repo, block=8, rewind=False)
    with psycopg.connect(conninfo(pg_engine), autocommit=True) as listener:
        listener.execute(f"LISTEN {EVENTS_CHANNEL}")
        repo.write(event_batch(ids, 1, "s1", 3, "x"))
        ws = event_batch(ids, 2, "s2", 1, "y")
        ws.pushed[0]["stream"] = "s2"
        repo.write(ws)
        got = [json.loads(n.payload) for n in listener.notifies(timeout=5.0, stop_after=2)]
    every = stored_ids(pg_engine)
    assert got == [
        {"last": every[2], "streams": ["s1"]},
        {"last": every[3], "streams": ["s2"]},
    ]


def test_the_writers_ids_are_placeholders_until_the_commit_numbers_them(
    pg_engine: Engine,
) -> None:
    """A writer draws no event ids ahead (``StoreIds``): the commit numbers them, from
    the sequence, so event ids have no gap of a block held and never used."""
    repo = Repository(pg_engine)
    ids = StoreIds(repo, block=8, rewind=False)
    ws = event_batch(ids, 1, "s1", 3, "p")
    assert all(e["id"] < 0 for e in ws.events)
    repo.write(ws)
    Repository(pg_engine).write(event_batch(StoreIds(repo), 2, "s2", 2, "q"))
    repo.write(event_batch(ids, 1, "s1", 1, "r"))
    assert stored_ids(pg_engine) == [1, 2, 3, 4, 5, 6]
    assert [e["id"] for e in ws.pushed] == [1, 2, 3]

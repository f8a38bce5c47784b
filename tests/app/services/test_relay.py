"""The event relay (app.services.relay): commits of another connection reach a hub, in order.

A real :class:`~app.services.notifier.Hub` on an event loop of its own thread, a
:class:`~app.services.relay.Relay` listening on a fresh PostgreSQL database (skipped
without one, unless ``OSCL_REQUIRE_POSTGRES=1``), and writers committing event rows
through their own :class:`~app.db.repository.Repository` (their own connections).
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest
from sqlalchemy import Engine, text

from app.db.ids import StoreIds
from app.db.repository import Repository
from app.services.notifier import Hub, Subscription
from app.services.relay import Relay
from tests.app.db.test_event_order import drawn_ahead, event_batch, pg_engine, stored_ids

__all__ = ["pg_engine"]  # the fixture, shared with the ordering tests

WAIT_S = 20.0


class LoopHub:
    """A hub on an event loop that runs in its own thread, and one subscriber to read."""

    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        self.hub = Hub(self.loop, max_queue=100_000)
        self.sub: Subscription = self._on_loop(self._subscribe())

    async def _subscribe(self) -> Subscription:
        return self.hub.subscribe()

    def _on_loop(self, coro: Any) -> Any:
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(WAIT_S)

    def take(self, n: int) -> list[dict[str, Any]]:
        """The next ``n`` events the subscriber gets (fails after WAIT_S)."""

        async def get() -> list[dict[str, Any]]:
            return [await asyncio.wait_for(self.sub.queue.get(), WAIT_S) for _ in range(n)]

        return list(self._on_loop(get()))

    def pending(self) -> int:
        async def size() -> int:
            return self.sub.queue.qsize()

        return int(self._on_loop(size()))

    def close(self) -> None:
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(WAIT_S)
        self.loop.close()


@pytest.fixture
def hub() -> Iterator[LoopHub]:
    h = LoopHub()
    try:
        yield h
    finally:
        h.close()


@pytest.fixture
def relay(pg_engine: Engine, hub: LoopHub) -> Iterator[Relay]:
    r = Relay(pg_engine, hub.hub.publish_threadsafe, poll_s=30.0, retry_s=0.2)
    r.start()
    _until(lambda: r.connected, "the relay to listen")
    try:
        yield r
    finally:
        r.stop()


def _until(cond: Any, what: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not cond():
        if time.monotonic() > deadline:
            pytest.fail(f"waited {WAIT_S} s for {what}")
        time.sleep(0.02)


def test_commits_of_other_connections_reach_the_hub_in_id_order(
    pg_engine: Engine, hub: LoopHub, relay: Relay
) -> None:
    # A long poll: whatever arrives within the test came by the notification.
    repo = Repository(pg_engine)
    ids = StoreIds(repo, block=4, rewind=False)
    repo.write(event_batch(ids, 1, "s1", 3, "first"))
    got = hub.take(3)
    assert [e["data"]["tag"] for e in got] == ["first"] * 3
    assert [e["stream"] for e in got] == ["s1"] * 3
    assert [e["type"] for e in got] == ["test.event"] * 3
    for i in range(5):
        repo.write(event_batch(ids, 2, "s2", 2, f"b{i}"))
    got += hub.take(10)
    assert [e["id"] for e in got] == stored_ids(pg_engine)
    assert relay.last == got[-1]["id"]
    assert relay.connects == 1


def test_it_starts_at_the_newest_event_and_the_log_holds_the_older_ones(
    pg_engine: Engine, hub: LoopHub
) -> None:
    repo = Repository(pg_engine)
    ids = StoreIds(repo, block=4, rewind=False)
    repo.write(event_batch(ids, 1, "s1", 2, "before"))
    r = Relay(pg_engine, hub.hub.publish_threadsafe, poll_s=30.0)
    r.start()
    try:
        _until(lambda: r.connected, "the relay to listen")
        repo.write(event_batch(ids, 1, "s1", 1, "after"))
        [e] = hub.take(1)
        assert e["data"]["tag"] == "after"
        assert e["id"] == stored_ids(pg_engine)[-1]
        assert hub.pending() == 0
    finally:
        r.stop()


def test_two_writers_concurrently_every_event_once_in_id_order(
    pg_engine: Engine, hub: LoopHub, relay: Relay
) -> None:
    batches = 40

    def writer(stream_id: int, stream: str) -> None:
        repo = Repository(pg_engine)
        ids = drawn_ahead(repo, 16)  # (the ids the commit must renumber)
        for i in range(batches):
            repo.write(event_batch(ids, stream_id, stream, 1 + i % 2, stream))

    threads = [threading.Thread(target=writer, args=(i, f"s{i}")) for i in (1, 2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(WAIT_S * 3)
    total = 2 * sum(1 + i % 2 for i in range(batches))
    got = hub.take(total)
    assert [e["id"] for e in got] == stored_ids(pg_engine)
    for stream in ("s1", "s2"):
        ks = [e["data"]["k"] for e in got if e["stream"] == stream]
        assert ks == [k for i in range(batches) for k in range(1 + i % 2)]


def test_a_lost_connection_reconnects_and_catches_up_without_a_gap(
    pg_engine: Engine, hub: LoopHub, relay: Relay
) -> None:
    repo = Repository(pg_engine)
    ids = StoreIds(repo, block=4, rewind=False)
    repo.write(event_batch(ids, 1, "s1", 2, "before"))
    got = hub.take(2)
    pid = relay.backend_pid
    assert pid is not None
    with pg_engine.connect() as conn:
        assert conn.execute(text("SELECT pg_terminate_backend(:p)"), {"p": pid}).scalar_one()
    # Committed while the relay is (or may be) away: no notification reaches it.
    for i in range(3):
        repo.write(event_batch(ids, 2, "s2", 2, f"away{i}"))
    got += hub.take(6)
    _until(lambda: relay.connects >= 2 and relay.connected, "the relay to reconnect")
    repo.write(event_batch(ids, 1, "s1", 1, "back"))
    got += hub.take(1)
    assert [e["data"]["tag"] for e in got][-1] == "back"
    assert [e["id"] for e in got] == stored_ids(pg_engine)
    assert hub.pending() == 0


def test_without_notifications_the_poll_still_brings_every_event(
    pg_engine: Engine, hub: LoopHub
) -> None:
    """Rows written without a NOTIFY (a notification missed) arrive by the polling fallback."""
    r = Relay(pg_engine, hub.hub.publish_threadsafe, poll_s=0.2)
    r.start()
    try:
        _until(lambda: r.connected, "the relay to listen")
        with pg_engine.begin() as conn:
            conn.execute(
                text(
                    "INSERT INTO events (id, stream_id, type, data, created_at)"
                    " SELECT nextval('events_id_seq'), 1, 'test.silent', '{}', now()"
                    " FROM generate_series(1, 3)"
                )
            )
        got = hub.take(3)
        assert [e["type"] for e in got] == ["test.silent"] * 3
        assert [e["id"] for e in got] == stored_ids(pg_engine)
    finally:
        r.stop()


def test_the_relay_refuses_an_sqlite_store(tmp_path: Any) -> None:
    from app.db.engine import make_engine

    engine = make_engine(f"sqlite:///{tmp_path / 'x.db'}")
    try:
        with pytest.raises(ValueError, match="PostgreSQL only"):
            Relay(engine, lambda events: None)
    finally:
        engine.dispose()

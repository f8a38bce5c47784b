"""Per-stream leases (``app.db.leases``) on a throw-away PostgreSQL database.

Claim, renewal, expiry, takeover and the fence inside a commit's transaction, with
two holders in one test (the leases are rows: two objects are two writers). Short
TTLs; each expiry is waited for on the database's clock.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

import pytest
from sqlalchemy import Engine, text

from app.db.engine import make_engine, migrate
from app.db.leases import StreamLeases, StreamsLost
from tests.support.postgres import PG_SERVER_URL, postgres_database, require_postgres

TTL = 0.6


@pytest.fixture
def engine() -> Iterator[Engine]:
    require_postgres()
    with postgres_database("oscl_leases") as name:
        engine = make_engine(PG_SERVER_URL.format(db=name))
        migrate(engine)
        try:
            yield engine
        finally:
            engine.dispose()


def _rows(engine: Engine) -> dict[str, tuple[str, int]]:
    with engine.connect() as conn:
        rows = conn.execute(text("SELECT stream, owner, epoch FROM stream_leases")).all()
    return {r[0]: (r[1], int(r[2])) for r in rows}


def test_a_free_stream_is_claimed_once_and_a_live_lease_is_left_alone(engine: Engine) -> None:
    a = StreamLeases(engine, "writer a", TTL)
    b = StreamLeases(engine, "writer b", TTL)
    assert a.claim(["s1", "s2"]) == {"s1": 1, "s2": 1}
    assert b.claim(["s1", "s2", "s3"]) == {"s3": 1}  # only the free one
    assert _rows(engine) == {"s1": ("writer a", 1), "s2": ("writer a", 1), "s3": ("writer b", 1)}
    assert a.claim(["s1"]) == {}  # its own live lease is no new claim either


def test_renewal_keeps_a_lease_past_its_ttl_and_a_lapsed_one_is_lost(engine: Engine) -> None:
    a = StreamLeases(engine, "writer a", TTL)
    b = StreamLeases(engine, "writer b", TTL)
    held = a.claim(["s1", "s2"])
    for _ in range(4):  # 1.2 s: twice the TTL, renewed every 0.3 s
        time.sleep(TTL / 2)
        assert a.renew(held) == set()
    assert b.claim(["s1"]) == {}
    time.sleep(TTL + 0.2)  # no heartbeat: both lapse
    assert a.renew(held) == {"s1", "s2"}  # lost even though nobody took them yet
    # A lost lease is claimed again (by anyone) at the next epoch.
    assert b.claim(["s1"]) == {"s1": 2}
    assert a.claim(["s1", "s2"]) == {"s2": 2}


def test_the_fence_refuses_a_commit_of_a_writer_whose_lease_was_taken(engine: Engine) -> None:
    a = StreamLeases(engine, "writer a", TTL)
    b = StreamLeases(engine, "writer b", TTL)
    held_a = a.claim(["s1", "s2"])
    with engine.begin() as conn:
        a.fence(conn, held_a, "batch-1")
        conn.execute(text("INSERT INTO stream_leases VALUES ('probe', 'a', 1, now(), NULL)"))
    time.sleep(TTL + 0.2)  # a is "paused" past its expiry
    held_b = b.claim(["s1"])
    assert held_b == {"s1": 2}

    # After SIGCONT: a's commit is refused on both streams (s1 taken, s2 lapsed), and
    # nothing of its transaction is stored.
    def paused_commit() -> None:
        with engine.begin() as conn:
            conn.execute(text("DELETE FROM stream_leases WHERE stream = 'probe'"))
            a.fence(conn, held_a, "batch-2")

    with pytest.raises(StreamsLost) as lost:
        paused_commit()
    assert lost.value.streams == ["s1", "s2"]
    assert "writer a no longer holds the lease of stream(s) 's1', 's2'" in str(lost.value)
    assert lost.value.retry_after == 1
    assert "probe" in _rows(engine)
    with engine.begin() as conn:
        b.fence(conn, held_b, "batch-3")  # the new owner commits
    # Its stale epoch is refused even for a lease it claimed again in between.
    with pytest.raises(StreamsLost), engine.begin() as stale:
        a.fence(stale, {"s1": 1}, "batch-4")


def test_a_takeover_waits_for_the_commit_that_holds_the_lease_row(engine: Engine) -> None:
    """The fence's update holds the row: a claim after expiry waits for that commit,
    then sees the lease renewed by nothing and takes it; the commit itself landed."""
    import threading

    a = StreamLeases(engine, "writer a", TTL)
    b = StreamLeases(engine, "writer b", TTL)
    held = a.claim(["s1"])
    got: dict[str, int] = {}
    with engine.begin() as conn:
        a.fence(conn, held, "batch-1")
        time.sleep(TTL + 0.2)  # expired while the commit is still open
        claimer = threading.Thread(target=lambda: got.update(b.claim(["s1"])))
        claimer.start()
        claimer.join(0.5)
        assert claimer.is_alive()  # waits on the row
    claimer.join(5)
    assert got == {"s1": 2}
    with engine.connect() as conn:
        assert conn.execute(text("SELECT last_batch FROM stream_leases")).scalar_one() is None


def test_a_released_lease_is_free_at_once_and_expired_names_other_writers_streams(
    engine: Engine,
) -> None:
    a = StreamLeases(engine, "writer a", 30.0)
    b = StreamLeases(engine, "writer b", 30.0)
    held = a.claim(["s1", "s2"])
    assert b.expired() == []
    a.release({"s1": held["s1"]})
    assert b.expired() == ["s1"]
    assert a.expired() == []  # its own are not for it to take over
    assert b.claim(["s1", "s2"]) == {"s1": 2}


def test_writer_and_api_processes_share_the_store_but_never_beside_a_single_process(
    engine: Engine,
) -> None:
    from app.db.ownership import Ownership
    from app.errors import NotOwner

    url = engine.url.render_as_string(hide_password=False)
    one, two = Ownership(url, "writer one", shared=True), Ownership(url, "api two", shared=True)
    single = Ownership(url, "oscl serve single")
    try:
        one.acquire()
        two.acquire()  # any number of shared holders
        with pytest.raises(NotOwner) as refused:
            single.acquire()
        assert "is served by another oscl serve (" in str(refused.value)
        one.release()
        two.release()
        single.acquire()
        with pytest.raises(NotOwner) as refused:
            one.acquire()
        assert "(role all); stop it before starting writer and api processes" in str(refused.value)
    finally:
        for o in (one, two, single):
            o.release()

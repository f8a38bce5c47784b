"""Query leases in the store (app.db.claims): one statement, SKIP LOCKED, one lease each.

On a fresh PostgreSQL database (skipped without one, unless ``OSCL_REQUIRE_POSTGRES=1``)
with query rows written directly; the concurrent cases use one engine per claimer
(as API replicas would) and many threads at once.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta

import pytest
from sqlalchemy import Engine, insert, select, update

from app.db.claims import QueryClaims
from app.db.engine import make_engine, migrate
from app.db.tables import objects_t, queries_t, streams_t, users_t
from app.errors import Conflict, NotFound
from tests.support.postgres import PG_SERVER_URL, postgres_database, require_postgres

NOW = datetime(2026, 12, 17, 12, 0, tzinfo=UTC)
LEASE_S = 60.0
USERS = 8


@pytest.fixture
def pg_url() -> Iterator[str]:
    require_postgres()
    with postgres_database("oscl_claims") as name:
        yield PG_SERVER_URL.format(db=name)


@pytest.fixture
def pg_engine(pg_url: str) -> Iterator[Engine]:
    engine = make_engine(pg_url)
    try:
        migrate(engine)
        _rows(engine, queries_per_stream=20)
        yield engine
    finally:
        engine.dispose()


def _rows(engine: Engine, queries_per_stream: int) -> None:
    """Streams s1, s2 and an archived one (ids 1-3), one object per query, users 1-8.
    Query ``i``'s value is ``i % 7`` (several equal), so the order needs its id too."""
    objects, queries = [], []
    qid = 0
    for stream_id in (1, 2, 3):
        for v in range(queries_per_stream):
            qid += 1
            objects.append(
                {
                    "id": qid,
                    "stream_id": stream_id,
                    "vertex": v,
                    "kind": "features",
                    "role": 0,
                    "center_id": qid,
                    "label_source": "pending",
                    "created_at": NOW,
                }
            )
            queries.append(
                {
                    "id": qid,
                    "stream_id": stream_id,
                    "object_id": qid,
                    "status": "pending",
                    "cluster_size": qid % 7,
                    "priority": None,
                    "created_at": NOW,
                }
            )
    with engine.begin() as conn:
        conn.execute(
            insert(streams_t),
            [
                {"id": i, "name": f"s{i}", "params": "{}", "dim": 4, "created_at": NOW}
                for i in (1, 2, 3)
            ],
        )
        conn.execute(update(streams_t).where(streams_t.c.id == 3).values(archived_at=NOW))
        conn.execute(
            insert(users_t),
            [
                {
                    "id": u,
                    "name": f"u{u}",
                    "role": "supervisor",
                    "password_hash": "x",
                    "created_at": NOW,
                }
                for u in range(1, USERS + 1)
            ],
        )
        conn.execute(insert(objects_t), objects)
        conn.execute(insert(queries_t), queries)


def _leases(engine: Engine) -> dict[int, int]:
    """query id → the user holding it."""
    q = queries_t
    with engine.connect() as conn:
        rows = conn.execute(select(q.c.id, q.c.leased_by).where(q.c.leased_by.is_not(None)))
        return {int(r[0]): int(r[1]) for r in rows}


def _queue(engine: Engine, stream: str | None = None) -> list[int]:
    """The pending queries of streams not archived, most valuable first (as QueryReads)."""
    from app.db.reads import QueryReads

    rows, _ = QueryReads(engine).list_queries(status="pending", stream=stream, limit=1000, offset=0)
    return [int(r["id"]) for r in rows if r["stream"] != "s3" or stream == "s3"]


def test_claims_follow_the_queue_and_skip_what_others_hold(pg_engine: Engine) -> None:
    claims = QueryClaims(pg_engine, LEASE_S)
    order = _queue(pg_engine)
    a = claims.claim(1, None, (), NOW)
    assert a is not None
    assert a["id"] == order[0]
    assert a["lease_expires_at"] == NOW + timedelta(seconds=LEASE_S)
    b = claims.claim(2, None, (), NOW)
    assert b is not None
    assert b["id"] == order[1]
    # A claim again: it keeps a lease on the best it may hold (its own), no second one.
    again = claims.claim(1, None, (), NOW)
    assert again is not None
    assert again["id"] == order[0]
    assert _leases(pg_engine) == {order[0]: 1, order[1]: 2}
    # Skipping its own: the next free one, and the first is given back.
    nxt = claims.claim(1, None, (order[0],), NOW)
    assert nxt is not None
    assert nxt["id"] == order[2]
    assert _leases(pg_engine) == {order[2]: 1, order[1]: 2}
    # One stream only; an archived stream is claimed only by name.
    s2 = claims.claim(3, "s2", (), NOW)
    assert s2 is not None
    assert s2["stream_id"] == 2
    assert s2["id"] == _queue(pg_engine, "s2")[0]
    s3 = claims.claim(4, "s3", (), NOW)
    assert s3 is not None
    assert s3["stream_id"] == 3
    assert claims.claim(4, None, (), NOW) is not None
    assert all(qid <= 40 for qid, u in _leases(pg_engine).items() if u == 4)
    # A stream that does not exist: nothing, and the lease held is kept.
    held = dict(_leases(pg_engine))
    assert claims.claim(4, "nope", (), NOW) is None
    assert _leases(pg_engine) == held


def test_an_expired_lease_is_free_and_an_answered_query_is_never_claimed(
    pg_engine: Engine,
) -> None:
    claims = QueryClaims(pg_engine, LEASE_S)
    order = _queue(pg_engine)
    claims.claim(1, None, (), NOW)
    later = NOW + timedelta(seconds=LEASE_S + 1)
    taken = claims.claim(2, None, (), later)
    assert taken is not None
    assert taken["id"] == order[0]
    with pg_engine.begin() as conn:
        conn.execute(
            update(queries_t)
            .where(queries_t.c.id == order[1])
            .values(status="answered", leased_by=None, lease_expires_at=None)
        )
    nxt = claims.claim(3, None, (), later)
    assert nxt is not None
    assert nxt["id"] == order[2]


def test_lease_release_and_the_stored_lease_check(pg_engine: Engine) -> None:
    claims = QueryClaims(pg_engine, LEASE_S)
    first = claims.claim(1, None, (), NOW)
    assert first is not None
    qid = int(first["id"])
    with pytest.raises(Conflict, match=f"query {qid} is leased by another supervisor"):
        claims.lease(qid, 2, NOW)
    with pytest.raises(Conflict, match="leased by another supervisor"):
        claims.check(qid, 2, NOW)
    claims.check(qid, 1, NOW)  # the holder may act on it
    claims.check(qid, 2, NOW + timedelta(seconds=LEASE_S + 1))  # expired: anyone may
    with pytest.raises(NotFound, match="no query 999"):
        claims.lease(999, 2, NOW)
    with pytest.raises(NotFound, match="no query 999"):
        claims.release(999, 2)
    # A release by another changes nothing; by the holder it frees the query.
    claims.release(qid, 2)
    assert claims.holder(qid)[0] == 1
    claims.release(qid, 1)
    assert claims.holder(qid) == (None, None)
    # Leasing one given query gives back the one held before.
    other = _queue(pg_engine)[5]
    claims.lease(qid, 2, NOW)
    claims.lease(other, 2, NOW)
    assert _leases(pg_engine) == {other: 2}
    with pg_engine.begin() as conn:
        conn.execute(update(queries_t).where(queries_t.c.id == qid).values(status="withdrawn"))
    with pytest.raises(Conflict, match=f"query {qid} is withdrawn, not pending"):
        claims.lease(qid, 3, NOW)


def test_concurrent_claimers_never_share_a_query(pg_url: str, pg_engine: Engine) -> None:
    """8 supervisors on 2 "replicas" (an engine each) claim at the same moment, 12
    rounds: each round hands out 8 different queries, the 8 most valuable, and nobody
    is told that none is free. (Without the row lock two claims update one row: this
    fails. SKIP LOCKED makes a claim pass over a row another claim holds, not wait.)"""
    engines = [make_engine(pg_url), make_engine(pg_url)]
    errors: list[BaseException] = []
    start = threading.Barrier(USERS)
    rounds = 12
    results: list[dict[int, int | None]] = [{} for _ in range(rounds)]

    def supervisor(user: int) -> None:
        claims = QueryClaims(engines[user % 2], LEASE_S)
        try:
            for r in range(rounds):
                start.wait()
                row = claims.claim(user, None, (), NOW + timedelta(seconds=r))
                results[r][user] = None if row is None else int(row["id"])
                start.wait()
                if user == 1:  # everyone gives back, for the next round
                    with engines[0].begin() as conn:
                        conn.execute(update(queries_t).values(leased_by=None))
                start.wait()
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)
            start.abort()

    top = _queue(pg_engine)[:USERS]
    try:
        threads = [threading.Thread(target=supervisor, args=(u,)) for u in range(1, USERS + 1)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
    finally:
        for e in engines:
            e.dispose()
    assert not errors, errors
    for got in results:
        assert None not in got.values(), got
        assert sorted(q for q in got.values() if q is not None) == sorted(top), got


def test_two_claims_of_one_supervisor_at_once_leave_it_one_lease(
    pg_url: str, pg_engine: Engine
) -> None:
    engines = [make_engine(pg_url), make_engine(pg_url)]
    start = threading.Barrier(2)
    try:

        def claim(i: int) -> None:
            start.wait()
            QueryClaims(engines[i], LEASE_S).claim(1, None, (), NOW)

        for _ in range(10):
            threads = [threading.Thread(target=claim, args=(i,)) for i in (0, 1)]
            for t in threads:
                t.start()
            for t in threads:
                t.join(60)
            assert list(_leases(pg_engine).values()) == [1]
    finally:
        for e in engines:
            e.dispose()

"""The review queue's next item (app.db.reads.review) on stored rows, on SQLite and
PostgreSQL (skipped without one, unless ``OSCL_REQUIRE_POSTGRES=1``).

:meth:`ReviewReads.next_item` finds the queue's head through the queue index (migration
0011) without sorting the queue; ``ReviewReads._queue`` is the rule written as one
sorting query. On random streams (every source, confidences that tie, clusters of
equal mass, stale and live skips, a page's skip list) the two must agree on the head,
its mass and the queue's length, verdict after verdict; a sampled pick must never be the
head and must be uniform over the rest.
"""

from __future__ import annotations

import random
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import Engine, insert, select, text, update

from app.clock import utcnow
from app.db.engine import make_engine, migrate
from app.db.reads import review as review_reads
from app.db.reads.review import QUEUE_INDEX, ReviewReads, reviews_t
from app.db.tables import objects_t, streams_t, users_t
from tests.support.postgres import PG_SERVER_URL, postgres_database, require_postgres


@pytest.fixture(params=["sqlite", "postgresql"])
def engine(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Engine]:
    if request.param == "sqlite":
        e = make_engine(f"sqlite:///{tmp_path / 'q.db'}")
        migrate(e)
        yield e
        e.dispose()
        return
    require_postgres()
    with postgres_database("oscl_review") as name:
        e = make_engine(PG_SERVER_URL.format(db=name))
        try:
            migrate(e)
            yield e
        finally:
            e.dispose()


def _stream(engine: Engine, rng: random.Random, stream_id: int, n: int, start: int) -> list[int]:
    """``n`` objects of ``stream_id`` from id ``start``: clusters of 1-8, of every source."""
    now = utcnow()
    rows: list[dict[str, Any]] = []
    oid = start
    while len(rows) < n:
        center, size = oid, rng.randint(1, 8)
        for k in range(min(size, n - len(rows))):
            src = "human" if k == 0 and rng.random() < 0.6 else None
            src = src or rng.choice(["propagated", "propagated", "predicted", "pending", "human"])
            conf = None if src == "pending" else rng.choice([None, 0.2, 0.5, 0.5, 1.0])
            label = None if src == "pending" or rng.random() < 0.03 else rng.choice("abc")
            rows.append(
                {
                    "id": oid,
                    "stream_id": stream_id,
                    "vertex": len(rows),
                    "kind": "features",
                    "role": 1 if k == 0 else 2,
                    "center_id": center,
                    "stored_delta": None,
                    "queried": False,
                    "label": label,
                    "label_source": src,
                    "label_confidence": conf,
                    "created_at": now,
                }
            )
            oid += 1
    with engine.begin() as conn:
        conn.execute(
            insert(streams_t).values(
                id=stream_id, name=f"s{stream_id}", params="{}", created_at=now
            )
        )
        conn.execute(insert(objects_t), rows)
    return [r["id"] for r in rows]


def _users(engine: Engine) -> None:
    with engine.begin() as conn:
        for uid in (1, 2):
            conn.execute(
                insert(users_t).values(
                    id=uid,
                    name=f"u{uid}",
                    role="supervisor",
                    password_hash="x",
                    created_at=utcnow(),
                )
            )


def _review(engine: Engine, object_id: int, user: int, verdict: str, shown: str | None) -> None:
    with engine.begin() as conn:
        conn.execute(
            insert(reviews_t).values(
                stream_id=1,
                object_id=object_id,
                user_id=user,
                verdict=verdict,
                reason="uncertain",
                shown_label=shown,
                shown_source="propagated",
                shown_confidence=None,
                label=None,
                created_at=utcnow(),
            )
        )


def _reference(
    engine: Engine, reads: ReviewReads, user: int, skip: list[int]
) -> list[tuple[int, int]]:
    with engine.connect() as conn:
        return [(int(i), int(m)) for i, m in conn.execute(reads._queue(1, user, skip))]


@pytest.mark.parametrize("chunk", [500, 2])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_head_is_the_rule_verdict_after_verdict(
    engine: Engine, seed: int, chunk: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    # chunk 2: clusters of one mass split over several statements.
    monkeypatch.setattr(review_reads, "_CHUNK", chunk)
    rng = random.Random(seed)
    _users(engine)
    ids = _stream(engine, rng, 1, 160, 1)
    _stream(engine, rng, 2, 40, 1000)  # beside it: never in stream 1's queue
    with engine.connect() as conn:
        labels = dict(conn.execute(select(objects_t.c.id, objects_t.c.label)).all())
    for oid in rng.sample(ids, 25):  # live skips (the label shown is the label) and stale ones
        _review(engine, oid, 1, "skip", labels[oid] if rng.random() < 0.7 else "zzz")
    for oid in rng.sample(ids, 10):  # another reviewer's skips close nothing to user 1
        _review(engine, oid, 2, "skip", labels[oid])
    reads = ReviewReads(engine)
    steps = 0
    while True:
        skip = rng.sample(ids, 5)
        want = _reference(engine, reads, 1, skip)
        got = reads.next_item(1, 1, "uncertain", skip)
        if not want:
            assert got is None
            break
        assert got is not None
        assert (got[0], got[2]) == want[0]
        assert got[1] == "uncertain"
        assert got[3] == len(want)
        sampled = reads.next_item(1, 1, "sampled", skip)
        assert sampled is not None
        if len(want) > 1:
            assert sampled[1] == "sampled"
            assert (sampled[0], sampled[2]) in want[1:]
        else:
            assert sampled[:2] == (want[0][0], "uncertain")
        assert sampled[3] == len(want)
        # A verdict: agree (the label turns human) or skip it.
        if rng.random() < 0.3:
            _review(engine, got[0], 1, "skip", labels[got[0]])
        else:
            with engine.begin() as conn:
                conn.execute(
                    update(objects_t).where(objects_t.c.id == got[0]).values(label_source="human")
                )
        steps += 1
    assert steps > 40


def test_a_sampled_pick_is_uniform_over_the_rest_and_never_the_head(engine: Engine) -> None:
    rng = random.Random(7)
    _users(engine)
    ids = _stream(engine, rng, 1, 60, 1)
    with engine.begin() as conn:
        conn.execute(update(objects_t).values(label_source="human", label="a"))
        # Nine machine labels among 60: probes miss often, and some draws walk the queue.
        conn.execute(
            update(objects_t)
            .where(objects_t.c.id.in_(ids[::7]))
            .values(label_source="propagated", label_confidence=0.5)
        )
    reads = ReviewReads(engine)
    queue = [i for i, _ in _reference(engine, reads, 1, [])]
    assert len(queue) == 9
    head = queue[0]
    seen: Counter[int] = Counter()
    draws = 1600
    with engine.connect() as conn:
        open_ = reads._open(1)
        for k in range(draws):
            got = reads._draw(conn, 1, open_, head, len(queue), len(ids) - 1, random.Random(k))
            assert got is not None
            seen[got] += 1
    assert head not in seen
    assert set(seen) == set(queue[1:])
    # 200 expected each (binomial sd 13): far outside this is not uniform.
    assert all(140 <= c <= 260 for c in seen.values()), seen


def test_a_queue_of_one_and_a_stream_with_none(engine: Engine) -> None:
    rng = random.Random(3)
    _users(engine)
    ids = _stream(engine, rng, 1, 300, 1)
    with engine.begin() as conn:
        conn.execute(update(objects_t).values(label_source="human", label="a"))
    reads = ReviewReads(engine)
    assert reads.next_item(1, 1, "sampled") is None
    with engine.begin() as conn:
        conn.execute(
            update(objects_t).where(objects_t.c.id.in_(ids[-2:])).values(label_source="predicted")
        )
    first = reads.next_item(1, 1, "uncertain")
    assert first is not None
    assert first[3] == 2
    # Two in the queue, 298 human: the probes nearly always miss; the walk finds the other.
    other = reads.next_item(1, 1, "sampled")
    assert other is not None
    assert other[1] == "sampled"
    assert {first[0], other[0]} == set(ids[-2:])
    assert reads.next_item(1, 1, "sampled", skip=[other[0]]) == (first[0], "uncertain", first[2], 1)


def test_postgresql_finds_the_least_sure_labels_on_the_queue_index(tmp_path: Path) -> None:
    """The plan of the heaviest clusters at the least sure level (the one statement of a
    pick that reads a range of rows): on ix_objects_review_queue, not a scan of the
    stream (10,000 objects, analysed as autovacuum would). The first step (LIMIT 1, the
    first open label without a confidence) may take a sequential scan that stops at
    the first row that qualifies, which the planner rightly finds as cheap; it is not
    held to the index here."""
    require_postgres()
    with postgres_database("oscl_review_plan") as name:
        e = make_engine(PG_SERVER_URL.format(db=name))
        try:
            migrate(e)
            _users(e)
            _stream(e, random.Random(1), 1, 10_000, 1)
            with e.connect() as conn:
                conn.execution_options(isolation_level="AUTOCOMMIT").execute(text("ANALYZE"))
            seen: list[tuple[str, Any]] = []
            from sqlalchemy import event

            def keep(conn: Any, cursor: Any, statement: str, params: Any, *_: Any) -> None:
                if statement.lstrip().startswith("SELECT"):
                    seen.append((statement, params))

            event.listen(e, "before_cursor_execute", keep)
            assert ReviewReads(e).next_item(1, 1, "uncertain") is not None
            event.remove(e, "before_cursor_execute", keep)
            with e.connect() as conn:
                plans = {
                    sql: "\n".join(r[0] for r in conn.exec_driver_sql(f"EXPLAIN {sql}", params))
                    for sql, params in seen
                    if "GROUP BY" in sql
                }
        finally:
            e.dispose()
    assert plans
    for sql, plan in plans.items():
        assert QUEUE_INDEX in plan, f"{sql}\n{plan}"


def test_migration_0011_adds_the_indexes_and_takes_them_back(engine: Engine) -> None:
    from alembic import command
    from alembic.config import Config
    from sqlalchemy import inspect

    from app.db.engine import MIGRATIONS

    def names() -> set[str]:
        i = inspect(engine)
        return {x["name"] or "" for t in ("objects", "reviews") for x in i.get_indexes(t)}

    assert {QUEUE_INDEX, "ix_reviews_user"} <= names()
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    for to in ("0010", "head"):
        with engine.begin() as conn:
            cfg.attributes["connection"] = conn
            (command.downgrade if to == "0010" else command.upgrade)(cfg, to)
        assert ({QUEUE_INDEX, "ix_reviews_user"} <= names()) == (to == "head")

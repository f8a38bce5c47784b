"""The writer role's owner and the api role's forwarding, in one process, on PostgreSQL.

Two :class:`~app.services.owner.StreamOwner` objects on one database are two writers;
their threads are not started, so each test drives them turn by turn
(``_turn``, ``_apply_rows``) and can stop one "mid-batch": rows read, memory
updated, the commit not yet made, the lease expired meanwhile.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from sqlalchemy import Engine, text

from app.db.engine import make_engine, migrate
from app.errors import Unavailable
from app.services import commands as c
from app.services.forward import Forwarder
from app.services.inbox import encode
from app.services.owner import LeasedRepository, StreamOwner
from app.settings import Settings
from tests.support.postgres import PG_SERVER_URL, postgres_database, require_postgres

LEASE = 2.5  # above the longest stall of a loaded machine (a kernel load holds the GIL)


@pytest.fixture
def pg() -> Iterator[tuple[Engine, Settings]]:
    require_postgres()
    with postgres_database("oscl_owner") as name:
        url = PG_SERVER_URL.format(db=name)
        settings = Settings(
            database_url=url,
            role="writer",
            learner="exemplar",
            stream_lease_s=LEASE,
            heartbeat_s=0.2,
            forward_timeout_s=0.5,
        )
        engine = make_engine(url)
        migrate(engine)
        try:
            yield engine, settings
        finally:
            engine.dispose()


def _owner(engine: Engine, settings: Settings, name: str) -> StreamOwner:
    return StreamOwner(LeasedRepository(engine), settings, owner=name)


def _beating(owner: StreamOwner) -> StreamOwner:
    """Its heartbeat thread only (the writer thread stays with the test)."""
    import threading

    owner._heartbeat = threading.Thread(target=owner._beat, daemon=True)
    owner._heartbeat.start()
    return owner


def _post(owner: StreamOwner, stream: str, x: list[float], ref: str) -> int:
    cmd = c.Insert((c.NewObject(stream, np.array(x, dtype=np.float32), source_ref=ref),))
    return owner.inbox.enqueue(stream, *encode(cmd))


def _q(engine: Engine, sql: str) -> list[Any]:
    with engine.connect() as conn:
        return list(conn.execute(text(sql)).all())


def test_a_writer_whose_lease_was_taken_mid_batch_commits_nothing(
    pg: tuple[Engine, Settings],
) -> None:
    engine, settings = pg
    a = _owner(engine, settings, "writer a")
    b = _beating(_owner(engine, settings, "writer b"))
    _post(a, "s", [1, 0, 0, 0], "o1")
    a._turn()  # claims s (free), applies the row
    assert a.holding() == {"s": 1}
    assert _q(engine, "SELECT source_ref FROM objects") == [("o1",)]

    row = _post(a, "s", [0, 1, 0, 0], "o2")
    rows = a.inbox.pending(a.holding(), 10)  # a reads the row and applies it in memory …
    time.sleep(LEASE + 0.3)  # … and is paused past its lease (SIGSTOP)
    b._turn()  # b takes the lapsed stream over, loads it from the store, applies the row
    assert b.holding() == {"s": 2}
    assert _q(engine, f"SELECT ok FROM inbox WHERE id = {row}") == [(True,)]
    assert a._apply_rows(rows) is False  # SIGCONT: a's commit is refused by the fence
    assert a.holding() == {}
    assert "s" not in a.sessions.by_name  # and its memory of the stream dropped
    stored = _q(engine, "SELECT source_ref, vertex FROM objects ORDER BY id")
    assert stored == [("o1", 0), ("o2", 1)]  # once each, in one sequence

    # b goes on; a, which wants the stream again, finds it held and stays out.
    _post(a, "s", [0, 0, 1, 0], "o3")
    a._turn()
    assert a.holding() == {}
    b._turn()
    assert [r[0] for r in _q(engine, "SELECT source_ref FROM objects ORDER BY id")] == [
        "o1",
        "o2",
        "o3",
    ]
    b._halt.set()


def test_a_lapsed_lease_refuses_the_commit_even_if_nobody_took_it(
    pg: tuple[Engine, Settings],
) -> None:
    engine, settings = pg
    a = _owner(engine, settings, "writer a")
    _post(a, "s", [1, 0, 0, 0], "o1")
    a._turn()
    _post(a, "s", [0, 1, 0, 0], "o2")
    rows = a.inbox.pending(a.holding(), 10)
    time.sleep(LEASE + 0.3)
    assert a._apply_rows(rows) is False
    assert _q(engine, "SELECT count(*) FROM objects") == [(1,)]
    _beating(a)
    a._turn()  # claims it again (a new epoch), reloads, applies the row once
    a._halt.set()
    assert a.holding() == {"s": 2}
    assert _q(engine, "SELECT source_ref, vertex FROM objects ORDER BY id") == [
        ("o1", 0),
        ("o2", 1),
    ]


def test_a_refused_command_is_done_with_its_error_and_the_rest_of_the_batch_commits(
    pg: tuple[Engine, Settings],
) -> None:
    engine, settings = pg
    a = _owner(engine, settings, "writer a")
    good = _post(a, "s", [1, 0, 0, 0], "o1")
    bad = _post(a, "s", [1, 0, 0], "o2")  # another dimension
    bogus = a.inbox.enqueue("s", "Answer", {"query_id": "x"}, None)
    a._turn()
    outcomes = {int(r[0]): (r[1], r[2]) for r in _q(engine, "SELECT id, ok, result FROM inbox")}
    assert outcomes[good][0] is True
    assert outcomes[bad][0] is False
    assert "DimensionMismatchError" in outcomes[bad][1]
    assert "holds 4-dimensional vectors, got 3" in outcomes[bad][1]
    assert outcomes[bogus][0] is False
    assert "malformed" in outcomes[bogus][1]


def test_an_api_without_a_writer_answers_503_and_the_write_is_never_stored(
    pg: tuple[Engine, Settings],
) -> None:
    engine, settings = pg
    fwd = Forwarder(engine, settings)
    fwd.start()
    try:
        t0 = time.monotonic()
        future = fwd.insert([c.NewObject("s", np.ones(4, dtype=np.float32))])
        with pytest.raises(Unavailable) as caught:
            future.result(10)
        assert 0.5 <= time.monotonic() - t0 < 5
        assert "no writer stored the write to stream 's' within 0.5 s" in str(caught.value)
        assert "it was not stored" in str(caught.value)
        assert caught.value.retry_after >= 1
        assert _q(engine, "SELECT count(*) FROM inbox") == [(0,)]  # cancelled
        # A writer that starts afterwards finds nothing to apply.
        a = _owner(engine, settings, "writer a")
        a._turn()
        assert _q(engine, "SELECT count(*) FROM objects") == [(0,)]
    finally:
        fwd.stop()


def test_an_api_with_a_running_writer_answers_with_the_owners_result(
    pg: tuple[Engine, Settings],
) -> None:
    from app.errors import NotFound
    from oscl_core.exceptions import DimensionMismatchError

    engine, settings = pg
    settings = settings.model_copy(update={"forward_timeout_s": 20.0})
    owner = _owner(engine, settings, "writer a")
    owner.start()
    fwd = Forwarder(engine, settings)
    fwd.start()
    try:
        [rec] = fwd.insert([c.NewObject("s", np.ones(4, dtype=np.float32))]).result(30)
        assert rec["stream"] == "s"
        assert _q(engine, "SELECT id FROM objects") == [(rec["id"],)]
        with pytest.raises(DimensionMismatchError):
            fwd.insert([c.NewObject("s", np.ones(3, dtype=np.float32))]).result(30)
        with pytest.raises(NotFound, match="no object 999"):
            fwd.set_label(999, "car", None).result(30)
        done = fwd.set_label(rec["id"], "car", None).result(30)
        assert done["changed"] >= 1
        deadline = time.monotonic() + 10
        while _q(engine, "SELECT count(*) FROM inbox") != [(0,)]:  # answered rows go
            assert time.monotonic() < deadline
            time.sleep(0.05)
    finally:
        fwd.stop()
        owner.stop()

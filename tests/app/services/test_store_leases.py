"""A writer beside API replicas (role writer) takes the store's leases as the truth.

Replicas claim queries in the store (:class:`~app.db.claims.QueryClaims`); the
writer then refuses an answer or a label for a query another supervisor holds there,
and a claim, lease or release that reaches it is done in the store. On a fresh
PostgreSQL database (skipped without one, unless ``OSCL_REQUIRE_POSTGRES=1``).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.db.accounts import Accounts
from app.db.claims import QueryClaims
from app.errors import Conflict
from app.services.writer import NewObject, Writer
from tests.app.conftest import make_settings, writer_opener
from tests.support.postgres import PG_SERVER_URL, postgres_database, require_postgres

STREAM = "s"
WAIT_S = 30.0


@pytest.fixture
def pg_url() -> Iterator[str]:
    require_postgres()
    with postgres_database("oscl_leases") as name:
        yield PG_SERVER_URL.format(db=name)


@pytest.fixture
def open_writer(tmp_path: Path, pg_url: str) -> Iterator[Callable[..., tuple[Writer, Any]]]:
    with writer_opener(make_settings(tmp_path, database_url=pg_url)) as open_:
        yield lambda **kw: open_(pg_url, **kw)


def _filled(w: Writer) -> None:
    rng = np.random.default_rng(8)
    xs = [rng.normal(0.0, 3.0, 4).astype(np.float32) for _ in range(30)]
    for i in range(0, 30, 3):
        w.insert([NewObject(stream=STREAM, vector=x) for x in xs[i : i + 3]]).result(WAIT_S)


def _now() -> datetime:
    return datetime.now(UTC)


def test_an_answer_for_a_query_another_holds_in_the_store_is_refused(open_writer: Any) -> None:
    w, repo = open_writer(role="writer")
    assert w.sessions.claims is not None
    _filled(w)
    accounts = Accounts(repo.engine)
    a = accounts.add_user("a", "supervisor", "not-a-real-hash")
    b = accounts.add_user("b", "supervisor", "not-a-real-hash")
    replica = QueryClaims(repo.engine, w.settings.lease_s)
    held = replica.claim(a, None, (), _now())
    assert held is not None
    qid = int(held["id"])
    center = int(held["object_id"])
    with pytest.raises(Conflict, match=f"query {qid} is leased by another supervisor"):
        w.answer(qid, "mug", b).result(WAIT_S)
    with pytest.raises(Conflict, match="leased by another supervisor"):
        w.set_label(center, "mug", b).result(WAIT_S)
    with pytest.raises(Conflict, match="leased by another supervisor"):
        w.label_many([(center, "mug")], b).result(WAIT_S)
    result = w.answer(qid, "mug", a).result(WAIT_S)
    assert result["query"]["status"] == "answered"
    assert replica.holder(qid) == (None, None)  # the answer's commit gives the lease back
    with pytest.raises(Conflict, match="already answered"):
        w.answer(qid, "cup", b).result(WAIT_S)


def test_claims_that_reach_the_writer_are_made_in_the_store(open_writer: Any) -> None:
    w, repo = open_writer(role="writer")
    _filled(w)
    accounts = Accounts(repo.engine)
    a = accounts.add_user("a", "supervisor", "not-a-real-hash")
    b = accounts.add_user("b", "supervisor", "not-a-real-hash")
    replica = QueryClaims(repo.engine, w.settings.lease_s)
    theirs = replica.claim(a, None, (), _now())
    assert theirs is not None
    mine = w.claim(None, b).result(WAIT_S)
    assert mine is not None
    assert mine["id"] != theirs["id"]
    assert replica.holder(int(mine["id"]))[0] == b
    with pytest.raises(Conflict, match="leased by another supervisor"):
        w.lease(int(theirs["id"]), b).result(WAIT_S)
    w.release(int(mine["id"]), b).result(WAIT_S)
    assert replica.holder(int(mine["id"])) == (None, None)
    # The sessions hold no lease of their own: the store's is the one checked.
    assert all(
        q.leased_by is None for st in w.sessions.by_name.values() for q in st.queries.values()
    )


def test_with_one_process_the_leases_stay_in_the_sessions(open_writer: Any) -> None:
    w, repo = open_writer()
    assert w.sessions.claims is None
    _filled(w)
    a = Accounts(repo.engine).add_user("a", "supervisor", "not-a-real-hash")
    got = w.claim(None, a).result(WAIT_S)
    assert got is not None
    st = w.sessions.by_name[STREAM]
    assert st.queries[int(got["id"])].leased_by == a
    until = st.queries[int(got["id"])].lease_expires
    assert until is not None
    assert until > _now() + timedelta(seconds=w.settings.lease_s / 2)


def test_an_api_replicas_leases_are_futures_done_in_the_store(open_writer: Any) -> None:
    from app.errors import NotFound, Unavailable
    from app.services.claims import StoreLeases

    w, repo = open_writer(role="writer")
    _filled(w)
    a = Accounts(repo.engine).add_user("a", "supervisor", "not-a-real-hash")
    leases = StoreLeases(repo.engine, w.settings.lease_s)
    try:
        got = leases.claim(STREAM, a).result(WAIT_S)
        assert got is not None
        assert leases.claims.holder(int(got["id"]))[0] == a
        assert leases.claim("no-such-stream", a).result(WAIT_S) is None
        with pytest.raises(NotFound, match="no query 999999"):
            leases.lease(999_999, a).result(WAIT_S)
        leases.release(int(got["id"]), a).result(WAIT_S)
        assert leases.claims.holder(int(got["id"])) == (None, None)
    finally:
        leases.close()
    # The store unreachable: a 503 naming it, not an internal error.
    from app.db.engine import make_engine

    gone = make_engine("postgresql+psycopg://postgres@127.0.0.1:1/nowhere")
    down = StoreLeases(gone, 60.0)
    try:
        with pytest.raises(Unavailable, match="the store's leases cannot be reached"):
            down.claim(None, a).result(WAIT_S)
    finally:
        down.close()
        gone.dispose()

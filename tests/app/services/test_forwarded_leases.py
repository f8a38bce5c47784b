"""A forwarded lease operation (claim, lease, release) and its caller's cancel, on PostgreSQL.

The owner applies ``Claim``, ``Lease`` and ``Release`` to the store's lease rows
(:class:`~app.db.claims.QueryClaims`, a transaction of their own) while it stages a
batch, before the group commit that marks the inbox row done. A caller whose bound
ran out cancels its row (:meth:`~app.db.inbox.Inbox.cancel`) and answers 503, "not
stored": so the owner takes such rows (:meth:`~app.db.inbox.Inbox.take`) before it
applies them, and a taken row can no longer be cancelled — its caller waits for the
outcome instead. The crash harness of the roles deployment
(``tests/integration/test_crash_roles.py``) checks the same from outside.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from concurrent.futures import Future
from typing import Any

import numpy as np
import pytest
from sqlalchemy import Engine, text

from app.db.accounts import Accounts
from app.db.engine import make_engine, migrate
from app.services import commands as c
from app.services.inbox import encode
from app.services.owner import LeasedRepository, StreamOwner
from app.settings import Settings
from tests.support.postgres import PG_SERVER_URL, postgres_database, require_postgres


@pytest.fixture
def pg() -> Iterator[tuple[Engine, Settings]]:
    require_postgres()
    with postgres_database("oscl_fwd_leases") as name:
        url = PG_SERVER_URL.format(db=name)
        settings = Settings(
            database_url=url,
            role="writer",
            learner="exemplar",
            stream_lease_s=5.0,
            heartbeat_s=0.2,
            forward_timeout_s=0.5,
        )
        engine = make_engine(url)
        migrate(engine)
        try:
            yield engine, settings
        finally:
            engine.dispose()


def _q(engine: Engine, sql: str) -> list[Any]:
    with engine.connect() as conn:
        return list(conn.execute(text(sql)).all())


@pytest.mark.parametrize("kind", ["Claim", "Lease"])
def test_a_lease_operation_its_caller_cancels_mid_batch_is_applied_whole_or_not_at_all(
    pg: tuple[Engine, Settings], kind: str
) -> None:
    engine, settings = pg
    owner = StreamOwner(LeasedRepository(engine), settings, owner="writer a")
    uid = Accounts(engine).add_user("sup", "supervisor", "not a hash")
    first = c.Insert((c.NewObject("s", np.array([1, 0, 0, 0], dtype=np.float32)),))
    owner.inbox.enqueue("s", *encode(first))
    owner._turn()  # claims s, stores the object: a center, with a pending query
    [(qid,)] = _q(engine, "SELECT id FROM queries WHERE status = 'pending'")

    op = c.Claim("s", uid, frozenset()) if kind == "Claim" else c.Lease(int(qid), uid)
    row = owner.inbox.enqueue("s", *encode(op))
    rows = owner.inbox.pending(owner.holding(), 10)
    cancelled: list[bool | None] = []
    stage = owner._stage

    def stage_then_cancel(batch: Any) -> Any:
        # The caller's bound runs out while the owner is applying the batch.
        out = stage(batch)
        cancelled.append(owner.inbox.cancel(row))
        return out

    owner._stage = stage_then_cancel  # type: ignore[method-assign]
    owner._apply_rows(rows)
    owner._stage = stage  # type: ignore[method-assign]
    owner._turn()  # a batch that failed is tried again

    [(leased_by,)] = _q(engine, f"SELECT leased_by FROM queries WHERE id = {qid}")
    done = _q(engine, f"SELECT ok FROM inbox WHERE id = {row}")
    if cancelled == [True]:  # the caller answered 503, "not stored"
        assert (leased_by, done) == (None, []), "a cancelled lease operation took a lease"
    else:  # the caller waits for the outcome: the lease, acknowledged
        assert cancelled == [None]
        assert (leased_by, done) == (uid, [(True,)])
    assert cancelled == [None], "a row being applied could be cancelled"
    owner._halt.set()


def test_a_caller_of_a_row_taken_by_a_writer_that_died_hears_504_not_forever(
    pg: tuple[Engine, Settings], monkeypatch: pytest.MonkeyPatch
) -> None:
    # A writer took a lease row (so that its caller could not cancel it) and died
    # before its commit; no writer comes back. The caller may not say "not stored"
    # (503): it waits for a takeover, and past OUTCOME_WAIT_S says the outcome is unknown.
    from app.errors import OutcomeUnknown
    from app.services import forward
    from app.services.forward import Forwarder

    engine, settings = pg
    monkeypatch.setattr(forward, "OUTCOME_WAIT_S", 1.0)
    uid = Accounts(engine).add_user("sup", "supervisor", "not a hash")
    fw = Forwarder(engine, settings)
    row = fw.inbox.enqueue("s", *encode(c.Lease(1, uid)))
    assert fw.inbox.take([row]) == {row}
    fw.start()
    try:
        # (On a daemon thread: a wait without its bound fails the test, not hangs it.)
        waiting: Future[Any] = Future()

        def wait() -> None:
            try:
                waiting.set_result(fw._wait(row, "s"))
            except Exception as exc:
                waiting.set_exception(exc)

        threading.Thread(target=wait, daemon=True).start()
        with pytest.raises(OutcomeUnknown, match="may or may not be stored"):
            waiting.result(timeout=30)
    finally:
        fw.stop()
    assert _q(engine, f"SELECT id FROM inbox WHERE id = {row}") == [(row,)]  # still pending

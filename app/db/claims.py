"""Query leases in the store: :class:`QueryClaims`, correct across API replicas.

With one process (role ``all``) the writer holds the leases in memory and writes
them in its group commits. With API replicas (role ``api``) no process sees every
supervisor, so the lease rows themselves are the truth:

* **claim** the most valuable free query in one statement,
  ``UPDATE queries SET leased_by, lease_expires_at WHERE id = (SELECT … ORDER BY
  coalesce(priority, cluster_size) DESC, id LIMIT 1 FOR UPDATE SKIP LOCKED)
  RETURNING …``: two replicas claiming at once lock different rows (a row another
  claim holds is skipped, not waited on), and a row leased meanwhile fails the
  subquery's condition on its committed version, so no query is handed to two
  supervisors. The order is the queue's (:class:`~app.db.reads.QueryReads`): the
  stored priority (the default learner's expected gain, as the writer last stored
  it), else the cluster size, then the oldest.
* **one lease per supervisor**: each claim, lease and release of a supervisor runs
  under a transaction-level advisory lock on that supervisor (PostgreSQL), and gives
  back, in the same transaction, every other pending query the supervisor holds.
  Two claims of one supervisor through two replicas therefore run one after the
  other, and the second gives back what the first took.
* **the answer path** checks the stored lease (:meth:`QueryClaims.check`): the
  writer refuses an answer to a query another supervisor holds
  (:mod:`app.services.apply`); and a query is answered once anyway, since its
  stream's one owner refuses a second answer.

An expired lease is free: a claim takes it, as the writer's memory does.
"""

from __future__ import annotations

from collections.abc import Collection
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import Connection, Engine, func, or_, select, text, update

from ..errors import Conflict, NotFound
from .tables import queries_t, streams_t

__all__ = ["CLAIMS_LOCK_CLASS", "QueryClaims"]

# The first key of the per-supervisor advisory lock ("oscl" as an int4); the second is
# the user id. (The two-key locks never meet the one-key ones of app.db.ownership.)
CLAIMS_LOCK_CLASS = 0x6F73636C


class QueryClaims:
    """Claim, lease and release label queries in the store (one lease per supervisor).

    Parameters
    ----------
    engine : the store (PostgreSQL for replicas; SQLite works, one process at a time).
    lease_s : how long a lease runs (``OSCL_LEASE_S``).
    """

    def __init__(self, engine: Engine, lease_s: float) -> None:
        self.engine = engine
        self.lease_s = lease_s
        self._pg = engine.dialect.name == "postgresql"

    def _lock(self, conn: Connection, user_id: int) -> None:
        if self._pg:
            conn.execute(
                text("SELECT pg_advisory_xact_lock(:c, :u)"),
                {"c": CLAIMS_LOCK_CLASS, "u": user_id},
            )

    @staticmethod
    def _release_others(conn: Connection, user_id: int, keep: int | None) -> None:
        q = queries_t
        cond = [q.c.leased_by == user_id, q.c.status == "pending"]
        if keep is not None:
            cond.append(q.c.id != keep)
        conn.execute(update(q).where(*cond).values(leased_by=None, lease_expires_at=None))

    def claim(
        self, user_id: int, stream: str | None, skip: Collection[int], now: datetime
    ) -> dict[str, Any] | None:
        """Lease the most valuable free query (of ``stream``, else of any stream not
        archived) to ``user_id``; its row, or None if none is free. Either way the
        supervisor holds no other lease afterwards (a stream that does not exist
        changes nothing)."""
        q, s = queries_t, streams_t
        until = now + timedelta(seconds=self.lease_s)
        with self.engine.begin() as conn:
            if stream is not None:
                known = conn.execute(select(s.c.id).where(s.c.name == stream)).first()
                if known is None:
                    return None
            self._lock(conn, user_id)
            pick = (
                select(q.c.id)
                .join(s, s.c.id == q.c.stream_id)
                .where(
                    q.c.status == "pending",
                    or_(
                        q.c.leased_by.is_(None),
                        q.c.leased_by == user_id,
                        q.c.lease_expires_at <= now,
                    ),
                )
                .order_by(func.coalesce(q.c.priority, q.c.cluster_size).desc(), q.c.id)
                .limit(1)
                .with_for_update(of=q, skip_locked=True)
            )
            if stream is not None:
                pick = pick.where(s.c.name == stream)
            else:
                pick = pick.where(s.c.archived_at.is_(None))
            if skip:
                pick = pick.where(q.c.id.not_in(list(skip)))
            row = (
                conn.execute(
                    update(q)
                    .where(q.c.id == pick.scalar_subquery())
                    .values(leased_by=user_id, lease_expires_at=until)
                    .returning(q.c.id, q.c.stream_id, q.c.object_id, q.c.lease_expires_at)
                )
                .mappings()
                .first()
            )
            self._release_others(conn, user_id, None if row is None else int(row["id"]))
        return None if row is None else {**row, "leased_by": user_id}

    def lease(self, query_id: int, user_id: int, now: datetime) -> dict[str, Any]:
        """Lease one given query to ``user_id`` (NotFound; Conflict if it is not pending
        or another supervisor holds it); the supervisor's other lease is given back."""
        q = queries_t
        until = now + timedelta(seconds=self.lease_s)
        with self.engine.begin() as conn:
            self._lock(conn, user_id)
            row = (
                conn.execute(
                    select(q.c.status, q.c.leased_by, q.c.lease_expires_at)
                    .where(q.c.id == query_id)
                    .with_for_update()
                )
                .mappings()
                .first()
            )
            _refuse(query_id, row, user_id, now, pending=True)
            conn.execute(
                update(q)
                .where(q.c.id == query_id)
                .values(leased_by=user_id, lease_expires_at=until)
            )
            self._release_others(conn, user_id, query_id)
        return {"id": query_id, "leased_by": user_id, "lease_expires_at": until}

    def release(self, query_id: int, user_id: int) -> dict[str, Any]:
        """Give back the lease ``user_id`` holds on a query (nothing if another holds it)."""
        q = queries_t
        with self.engine.begin() as conn:
            self._lock(conn, user_id)
            found = conn.execute(select(q.c.id).where(q.c.id == query_id)).first()
            if found is None:
                raise NotFound(f"no query {query_id}")
            conn.execute(
                update(q)
                .where(q.c.id == query_id, q.c.leased_by == user_id)
                .values(leased_by=None, lease_expires_at=None)
            )
        return {"id": query_id}

    def check(self, query_id: int, user_id: int | None, now: datetime) -> None:
        """Refuse (Conflict) to act on a query another supervisor holds an unexpired
        lease on, as the store says; a query the store lacks is the caller's concern."""
        q = queries_t
        with self.engine.connect() as conn:
            row = (
                conn.execute(
                    select(q.c.status, q.c.leased_by, q.c.lease_expires_at).where(
                        q.c.id == query_id
                    )
                )
                .mappings()
                .first()
            )
        if row is not None:
            _refuse(query_id, row, user_id, now, pending=False)

    def holder(self, query_id: int) -> tuple[int | None, datetime | None]:
        """Who holds a query's lease and until when, as stored."""
        q = queries_t
        with self.engine.connect() as conn:
            row = conn.execute(
                select(q.c.leased_by, q.c.lease_expires_at).where(q.c.id == query_id)
            ).first()
        if row is None:
            raise NotFound(f"no query {query_id}")
        return (None if row[0] is None else int(row[0])), row[1]


def _refuse(query_id: int, row: Any, user_id: int | None, now: datetime, *, pending: bool) -> None:
    if row is None:
        raise NotFound(f"no query {query_id}")
    if pending and row["status"] != "pending":
        raise Conflict(f"query {query_id} is {row['status']}, not pending")
    until = row["lease_expires_at"]
    if until is not None and until.tzinfo is None:  # (SQLite keeps no zone: UTC)
        until = until.replace(tzinfo=now.tzinfo)
    if row["leased_by"] not in (None, user_id) and until is not None and until > now:
        raise Conflict(
            f"query {query_id} is leased by another supervisor until {until.isoformat()}"
        )

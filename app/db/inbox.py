"""The forwarded writes in the store: the ``inbox`` table and its notifications (PostgreSQL).

An ``--role api`` process inserts one row per write (:meth:`Inbox.enqueue`: the
command's kind, JSON body and raw blob, from :mod:`app.services.inbox`) and sends
``NOTIFY oscl_inbox`` with the stream's name in the same transaction. The stream's
owner (``--role writer``, :mod:`app.services.owner`) reads its streams' undone rows
in id order (:meth:`Inbox.pending`), applies them, and in the transaction of its group
commit marks each done with its outcome (:meth:`Inbox.finish`, which locks them) and
sends ``NOTIFY oscl_done`` with their ids. The api process
answers its caller from the row (:meth:`Inbox.outcome`) once it is done, and deletes it.

Rows are taken by stream lease, not by ``SKIP LOCKED``: one stream's rows must be
applied in order by its one owner, and a writer that skipped a row locked by a
stopped predecessor would apply the next one first. Only the lease holder reads a
stream's rows; a predecessor still holding some in an open transaction is fenced
(its commit fails, :mod:`app.db.leases`), and the lock in the new owner's commit
waits for that transaction to end, so a row is applied at most once.

A forwarded write is never acknowledged unless stored, and a 503 means it was not:
a caller that waited too long cancels its row (:meth:`Inbox.cancel`, which deletes
it only while it is undone, unlocked and not taken); if it is locked (being committed)
or taken the caller waits for the outcome instead. The owner *takes* a row
(:meth:`Inbox.take`, committed at once) before it applies a command whose effect is
stored outside the group commit — a claim, lease or release of a query, which
:class:`~app.db.claims.QueryClaims` writes in a transaction of its own — so that a
caller can never be told "not stored" about a lease that was taken.
"""

from __future__ import annotations

import contextlib
import json
import logging
import threading
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

from sqlalchemy import Connection, Engine, text
from sqlalchemy.engine import make_url
from sqlalchemy.exc import DBAPIError

from ..clock import utcnow

__all__ = ["DONE_CHANNEL", "INBOX_CHANNEL", "Inbox", "InboxRow", "Listener", "Outcome"]

log = logging.getLogger("oscl.inbox")

INBOX_CHANNEL = "oscl_inbox"  # payload: the stream with a new row
DONE_CHANNEL = "oscl_done"  # payload: the done rows' ids, comma-separated (or empty)
_NOTIFY_MAX = 7900  # bytes of a NOTIFY payload (the server's limit is 8000)
TAKEN = "taken"  # the ``batch`` of an undone row its owner has begun to apply


@dataclass(frozen=True)
class InboxRow:
    id: int
    stream: str
    kind: str
    body: dict[str, Any]
    blob: bytes | None


@dataclass(frozen=True)
class Outcome:
    """A done row: ``ok`` and the result's JSON, or not ok and the error's JSON."""

    ok: bool
    result: str | None


class Inbox:
    """The inbox's SQL over one engine (both sides use it)."""

    def __init__(self, engine: Engine) -> None:
        self.engine = engine

    # ------------------------------------------------------------ api side
    def enqueue(self, stream: str, kind: str, body: dict[str, Any], blob: bytes | None) -> int:
        """Store one forwarded command and wake the writers; its row id."""
        with self.engine.begin() as conn:
            row_id = conn.execute(
                text(
                    "INSERT INTO inbox (stream, kind, body, blob, created_at) "
                    "VALUES (:stream, :kind, :body, :blob, :now) RETURNING id"
                ),
                {
                    "stream": stream,
                    "kind": kind,
                    "body": json.dumps(body, separators=(",", ":")),
                    "blob": blob,
                    "now": utcnow(),
                },
            ).scalar_one()
            conn.execute(text("SELECT pg_notify(:c, :p)"), {"c": INBOX_CHANNEL, "p": stream})
        return int(row_id)

    def outcome(self, row_id: int) -> Outcome | None:
        """The row's outcome once it is done; None while it is not."""
        with self.engine.connect() as conn:
            row = conn.execute(
                text("SELECT done_at IS NOT NULL, ok, result FROM inbox WHERE id = :id"),
                {"id": row_id},
            ).first()
        if row is None or not row[0]:
            return None
        return Outcome(bool(row[1]), row[2])

    def cancel(self, row_id: int) -> bool | None:
        """Delete the row if it is still undone, not taken and nobody is committing it:
        True (it will never be applied); False if it is done (or gone); None if a commit
        holds it or its owner took it (:meth:`take`): its outcome is to be waited for."""
        try:
            with self.engine.begin() as conn:
                conn.execute(text("SET LOCAL lock_timeout = '200ms'"))
                gone = conn.execute(
                    text(
                        "DELETE FROM inbox WHERE id = :id AND done_at IS NULL "
                        "AND batch IS DISTINCT FROM :taken"
                    ),
                    {"id": row_id, "taken": TAKEN},
                ).rowcount
                if gone == 1:
                    return True
                taken = conn.execute(
                    text("SELECT 1 FROM inbox WHERE id = :id AND done_at IS NULL"),
                    {"id": row_id},
                ).first()
        except DBAPIError as exc:
            if getattr(exc.orig, "sqlstate", None) == "55P03":  # lock_not_available
                return None
            raise
        return None if taken is not None else False

    def forget(self, row_id: int) -> None:
        """Delete a done row once its caller has its answer."""
        with self.engine.begin() as conn:
            conn.execute(text("DELETE FROM inbox WHERE id = :id"), {"id": row_id})

    # --------------------------------------------------------- owner side
    def pending_streams(self) -> list[str]:
        """The streams that have undone rows."""
        with self.engine.connect() as conn:
            rows = conn.execute(
                text("SELECT DISTINCT stream FROM inbox WHERE done_at IS NULL")
            ).scalars()
            return [str(s) for s in rows]

    def pending(self, streams: Iterable[str], limit: int) -> list[InboxRow]:
        """Up to ``limit`` undone rows of these streams, in id order (no lock taken)."""
        names = sorted(set(streams))
        if not names:
            return []
        with self.engine.connect() as conn:
            rows = conn.execute(
                text(
                    "SELECT id, stream, kind, body, blob FROM inbox "
                    "WHERE done_at IS NULL AND stream = ANY(CAST(:names AS text[])) "
                    "ORDER BY id LIMIT :n"
                ),
                {"names": names, "n": limit},
            ).all()
        return [InboxRow(int(r[0]), str(r[1]), str(r[2]), json.loads(r[3]), r[4]) for r in rows]

    def take(self, ids: Iterable[int]) -> set[int]:
        """Mark these undone rows taken, so that their callers can no longer cancel them
        (committed before the owner applies them); the ids still undone (a row its
        caller cancelled first is gone, and must not be applied)."""
        wanted = sorted(set(ids))
        if not wanted:
            return set()
        with self.engine.begin() as conn:
            rows = conn.execute(
                text(
                    "UPDATE inbox SET batch = :taken WHERE id = ANY(CAST(:ids AS bigint[])) "
                    "AND done_at IS NULL RETURNING id"
                ),
                {"ids": wanted, "taken": TAKEN},
            ).scalars()
            return {int(i) for i in rows}

    @staticmethod
    def finish(
        conn: Connection, outcomes: Sequence[tuple[int, bool, str]], marker: str
    ) -> set[int]:
        """In the group commit: mark the rows done with their outcomes and say so; the ids
        it marked. The update locks each row (waiting for a commit that holds one) and
        leaves out one that is done or gone meanwhile (cancelled by its caller)."""
        if not outcomes:
            return set()
        done = conn.execute(
            text(
                "UPDATE inbox SET done_at = clock_timestamp(), ok = v.ok, result = v.result, "
                "batch = :batch FROM unnest(CAST(:ids AS bigint[]), CAST(:oks AS boolean[]), "
                "CAST(:results AS text[])) AS v(id, ok, result) "
                "WHERE inbox.id = v.id AND inbox.done_at IS NULL RETURNING inbox.id"
            ),
            {
                "ids": [i for i, _, _ in outcomes],
                "oks": [ok for _, ok, _ in outcomes],
                "results": [r for _, _, r in outcomes],
                "batch": marker,
            },
        ).scalars()
        marked = {int(i) for i in done}
        payload = ",".join(str(i) for i in sorted(marked))
        if len(payload) > _NOTIFY_MAX:
            payload = ""  # the waiters read their rows
        conn.execute(text("SELECT pg_notify(:c, :p)"), {"c": DONE_CHANNEL, "p": payload})
        return marked


class Listener:
    """A thread that ``LISTEN``s on one channel and calls ``on_notify(payload)``.

    A connection that fails is opened again after a second; meanwhile the callers'
    polling carries on (``on_notify(None)`` is called after each reconnection, so that
    nothing sent while it was away is waited for longer than a poll).
    """

    def __init__(self, url: str, channel: str, on_notify: Callable[[str | None], None]) -> None:
        self.conninfo = make_url(url).set(drivername="postgresql").render_as_string(False)
        self.channel = channel
        self.on_notify = on_notify
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._conn: Any = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name=f"oscl-{self.channel}", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(3.0)

    def _run(self) -> None:
        import psycopg

        while not self._stop.is_set():
            try:
                with psycopg.connect(self.conninfo, autocommit=True, connect_timeout=5) as conn:
                    conn.execute(f"LISTEN {self.channel}")
                    self.on_notify(None)
                    while not self._stop.is_set():
                        for n in conn.notifies(timeout=0.5):
                            self.on_notify(n.payload)
            except Exception:
                log.debug("listening on %s failed; again in 1 s", self.channel, exc_info=True)
                with contextlib.suppress(Exception):
                    self.on_notify(None)
                self._stop.wait(1.0)

"""Events across processes: :class:`Relay` brings other processes' commits to this one's hub.

A process that serves WebSockets but writes nothing (``oscl serve --role api``) sees
no commit of its own. Every group commit that writes events on PostgreSQL sends one
``NOTIFY oscl_events`` in its transaction (:meth:`app.db.repository.Repository.write`),
delivered when it commits, with its last event id and its streams. The relay holds
one dedicated connection (psycopg, autocommit) that listens (``LISTEN``) on that channel; on
each notification it reads the logged events after the last id it pushed, in id
order (:meth:`~app.db.reads.EventReads.events_after`), and publishes them into the
hub, which queues them for its clients as the writer's own events are queued.

Gap-free, because the store is the source of truth and the notification only a wake-up:

* the relay's cursor is the last id it *published*; it reads ``id > cursor`` and
  advances over what it read, so a notification lost, merged or late costs latency,
  never an event. With nothing heard for ``poll_s`` it reads anyway (the polling
  fallback);
* event ids become visible in id order, across writers: each commit numbers its
  events inside its transaction under an advisory lock held until it commits
  (:mod:`app.db.ids`), so once id *n* is visible no smaller id can appear later;
* on a lost connection (the database restarted, the socket cut) it reconnects every
  ``retry_s``, listens again and only then catches up from its cursor, so a
  commit made while it was away is read and one made during the catch-up is
  notified.

A relay starts at the newest logged id (clients replay older events with
``?after=``, as from any process). The hub drops a client that falls behind
(close 1013); it reconnects with ``?after=`` and replays from the log.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

from sqlalchemy import Engine

from ..db.reads.events import EventReads
from ..db.repository import EVENTS_CHANNEL

__all__ = ["Relay", "conninfo"]

log = logging.getLogger("oscl.relay")

Publish = Callable[[list[dict[str, Any]]], None]


def conninfo(engine: Engine) -> str:
    """The libpq connection string of ``engine``'s database (a SQLAlchemy URL without
    its driver name), for a connection of its own outside the engine's pool."""
    return engine.url.set(drivername="postgresql").render_as_string(hide_password=False)


class Relay:
    """LISTEN for committed events and publish them, in id order, gap-free (a thread).

    Parameters
    ----------
    engine : the PostgreSQL store (its pool serves the reads of the event rows).
    publish : called with each page of new events, in id order, from the relay's
        thread (``Hub.publish_threadsafe``).
    after : the id to start after; ``None``: the newest logged event at :meth:`start`.
    poll_s : read the log this often even without a notification.
    retry_s : wait this long between attempts to reconnect.
    page : events read per query.
    """

    def __init__(
        self,
        engine: Engine,
        publish: Publish,
        *,
        after: int | None = None,
        poll_s: float = 2.0,
        retry_s: float = 1.0,
        page: int = 1000,
    ) -> None:
        if engine.dialect.name != "postgresql":
            raise ValueError("the relay listens on PostgreSQL only (one process serves SQLite)")
        self.engine = engine
        self.publish = publish
        self.reads = EventReads(engine)
        self.last = -1 if after is None else after
        self.poll_s = poll_s
        self.retry_s = retry_s
        self.page = page
        self.connected = False
        self.connects = 0  # how many times it has (re)connected
        self.relayed = 0  # events published
        self._conninfo = conninfo(engine)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._conn: Any = None  # the listening connection, while it is open

    # ------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Start at the cursor (``after``, else the newest logged id) and listen."""
        if self.last < 0:
            self.last = self.reads.last_event_id()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="oscl-relay", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    @property
    def backend_pid(self) -> int | None:
        """The server process of the listening connection (None while disconnected)."""
        conn = self._conn
        return None if conn is None else int(conn.info.backend_pid)

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # ------------------------------------------------------------ the loop
    def _run(self) -> None:
        import psycopg

        while not self._stop.is_set():
            try:
                with psycopg.connect(self._conninfo, autocommit=True, connect_timeout=10) as conn:
                    self._conn = conn
                    conn.execute(f"LISTEN {EVENTS_CHANNEL}")
                    self.connected = True
                    self.connects += 1
                    if self.connects > 1:
                        log.info("event relay reconnected; catching up after %d", self.last)
                    self._listen(conn)
            except Exception as exc:
                if self._stop.is_set():
                    break
                if self.connected or self.connects == 0:
                    log.warning("event relay lost the database (%s); retrying", _short(exc))
                self.connected = False
                self._stop.wait(self.retry_s)
            finally:
                self._conn = None
                self.connected = False

    def _listen(self, conn: Any) -> None:
        # Listening already: a commit during this catch-up is notified, none is lost.
        self.catch_up()
        polled = time.monotonic()
        while not self._stop.is_set():
            woke = any(True for _ in conn.notifies(timeout=min(0.5, self.poll_s), stop_after=1))
            if woke:
                # Several commits may have notified: one read takes them all.
                for _ in conn.notifies(timeout=0.0):
                    pass
            if woke or time.monotonic() - polled >= self.poll_s:
                self.catch_up()
                polled = time.monotonic()
            if conn.closed:
                raise ConnectionError("the listening connection was closed")

    def catch_up(self) -> int:
        """Publish every logged event after the cursor, page by page; how many."""
        n = 0
        while True:
            rows = self.reads.events_after(self.last, self.page)
            if rows:
                self.publish(rows)
                self.last = rows[-1]["id"]
                self.relayed += len(rows)
                n += len(rows)
            if len(rows) < self.page:
                return n


def _short(exc: BaseException) -> str:
    text = str(getattr(exc, "orig", exc)) or type(exc).__name__
    return " ".join(text.split())[:200]

"""The writer role: a :class:`~app.services.writer.Writer` that owns streams by lease.

``oscl serve --role writer`` (PostgreSQL). Several such processes share one
database; each stream has one owner at a time (:mod:`app.db.leases`), which alone
applies the stream's commands, in order, with the same sessions, staging and group
commit as the single process. Its commands come from the store's inbox
(:mod:`app.db.inbox`), put there by the api processes (:mod:`app.services.forward`).

Three threads:

* the **writer thread** (:meth:`StreamOwner._run`), woken by ``NOTIFY oscl_inbox`` or
  every ``POLL_S``: it drops the streams whose lease was lost, claims the streams
  that have undone rows and no live owner (a stream nobody owned yet, or a dead
  writer's), and also the streams whose lease expired (taking a dead writer's streams
  within a lease TTL and a heartbeat), loads each claimed stream from the store, then
  takes up to ``commit_batch`` undone rows of its streams in id order and applies them
  as one group commit. Inside that commit's transaction (``Repository.fence_in``) it
  checks its lease of every stream the batch touches (owner, epoch, not expired), locks
  the rows, and marks each done with its result or refusal; the commit sends
  ``NOTIFY oscl_done``. A claim, lease or release of a query is stored at once, outside
  that commit (:class:`~app.db.claims.QueryClaims`): its row is first *taken*
  (:meth:`~app.db.inbox.Inbox.take`), so that its caller can no longer cancel it and
  answer 503 ("not stored") about a lease that was taken; a taken row whose commit
  fails is applied again, and its caller answered from the last application.
  A refused lease (:class:`~app.db.leases.StreamsLost`) drops those streams from memory
  and leaves their rows undone, for the new owner, which reloads the graph from the
  store; a store fault reloads the touched streams and the rows are tried again. Rows
  done are never applied again, whichever way the commit was reported: "stored or not"
  is the rows' own state.
* the **heartbeat** renews the held leases every ``heartbeat_s`` (a lease lasts
  ``stream_lease_s``) and lists the expired leases of other writers;
* the **listener** (``LISTEN oscl_inbox``) wakes the writer thread.

A stopped writer (SIGSTOP) renews nothing; once its leases expire another writer takes
its streams, and after SIGCONT its heartbeat finds them lost and any commit it tries
is refused by the fence.
"""

from __future__ import annotations

import logging
import os
import secrets
import socket
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from typing import Any

from sqlalchemy import Connection

from oscl_core.exceptions import InvalidInputError

from ..db.faults import classify
from ..db.inbox import INBOX_CHANNEL, Inbox, InboxRow, Listener
from ..db.leases import StreamLeases, StreamsLost
from ..db.repository import Repository, WriteSet
from ..errors import Unavailable
from ..settings import Settings
from . import commands as c
from .commands import Queued
from .inbox import decode, encode_error, encode_result
from .writer import Writer

__all__ = ["LeasedRepository", "StreamOwner"]

log = logging.getLogger("oscl.writer")
POLL_S = 0.25  # the writer thread looks at the inbox at least this often
# Commands whose effect is stored outside the group commit (app.db.claims, at once):
# their rows are taken before they are applied (Inbox.take), so no caller cancels one
# that already leased a query.
OUTSIDE_THE_COMMIT = frozenset({"Claim", "Lease", "Release"})
RETRY_S = 1.0  # after a failed commit, before its rows are tried again
SCAN_S = 1.0  # the inbox is scanned for streams nobody holds at least this often


class LeasedRepository(Repository):
    """The writer role's store: each group commit is fenced by the stream leases and the
    inbox rows (``fence_hook``, first in its transaction), not by ``writer_lease``."""

    fence_hook: Callable[[Connection, str], None] | None = None

    def _fence(self, conn: Connection, values: dict[str, Any]) -> None:
        marker = values.get("last_batch")
        if self.fence_hook is None or marker is None:
            raise Unavailable("this writer's store is not fenced yet")
        self.fence_hook(conn, str(marker))


class StreamOwner(Writer):
    """The writer of the writer role (see the module's docstring)."""

    def __init__(
        self,
        repo: Repository,
        settings: Settings,
        publish: Callable[[list[dict[str, Any]]], None] | None = None,
        owner: str | None = None,
    ) -> None:
        super().__init__(repo, settings, publish)
        # Several writers share the sequences: no rewind (app.db.ids), and each load of
        # a stream drops the blocks in hand, so a stream's ids grow across owners.
        self.sessions.ids.rewind = False
        self.owner = owner or (
            f"oscl writer pid {os.getpid()} on {socket.gethostname()} {secrets.token_hex(3)}"
        )
        self.leases = StreamLeases(repo.engine, self.owner, settings.stream_lease_s)
        self.inbox = Inbox(repo.engine)
        self.held: dict[str, int] = {}  # stream → epoch; guarded by _lock
        self._lock = threading.Lock()
        self._lost: set[str] = set()  # found by the heartbeat, dropped by the writer thread
        self._expired: set[str] = set()  # other writers' lapsed leases, to take over
        self._wake = threading.Event()
        self._halt = threading.Event()
        self._heartbeat: threading.Thread | None = None
        self._listener = Listener(
            repo.engine.url.render_as_string(False), INBOX_CHANNEL, self._notified
        )
        # Streams named by NOTIFY oscl_inbox that this writer does not hold; the inbox is
        # also scanned for unowned streams every SCAN_S (a NOTIFY may be missed).
        self._named: set[str] = set()
        self._scanned = 0.0
        if isinstance(repo, LeasedRepository):
            repo.fence_hook = self._fence_in
        self._rows: list[InboxRow] = []  # the batch being committed (writer thread)
        self._outcomes: list[tuple[int, bool, str]] = []
        self._touched_names: set[str] = set()
        self.commits = 0  # group commits stored

    # ------------------------------------------------------------ lifecycle
    def load(self) -> None:
        """Nothing at start: streams are loaded as they are claimed."""
        self.loaded_s = 0.0

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="oscl-writer", daemon=True)
        self._thread.start()
        self._heartbeat = threading.Thread(target=self._beat, name="oscl-leases", daemon=True)
        self._heartbeat.start()
        self._listener.start()

    def stop(self, timeout: float = 30.0) -> None:
        """Finish the batch in hand, then let every lease go (others take them at once)."""
        if self._thread is None:
            return
        self._halt.set()
        self._wake.set()
        self._thread.join(timeout)
        self._thread = None
        if self._heartbeat is not None:
            self._heartbeat.join(timeout)
        self._listener.stop()
        with self._lock:
            held, self.held = dict(self.held), {}
        try:
            self.leases.release(held)
        except Exception:
            log.warning("letting the stream leases go failed; they expire", exc_info=True)

    def submit(self, command: c.Command) -> Future[Any]:
        """Not for this writer: its commands come from the inbox (app.services.forward)."""
        future: Future[Any] = Future()
        future.set_exception(Unavailable("the writer role takes its commands from the inbox"))
        return future

    @property
    def backlog(self) -> int:
        return len(self._rows)

    def holding(self) -> dict[str, int]:
        with self._lock:
            return dict(self.held)

    def _notified(self, stream: str | None) -> None:
        if stream is None:  # (re)connected: look at everything
            self._scanned = 0.0
        elif stream not in self.held:
            with self._lock:
                self._named.add(stream)
        self._wake.set()

    # ------------------------------------------------------------ heartbeat
    def _beat(self) -> None:
        every = self.settings.heartbeat_s
        while not self._halt.wait(every):
            held = self.holding()
            try:
                lost = self.leases.renew(held)
                expired = self.leases.expired()
            except Exception as exc:
                self.health.failed(classify(exc, self._folder))
                continue
            with self._lock:
                for name in lost:
                    if self.held.get(name) == held[name]:
                        del self.held[name]
                        self._lost.add(name)
                self._expired.update(expired)
            if lost:
                log.warning("stream leases lost: %s", ", ".join(sorted(lost)))
            if lost or expired:
                self._wake.set()

    # ------------------------------------------------------------ the loop
    def _run(self) -> None:
        import numba

        most = int(getattr(numba.config, "NUMBA_NUM_THREADS", 1))
        numba.set_num_threads(min(self.settings.writer_threads, most))
        while not self._halt.is_set():
            self._wake.wait(POLL_S)
            self._wake.clear()
            try:
                self._turn()
            except Exception as exc:  # the store is away, or a bug: keep the thread
                log.debug("the writer's turn failed", exc_info=True)
                self.health.failed(classify(exc, self._folder))
                self._halt.wait(RETRY_S)

    def _turn(self) -> None:
        self._drop_lost()
        self._claim_wanted()
        names = set(self.holding())
        if not names:
            return
        rows = self.inbox.pending(names, self.settings.commit_batch)
        if not rows:
            return
        if self._apply_rows(rows) and len(rows) == self.settings.commit_batch:
            self._wake.set()  # more are waiting
        elif self.health.fault is not None:
            self._halt.wait(RETRY_S)

    def _drop_lost(self) -> None:
        with self._lock:
            lost, self._lost = self._lost, set()
        for name in lost:
            self.sessions.by_name.pop(name, None)

    def _drop(self, names: list[str]) -> None:
        with self._lock:
            for name in names:
                self.held.pop(name, None)
        for name in names:
            self.sessions.by_name.pop(name, None)

    def _claim_wanted(self) -> None:
        """Claim the streams with undone rows and the lapsed ones; load what was granted."""
        with self._lock:
            expired, self._expired = self._expired, set()
            named, self._named = self._named, set()
            mine = set(self.held)
        wanted = named | expired
        if time.monotonic() - self._scanned >= SCAN_S:
            wanted |= set(self.inbox.pending_streams())
            self._scanned = time.monotonic()
        wanted -= mine
        if not wanted:
            return
        granted = self.leases.claim(wanted)
        if not granted:
            return
        t0 = time.perf_counter()
        with self._lock:  # renewed from now on: a load may take longer than a lease
            self.held.update(granted)
        try:
            self._load_streams(set(granted))
        except Exception:
            self._drop(list(granted))
            self.leases.release(granted)  # let another (or this one, later) try
            raise
        log.info(
            "streams claimed",
            extra={"streams": sorted(granted), "load_s": round(time.perf_counter() - t0, 3)},
        )

    def _load_streams(self, names: set[str]) -> None:
        """Build these streams' sessions from the store (a new one has none yet)."""
        ids = {int(r["id"]) for r in self.repo.streams() if r["name"] in names}
        for name in names:
            self.sessions.by_name.pop(name, None)
        self.sessions.load(only=ids)

    def _reload_streams(self, ids: set[int]) -> bool:
        """Rebuild the touched streams that this writer still holds (never another's)."""
        held = set(self.holding())
        for name in [n for n, st in self.sessions.by_name.items() if n not in held]:
            del self.sessions.by_name[name]
        try:
            rows = self.repo.streams()
        except Exception as exc:
            self._went_stale(exc)
            return False
        mine = {int(r["id"]) for r in rows if r["name"] in held}
        # A stream made by the failed batch is not in the store: it goes.
        for name in [n for n, st in self.sessions.by_name.items() if st.id in ids]:
            del self.sessions.by_name[name]
        return super()._reload_streams(ids & mine)

    def _reload(self) -> bool:
        """After a failure: the held streams again from the store (never another's)."""
        self.sessions.clear()
        try:
            self._load_streams(set(self.holding()))
        except Exception as exc:
            log.debug("reloading the streams failed", exc_info=True)
            self._went_stale(exc)
            return False
        self._stale = None
        return True

    # --------------------------------------------------------- one batch
    def _apply_rows(self, rows: list[InboxRow], alone: bool = False) -> bool:
        """Apply ``rows`` as one group commit; whether it was stored."""
        if self._stale is not None and not self._reload():
            return False
        outside = [row.id for row in rows if row.kind in OUTSIDE_THE_COMMIT]
        if outside:
            kept = self.inbox.take(outside)
            # Cancelled by their callers meanwhile: gone, and not to be applied.
            rows = [row for row in rows if row.kind not in OUTSIDE_THE_COMMIT or row.id in kept]
            if not rows:
                return True
        batch: list[Queued] = []
        refused: list[tuple[int, bool, str]] = []
        applied: list[InboxRow] = []
        for row in rows:
            try:
                batch.append(Queued(decode(row.kind, row.body, row.blob)))
                applied.append(row)
            except InvalidInputError as exc:
                refused.append((row.id, False, encode_error(exc)))
        staged = self._stage(batch)
        if staged is None:  # a bug or no ids: memory was reloaded; the rows stay undone
            return False
        ws, results, touched = staged
        self._rows = rows
        self._outcomes = refused + [
            (row.id, err is None, encode_result(res) if err is None else encode_error(err))
            for row, (_q, res, err) in zip(applied, results, strict=True)
        ]
        streams = {row.stream for row in rows} | {
            st.name for st in self.sessions.by_name.values() if st.id in touched
        }
        self._touched_names = streams
        try:
            self.repo.write(ws)
        except StreamsLost as exc:
            log.warning("%s; dropping them", exc)
            self._drop(exc.streams)
            self._reload_streams(touched)
            return False
        except _RowsGone:
            self._reload_streams(touched)
            self._wake.set()  # the others again, at once
            return False
        except Exception as exc:
            log.debug("group commit of %d forwarded commands failed", len(rows), exc_info=True)
            fault = classify(exc, self._folder)
            self._reload_streams(touched)
            if fault.kind == "content" and not alone:
                return self._one_by_one(rows)
            if fault.kind == "content":
                self._refuse(rows[0], fault.cause)
                return True
            self.health.failed(fault)
            return False
        finally:
            self._rows, self._outcomes = [], []
        self.health.succeeded()
        self.commits += 1
        self._settle(results, ws)
        return True

    def _one_by_one(self, rows: list[InboxRow]) -> bool:
        """The database refused the batch's values: each row alone, in order."""
        for row in rows:
            if row.stream not in self.holding():
                return False
            self._apply_rows([row], alone=True)
        return True

    def _refuse(self, row: InboxRow, cause: str) -> None:
        """A row whose values the database refuses even alone: done, as a 422."""
        error = InvalidInputError(f"the database refused the forwarded {row.kind}: {cause}")
        self._rows = [row]
        self._outcomes = [(row.id, False, encode_error(error))]
        self._touched_names = {row.stream}
        try:
            self.repo.write(WriteSet())
        except Exception:
            log.warning("recording a refused forwarded command failed", exc_info=True)
        finally:
            self._rows, self._outcomes = [], []

    def _fence_in(self, conn: Connection, marker: str) -> None:
        """First in the group commit's transaction: the leases, the rows, their outcomes."""
        held = self.holding()
        names = self._touched_names
        lost = [n for n in names if n not in held]
        if lost:
            raise StreamsLost(lost, self.owner)
        self.leases.fence(conn, {n: held[n] for n in names}, marker)
        ids = {r.id for r in self._rows}
        marked = Inbox.finish(conn, self._outcomes, marker)
        if marked != ids:  # (the lease is ours: only a caller's cancel)
            raise _RowsGone(sorted(ids - marked))


class _RowsGone(Exception):
    """Rows of the batch were cancelled by their callers meanwhile: roll back, try again."""

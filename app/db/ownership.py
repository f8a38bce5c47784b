"""Which process may write a store: one ``oscl serve`` at a time, provably.

Two guards, because either alone can fail:

* **A lock held for the process's lifetime**, which keeps a second ``oscl serve``
  from starting (:meth:`Ownership.acquire`): ``fcntl.flock`` on ``<database>.lock``
  next to an SQLite file, a session-level advisory lock (``pg_try_advisory_lock``)
  on a dedicated PostgreSQL connection. The kernel drops the first, the server the
  second, when the process dies, however it dies.
* **An epoch** in the one row of ``writer_lease``, incremented by each process that
  takes the store (:meth:`Ownership.claim`). Each group commit updates that row
  ``WHERE epoch = <its own>`` inside its own transaction
  (:meth:`~app.db.repository.Repository.write`) and is refused with
  :class:`~app.errors.NotOwner` if no row matched. This fences a writer that lost its
  lock without noticing (its PostgreSQL session was cut and another process took the
  store meanwhile): whatever it still holds in memory, it can commit nothing.

The same update writes the batch's marker (``last_batch``), from which the writer's
recovery tells a commit that failed after the database stored it from one that
really failed (``Repository.committed``).

Ids come from the database (:mod:`app.db.ids`).

**Per role** (``oscl serve --role``, :mod:`app.settings`):

* ``all`` (the default; SQLite or PostgreSQL): everything above. One process owns
  the whole store: the exclusive lock, and the ``writer_lease`` epoch in every commit.
* ``writer`` and ``api`` (PostgreSQL only): many processes share the database, so
  none may take the exclusive lock. Each takes the same advisory key in *shared*
  mode (:meth:`Ownership.acquire` with ``shared=True``): any number of writers and
  API processes together, but never beside an ``all`` process (which asks for the
  key exclusively), either way round, with the same one line naming the holder.
  A writer also takes the ``writer_lease`` epoch once at start (:meth:`claim`), which
  fences an ``all`` process that lost its lock without noticing; its own commits do
  not carry that epoch (the one row would serialize every writer's commits).
  Instead a writer owns *streams*, each by a lease with its own epoch checked inside
  every commit (:mod:`app.db.leases`), and recovery's "stored or not" is the inbox:
  a forwarded command is marked done, with its result, in the transaction that
  applied it (:mod:`app.db.inbox`); one not marked is applied again by the stream's
  owner, whoever that is by then. An API process writes nothing of the learning
  loop: it holds the shared key only so that an ``all`` process cannot start beside
  writers that would never read its inbox.

:func:`migration_lock` serializes the schema upgrade of processes that start at once.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import socket
import time
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path

from sqlalchemy import Connection, Engine, Table, create_engine, insert, select, text, update
from sqlalchemy.engine import make_url
from sqlalchemy.exc import DBAPIError
from sqlalchemy.pool import NullPool

from ..errors import NotOwner, Unavailable
from .faults import classify
from .models import WriterLease

__all__ = ["LEASE_ID", "Ownership", "migration_lock"]

LEASE_ID = 1  # the one row of writer_lease
# "osclwrit" as a signed 64-bit key; advisory locks are per database.
PG_LOCK_KEY = 0x6F73636C77726974
# "osclmigr": held while one process upgrades the schema.
PG_MIGRATION_KEY = 0x6F73636C6D696772
PG_CONNECT_TIMEOUT_S = 10
# A holder that was just SIGKILLed keeps its PostgreSQL session until the server reads
# the closed socket (milliseconds on loopback): a restart right after waits that long.
PG_LOCK_WAIT_S = 3.0
ONE_LINE = "run one oscl serve per database"


class Ownership:
    """This process's exclusive right to write the store at ``url``.

    Parameters
    ----------
    url : the SQLAlchemy URL of the store (SQLite file or PostgreSQL database).
    owner : who this process is, as a second one is told ("oscl serve pid … on host").

    Use: :meth:`acquire` before the store is migrated or loaded (raises
    :class:`~app.errors.NotOwner` if another process holds it), :meth:`claim` once the
    schema is current (returns the epoch this process's commits must carry),
    :meth:`release` at exit. Constructing one does no I/O.
    """

    def __init__(self, url: str, owner: str | None = None, shared: bool = False) -> None:
        self.url = url
        # The writer and api roles share the store; see the module's docstring.
        self.shared = shared
        self.owner = owner or f"oscl serve pid {os.getpid()} on {socket.gethostname()}"
        self._epoch: int | None = None
        self._fd: int | None = None
        self._pg: Connection | None = None
        self._pg_engine: Engine | None = None

    @property
    def epoch(self) -> int | None:
        """The epoch :meth:`claim` took (``None`` before)."""
        return self._epoch

    @property
    def held(self) -> bool:
        """Whether this process holds the lock (an in-memory SQLite store needs none)."""
        return self._fd is not None or self._pg is not None

    @property
    def _shown(self) -> str:
        return make_url(self.url).render_as_string()  # without the password

    # ------------------------------------------------------------ the lock
    def acquire(self) -> None:
        """Take the store's lock, or raise :class:`~app.errors.NotOwner` naming its holder.

        A store that cannot be reached or written raises
        :class:`~app.errors.Unavailable` naming the fault, as ``check_store`` would.
        """
        if self.held:
            return
        parsed = make_url(self.url)
        if parsed.get_backend_name() == "sqlite":
            if parsed.database and parsed.database != ":memory:":
                self._lock_file(Path(parsed.database + ".lock"))
        else:
            self._lock_pg()

    def release(self) -> None:
        """Let go of the lock (at exit; the process's death does the same)."""
        fd, self._fd = self._fd, None
        if fd is not None:
            os.close(fd)  # closing the last descriptor drops the flock
        conn, self._pg = self._pg, None
        if conn is not None:
            unlock = "pg_advisory_unlock_shared" if self.shared else "pg_advisory_unlock"
            with contextlib.suppress(Exception):  # a cut session has let go already
                conn.execute(text(f"SELECT {unlock}(:k)"), {"k": PG_LOCK_KEY})
            with contextlib.suppress(Exception):
                conn.close()
        engine, self._pg_engine = self._pg_engine, None
        if engine is not None:
            engine.dispose()

    def __enter__(self) -> Ownership:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()

    def _refused(self, holder: str | None) -> NotOwner:
        who = f" ({holder})" if holder else ""
        if self.shared:
            return NotOwner(
                f"the store at {self._shown} is served by a single oscl serve{who} (role all); "
                "stop it before starting writer and api processes"
            )
        return NotOwner(
            f"the store at {self._shown} is served by another oscl serve{who}; {ONE_LINE}"
        )

    def _lock_file(self, path: Path) -> None:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
            writable = True
        except OSError as exc:
            # A read-only file system still lets an existing lock file be locked, so
            # that the store check that follows names the fault as it always did.
            try:
                fd = os.open(path, os.O_RDONLY)
                writable = False
            except OSError:
                fd = -1
            if fd < 0:
                fault = classify(exc)
                raise Unavailable(
                    fault.describe(f"the store at {self._shown} cannot take writes"),
                    retry_after=fault.retry_after,
                ) from exc
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 300, 0).decode("utf-8", "replace").strip() or None
            os.close(fd)
            raise self._refused(holder) from None
        except OSError:
            os.close(fd)
            raise
        self._fd = fd
        if writable:
            # Only what a refused second process shows; a full disk may refuse it.
            with contextlib.suppress(OSError):
                os.ftruncate(fd, 0)
                os.pwrite(fd, f"{self.owner}, since {_now().isoformat()}\n".encode(), 0)

    def _lock_pg(self) -> None:
        parsed = make_url(self.url)
        connect_args: dict[str, object] = {}
        if parsed.get_driver_name() in ("psycopg", "psycopg2"):
            connect_args = {
                "connect_timeout": PG_CONNECT_TIMEOUT_S,
                "application_name": self.owner[:63],  # the holder a refused process names
            }
        engine = create_engine(self.url, poolclass=NullPool, connect_args=connect_args)
        try:
            # Autocommit: the session holds the lock, not an idle open transaction.
            conn = engine.connect().execution_options(isolation_level="AUTOCOMMIT")
            got, holder = _try_pg_lock(conn, self.shared)
        except DBAPIError as exc:
            engine.dispose()
            fault = classify(exc)
            raise Unavailable(
                fault.describe(f"the store at {self._shown} cannot take writes"),
                retry_after=fault.retry_after,
            ) from exc
        if not got:
            conn.close()
            engine.dispose()
            raise self._refused(holder)
        self._pg, self._pg_engine = conn, engine

    # ------------------------------------------------------------ the epoch
    def claim(self, engine: Engine) -> int:
        """Increment the store's epoch and make it this process's (after migrations).

        From now on a commit of any other process that still carries an older epoch
        is refused; the returned epoch is the one this process's commits carry.
        """
        lease: Table = WriterLease.__table__  # type: ignore[assignment]
        now = _now()
        with engine.begin() as conn:
            # One UPDATE: on PostgreSQL it waits for a commit of the old owner that
            # holds the row, which then either committed before the takeover or fails.
            done = conn.execute(
                update(lease)
                .where(lease.c.id == LEASE_ID)
                .values(
                    epoch=lease.c.epoch + 1, owner=self.owner, acquired_at=now, heartbeat_at=now
                )
            )
            if done.rowcount != 1:  # the migration inserts the row; someone deleted it
                conn.execute(
                    insert(lease).values(
                        id=LEASE_ID, epoch=1, owner=self.owner, acquired_at=now, heartbeat_at=now
                    )
                )
            epoch = conn.execute(select(lease.c.epoch).where(lease.c.id == LEASE_ID)).scalar_one()
        self._epoch = int(epoch)
        return self._epoch


def _try_pg_lock(conn: Connection, shared: bool = False) -> tuple[bool, str | None]:
    """Take the advisory lock, waiting up to ``PG_LOCK_WAIT_S``; else name its holder."""
    deadline = time.monotonic() + PG_LOCK_WAIT_S
    take = text(f"SELECT pg_try_advisory_lock{'_shared' if shared else ''}(:k)")
    while True:
        got = conn.execute(take, {"k": PG_LOCK_KEY}).scalar_one()
        if got:
            return True, None
        if time.monotonic() >= deadline:
            return False, _pg_holder(conn)
        time.sleep(0.1)


@contextlib.contextmanager
def migration_lock(url: str) -> Iterator[None]:
    """Hold a session advisory lock on PostgreSQL while the schema is upgraded, so that
    processes of the writer and api roles that start together migrate one at a time
    (the others wait, then find the schema current). Nothing on SQLite."""
    if make_url(url).get_backend_name() == "sqlite":
        yield
        return
    engine = create_engine(url, poolclass=NullPool)
    try:
        with engine.connect().execution_options(isolation_level="AUTOCOMMIT") as conn:
            conn.execute(text("SELECT pg_advisory_lock(:k)"), {"k": PG_MIGRATION_KEY})
            try:
                yield
            finally:
                conn.execute(text("SELECT pg_advisory_unlock(:k)"), {"k": PG_MIGRATION_KEY})
    finally:
        engine.dispose()


def _pg_holder(conn: Connection) -> str | None:
    """Who holds the advisory lock, as its session called itself (best effort)."""
    try:
        row = conn.execute(
            text(
                "SELECT a.application_name, a.client_addr, a.backend_start "
                "FROM pg_locks l JOIN pg_stat_activity a ON a.pid = l.pid "
                "WHERE l.locktype = 'advisory' AND l.granted AND l.objsubid = 1 "
                "AND l.classid::bigint = :hi AND l.objid::bigint = :lo "
                "AND l.database = (SELECT oid FROM pg_database WHERE datname = current_database())"
            ),
            {"hi": PG_LOCK_KEY >> 32, "lo": PG_LOCK_KEY & 0xFFFFFFFF},
        ).first()
    except DBAPIError:
        return None
    if row is None:
        return None
    name = row[0] or "a session"
    since = f", since {row[2].astimezone(UTC).isoformat()}" if row[2] is not None else ""
    return f"{name}{f' from {row[1]}' if row[1] else ''}{since}"


def _now() -> datetime:
    return datetime.now(UTC)

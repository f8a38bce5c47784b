"""What went wrong with the store, in words a robot's operator can act on.

A database error reaches the service as a SQLAlchemy wrapper around a driver's
exception. :func:`classify` reads it into a :class:`StoreFault` of one of a few
kinds::

    disk-full     SQLITE_FULL, PostgreSQL 53100, ENOSPC / EDQUOT
    read-only     SQLITE_READONLY*, PostgreSQL 25006, EROFS / EACCES
    unreachable   a connection that failed or was cut (PostgreSQL 08xxx, 57P01-57P03)
    busy          SQLITE_BUSY / SQLITE_LOCKED, a pool timeout
    taken-over    another writer owns the store now (``NotOwner``, ``app.db.ownership``)
    io-error      another SQLITE_IOERR / SQLITE_CANTOPEN
    content       the values of a statement, not the store: a constraint or a trigger
                  refused them, a value out of range or one the driver cannot send
                  (IntegrityError / DataError, PostgreSQL classes 22 and 23)
    other         anything else (a refusal the store chose, or a bug)

Only ``content`` is the client's doing: the writer (``app.services.writer``) then
finds the one command of a group commit whose values were refused and commits the
others.

SQLite reports a write on a file system that turned read-only, or a WAL index it
cannot create on a full disk, only as a generic I/O error ("disk I/O error",
"unable to open database file"): for those the database's folder is probed with a
small file, whose errno names the cause.

:class:`StoreHealth` follows fault *episodes* — from the first failure to the next
success — and logs one warning line when an episode begins and one when it ends,
not a line (or a traceback) per refused request.
"""

from __future__ import annotations

import errno
import logging
import os
import sqlite3
import threading
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from sqlalchemy import Engine
from sqlalchemy.exc import DataError, IntegrityError
from sqlalchemy.exc import TimeoutError as PoolTimeout

from ..errors import NotOwner

__all__ = ["StoreFault", "StoreHealth", "classify", "sqlite_folder"]

_REASON = {
    "disk-full": "disk full",
    "read-only": "read-only",
    "unreachable": "unreachable",
    "busy": "busy",
    "taken-over": "taken over by another writer",
    "io-error": "I/O error",
    "content": "",
    "other": "",
}
# The storage faults: an operator has to act, so a robot need not retry every second.
_OPERATOR_S = 5
_RETRY_AFTER_S = {
    "disk-full": _OPERATOR_S,
    "read-only": _OPERATOR_S,
    "unreachable": _OPERATOR_S,
    "taken-over": _OPERATOR_S,
}
_ERRNO_KIND = {
    errno.ENOSPC: "disk-full",
    errno.EDQUOT: "disk-full",
    errno.EROFS: "read-only",
    errno.EACCES: "read-only",
    errno.EPERM: "read-only",
}
_PG_UNREACHABLE = {"57P01", "57P02", "57P03"}  # admin / crash shutdown, cannot connect now
# SQLSTATE classes of a statement refused for its values: data exception, constraint.
_PG_CONTENT = ("22", "23")


@dataclass(frozen=True)
class StoreFault:
    """One classified database error.

    ``kind`` is one of the module's kinds, ``cause`` the first line of the driver's
    own message.
    """

    kind: str
    cause: str

    @property
    def reason(self) -> str:
        """The kind in words ("disk full", "read-only", ...); empty for ``other``."""
        return _REASON[self.kind]

    @property
    def storage(self) -> bool:
        """Whether the store itself failed (rather than refused this statement)."""
        return self.kind not in ("other", "content")

    @property
    def retry_after(self) -> int:
        """Seconds a client should wait before it tries again."""
        return _RETRY_AFTER_S.get(self.kind, 1)

    @property
    def words(self) -> str:
        """``reason (cause)``, or the cause alone for ``other``."""
        return f"{self.reason} ({self.cause})" if self.reason else self.cause

    def describe(self, what: str = "the database refused the write") -> str:
        """``what: reason (cause)``, e.g. "the database refused the write: disk full (…)"."""
        return f"{what}: {self.words}"


def sqlite_folder(engine: Engine) -> Path | None:
    """The folder of an SQLite engine's file (``None`` for PostgreSQL or ``:memory:``)."""
    url = engine.url
    if url.get_backend_name() != "sqlite" or url.database in (None, "", ":memory:"):
        return None
    return Path(str(url.database)).resolve().parent


def classify(exc: BaseException, folder: Path | None = None) -> StoreFault:
    """The :class:`StoreFault` of ``exc`` (a SQLAlchemy error, a driver's, an ``OSError``).

    ``folder``: the SQLite file's folder, probed when SQLite only says "I/O error".
    """
    if isinstance(exc, NotOwner):
        return StoreFault("taken-over", _first_line(exc))
    orig = getattr(exc, "orig", None) or exc
    cause = _first_line(orig)
    if _content(exc, orig):
        return StoreFault("content", cause + _pg_where(orig))
    if isinstance(orig, sqlite3.Error):
        kind, why = _sqlite_kind(orig, folder)
        return StoreFault(kind, f"{cause}: {why}" if why else cause)
    if isinstance(orig, OSError) and orig.errno in _ERRNO_KIND:
        return StoreFault(_ERRNO_KIND[orig.errno], cause)
    if isinstance(exc, PoolTimeout):
        return StoreFault("busy", cause)
    sqlstate = getattr(orig, "sqlstate", None)
    if sqlstate == "25006":
        return StoreFault("read-only", cause)
    if sqlstate == "53100":
        return StoreFault("disk-full", cause)
    if sqlstate is not None and (sqlstate.startswith("08") or sqlstate in _PG_UNREACHABLE):
        return StoreFault("unreachable", cause)
    if getattr(exc, "connection_invalidated", False) or _psycopg_connection_error(orig):
        return StoreFault("unreachable", cause)
    return StoreFault("other", cause)


def _content(exc: BaseException, orig: BaseException) -> bool:
    """Whether the statement was refused for the values it carries.

    A value Python's sqlite3 cannot bind (an integer beyond 64 bits, a lone
    surrogate) is raised as is, not as a driver error; psycopg refuses a NUL in a
    string itself, as a DataError with no SQLSTATE.
    """
    if isinstance(exc, IntegrityError | DataError):
        return True
    if isinstance(orig, sqlite3.IntegrityError | sqlite3.DataError | OverflowError):
        return True
    if isinstance(orig, UnicodeEncodeError):
        return True
    sqlstate = getattr(orig, "sqlstate", None)
    if isinstance(sqlstate, str) and sqlstate.startswith(_PG_CONTENT):
        return True
    try:
        import psycopg
    except ImportError:  # pragma: no cover - psycopg is a dependency of the PostgreSQL store
        return False
    return isinstance(orig, psycopg.IntegrityError | psycopg.DataError)


def _pg_where(orig: BaseException) -> str:
    """`` (table.column)`` or `` (constraint c on table)`` where PostgreSQL names them."""
    diag = getattr(orig, "diag", None)
    if diag is None:
        return ""
    table, column = getattr(diag, "table_name", None), getattr(diag, "column_name", None)
    constraint = getattr(diag, "constraint_name", None)
    if table and column:
        return f" ({table}.{column})"
    if constraint:
        return f" (constraint {constraint}{f' on {table}' if table else ''})"
    return ""


def _sqlite_kind(err: sqlite3.Error, folder: Path | None) -> tuple[str, str | None]:
    """The kind, and what a probe of the folder said where SQLite's code is generic."""
    name = getattr(err, "sqlite_errorname", "") or ""
    if name.startswith("SQLITE_FULL"):
        return "disk-full", None
    if name.startswith("SQLITE_READONLY"):
        return "read-only", None
    if name.startswith(("SQLITE_BUSY", "SQLITE_LOCKED")):
        return "busy", None
    if name.startswith(("SQLITE_IOERR", "SQLITE_CANTOPEN")):
        code = _probe(folder)
        if code in _ERRNO_KIND:
            return _ERRNO_KIND[code], os.strerror(code)
        return "io-error", None
    return "other", None


def _probe(folder: Path | None) -> int | None:
    """Write and remove a page-sized file in ``folder``: the errno it fails with, if any."""
    if folder is None:
        return None
    path = folder / f".oscl-probe-{os.getpid()}-{threading.get_ident()}"
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        try:
            os.write(fd, b"\0" * 4096)
            os.fsync(fd)
        finally:
            os.close(fd)
            os.unlink(path)
    except OSError as exc:
        return exc.errno
    return None


def _psycopg_connection_error(orig: BaseException) -> bool:
    """A psycopg ``OperationalError`` without an SQLSTATE: no server answered."""
    try:
        import psycopg
    except ImportError:  # pragma: no cover - psycopg is a dependency of the PostgreSQL store
        return False
    return isinstance(orig, psycopg.OperationalError) and orig.sqlstate is None


def _first_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split("\n", 1)[0].split()) or type(exc).__name__
    return text[:200]


class StoreHealth:
    """Fault episodes of one kind of store operation (writes, WAL checkpoints).

    Parameters
    ----------
    what : the operation in words, as the log lines name it ("writes").
    logger : where the two lines of an episode go (at WARNING).
    """

    def __init__(self, what: str, logger: logging.Logger) -> None:
        self.what = what
        self.logger = logger
        self._lock = threading.Lock()
        self._fault: StoreFault | None = None
        self._since: datetime | None = None
        self._t0 = 0.0
        self._failures = 0

    @property
    def fault(self) -> StoreFault | None:
        """The fault of the current episode (``None`` while the operation succeeds)."""
        return self._fault

    def failed(self, fault: StoreFault) -> None:
        """One failure; begins an episode (and logs it) unless one of this kind is on."""
        with self._lock:
            new = self._fault is None or self._fault.kind != fault.kind
            if self._fault is None:
                self._since, self._t0, self._failures = datetime.now(UTC), time.monotonic(), 0
            self._fault = fault
            self._failures += 1
        if new:
            self.logger.warning("%s fail: %s", self.what, fault.words, extra={"fault": fault.kind})

    def succeeded(self) -> None:
        """One success; ends the episode (and logs so) if one was on."""
        with self._lock:
            fault, self._fault = self._fault, None
            failures, seconds = self._failures, time.monotonic() - self._t0
        if fault is not None:
            self.logger.warning(
                "%s succeed again after %d failures in %.1f s (%s)",
                self.what,
                failures,
                seconds,
                fault.reason or fault.cause,
                extra={"fault": fault.kind},
            )

    def public(self) -> dict[str, Any]:
        """For ``/healthz``: ``{"status": "ok"}`` or the current episode (no driver text)."""
        with self._lock:
            if self._fault is None or self._since is None:
                return {"status": "ok"}
            return {
                "status": "failing",
                "problem": self._fault.reason or "refused",
                "since": self._since.isoformat(),
                "failures": self._failures,
            }

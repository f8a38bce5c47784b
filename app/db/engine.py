"""Engine set-up (SQLite pragmas, PostgreSQL), Alembic migrations run from code, the
start-up check that the store takes writes, and the SQLite WAL checkpointer."""

from __future__ import annotations

import logging
import threading
from pathlib import Path
from typing import Any

from sqlalchemy import Engine, create_engine, event, text
from sqlalchemy.engine import make_url
from sqlalchemy.exc import DBAPIError

from ..errors import Unavailable
from .faults import StoreHealth, classify, sqlite_folder

__all__ = ["MIGRATIONS", "Checkpointer", "check_store", "make_engine", "migrate"]

log = logging.getLogger("oscl.db")
MIGRATIONS = Path(__file__).resolve().parents[2] / "migrations"
BUSY_TIMEOUT_MS = 10_000
# A PostgreSQL host that vanished fails a connection attempt in seconds, not after the
# operating system's TCP timeout (minutes), during which the writer would stand still.
PG_CONNECT_TIMEOUT_S = 10


class _SecondaryErrors(logging.Filter):
    """Drop psycopg's "error ignored terminating <pipeline>" warnings.

    When a statement of a pipelined executemany fails (a read-only database), psycopg
    logs that closing the pipeline failed too, once per refused commit; the first
    error propagates, and the writer reports it once per fault episode.
    """

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith("error ignored terminating")


_PSYCOPG_FILTER = _SecondaryErrors()


def make_engine(
    url: str, *, sqlite_synchronous: str = "FULL", auto_checkpoint: bool = True
) -> Engine:
    """An engine for ``url``; SQLite gets WAL, a busy timeout and foreign keys.

    The SQLite file's folder is created if missing. ``auto_checkpoint=False`` leaves
    WAL checkpoints to a :class:`Checkpointer` (the service), so that no commit of
    the writer pays for copying the log back into the database file.
    """
    parsed = make_url(url)
    if parsed.get_backend_name() != "sqlite":
        # pre_ping: a connection the server cut (restart, pg_terminate_backend) is
        # replaced at checkout instead of failing the statement it was taken for.
        connect_args: dict[str, Any] = {}
        if parsed.get_driver_name() in ("psycopg", "psycopg2"):
            connect_args["connect_timeout"] = PG_CONNECT_TIMEOUT_S
            logging.getLogger("psycopg").addFilter(_PSYCOPG_FILTER)  # once: filters are a set
        return create_engine(
            url, pool_pre_ping=True, pool_size=10, max_overflow=10, connect_args=connect_args
        )
    if parsed.database and parsed.database != ":memory:":
        Path(parsed.database).parent.mkdir(parents=True, exist_ok=True)
    engine = create_engine(
        url, connect_args={"timeout": BUSY_TIMEOUT_MS / 1000, "check_same_thread": False}
    )

    @event.listens_for(engine, "connect")
    def _pragmas(dbapi_conn: Any, _record: Any) -> None:
        cur = dbapi_conn.cursor()
        # WAL lets the request threads read while the writer commits.
        cur.execute("PRAGMA journal_mode=WAL")
        cur.execute(f"PRAGMA busy_timeout={BUSY_TIMEOUT_MS}")
        cur.execute(f"PRAGMA synchronous={sqlite_synchronous}")
        cur.execute("PRAGMA foreign_keys=ON")
        if not auto_checkpoint:
            cur.execute("PRAGMA wal_autocheckpoint=0")
        cur.close()

    return engine


class Checkpointer:
    """Checkpoints an SQLite WAL from its own thread, every ``interval_s`` seconds.

    SQLite's automatic checkpoint runs inside whichever commit crosses 1,000 WAL
    pages, which put 20–60 ms stalls into the writer's acknowledgements. A PASSIVE
    checkpoint here never blocks the writer or the readers. A failed checkpoint (a
    full disk cannot take the pages back into the database file) leaves the WAL as
    it is and is tried again in the next round; the log gets one line when they
    begin to fail and one when they work again.
    """

    def __init__(self, engine: Engine, interval_s: float = 1.0) -> None:
        self.engine = engine
        self.interval_s = interval_s
        self.health = StoreHealth("WAL checkpoints", log)
        self._folder = sqlite_folder(engine)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="oscl-checkpoint", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(10)
        self._checkpoint("TRUNCATE")

    def _checkpoint(self, mode: str) -> None:
        try:
            with self.engine.connect() as conn:
                conn.exec_driver_sql(f"PRAGMA wal_checkpoint({mode})")
        except Exception as exc:  # a full or read-only store: the next round tries again
            log.debug("WAL checkpoint failed", exc_info=True)
            self.health.failed(classify(exc, self._folder))
        else:
            self.health.succeeded()

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            try:
                self._checkpoint("PASSIVE")
            except Exception:  # never end the thread; a checkpoint is only an optimisation
                log.exception("WAL checkpointer round failed")


def migrate(engine: Engine) -> None:
    """Bring the database to the newest schema (``alembic upgrade head``)."""
    from alembic import command
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    with engine.begin() as conn:
        cfg.attributes["connection"] = conn
        command.upgrade(cfg, "head")


def check_store(url: str, *, sqlite_synchronous: str = "FULL") -> None:
    """Migrate, then write and commit a no-op update: the store takes writes now.

    Raises :class:`~app.errors.Unavailable` naming the fault (disk full, read-only,
    unreachable) instead of the driver's traceback.
    """
    shown = make_url(url).render_as_string()  # without the password
    try:
        engine = make_engine(url, sqlite_synchronous=sqlite_synchronous)
    except OSError as exc:  # the SQLite file's folder cannot be made
        fault = classify(exc)
        raise Unavailable(fault.describe(f"the store at {shown} cannot take writes")) from exc
    try:
        migrate(engine)
        with engine.begin() as conn:
            conn.execute(text("UPDATE alembic_version SET version_num = version_num"))
    except Exception as exc:
        fault = classify(exc, sqlite_folder(engine))
        if not isinstance(exc, DBAPIError) and not fault.storage:
            raise
        raise Unavailable(
            fault.describe(f"the store at {shown} cannot take writes"),
            retry_after=fault.retry_after,
        ) from exc
    finally:
        engine.dispose()

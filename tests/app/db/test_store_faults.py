"""Store faults in process: their classification, the writer's recovery, 503s and /healthz.

The errors classified are the drivers' own, provoked for real where a test can do so
without mounting anything (a page limit for SQLITE_FULL, a read-only URI, a held
write lock, a closed port for PostgreSQL); the live suite
(``tests/integration/test_storage_faults.py``) fills and remounts real file systems.
"""

from __future__ import annotations

import errno
import logging
import os
import sqlite3
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future
from pathlib import Path
from typing import Any

import numpy as np
import psycopg
import pytest
from psycopg import errors as pg_errors
from sqlalchemy import Engine, text
from sqlalchemy.exc import DataError, IntegrityError, OperationalError

from app.db.engine import Checkpointer, check_store, make_engine, migrate
from app.db.faults import StoreFault, StoreHealth, classify
from app.db.repository import Repository, WriteSet
from app.errors import Unavailable
from app.services.writer import NewObject, Writer
from oscl_core.exceptions import InvalidInputError
from tests.app.conftest import ServiceFactory, make_settings, vec, writer_opener
from tests.support.live import free_port

D = 8
WAIT_S = 30.0


# ------------------------------------------------------------ real errors
def _sqlite_full(tmp_path: Path) -> sqlite3.Error:
    """SQLITE_FULL from SQLite itself: a page limit the next row does not fit in."""
    db = sqlite3.connect(tmp_path / "tiny.db")
    db.execute("CREATE TABLE t (x BLOB)")
    (pages,) = db.execute("PRAGMA page_count").fetchone()
    db.execute(f"PRAGMA max_page_count = {pages}")
    with pytest.raises(sqlite3.Error) as caught:
        db.execute("INSERT INTO t VALUES (?)", (b"x" * 100_000,))
    db.close()
    return caught.value


def _sqlite_readonly(tmp_path: Path) -> sqlite3.Error:
    path = tmp_path / "ro.db"
    sqlite3.connect(path).execute("CREATE TABLE t (x)").connection.close()
    db = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    with pytest.raises(sqlite3.Error) as caught:
        db.execute("INSERT INTO t VALUES (1)")
    db.close()
    return caught.value


def _sqlite_busy(tmp_path: Path) -> sqlite3.Error:
    path = tmp_path / "busy.db"
    holder = sqlite3.connect(path, isolation_level=None)
    holder.execute("BEGIN IMMEDIATE")
    other = sqlite3.connect(path, timeout=0, isolation_level=None)
    with pytest.raises(sqlite3.Error) as caught:
        other.execute("BEGIN IMMEDIATE")
    other.close()
    holder.close()
    return caught.value


def _sqlite_cantopen(tmp_path: Path) -> sqlite3.Error:
    with pytest.raises(sqlite3.Error) as caught:
        sqlite3.connect(tmp_path / "no-such-folder" / "x.db")
    return caught.value


def _pg_refused() -> psycopg.Error:
    """A connection to a port nobody listens on (no server is needed)."""
    with pytest.raises(psycopg.Error) as caught:
        psycopg.connect(f"postgresql://postgres@127.0.0.1:{free_port()}/x", connect_timeout=5)
    return caught.value


def _wrapped(orig: BaseException) -> OperationalError:
    return OperationalError("INSERT INTO objects ...", {}, orig)


# ---------------------------------------------------------- classification
def test_sqlite_errors_are_classified_by_their_codes(tmp_path: Path) -> None:
    full = classify(_wrapped(_sqlite_full(tmp_path)))
    assert (full.kind, full.cause) == ("disk-full", "database or disk is full")
    assert full.describe() == "the database refused the write: disk full (database or disk is full)"
    assert full.retry_after > 1

    ro = classify(_wrapped(_sqlite_readonly(tmp_path)))
    assert ro.kind == "read-only"
    assert ro.describe() == (
        "the database refused the write: read-only (attempt to write a readonly database)"
    )
    assert classify(_wrapped(_sqlite_busy(tmp_path))).kind == "busy"


def test_a_generic_sqlite_io_error_is_named_by_probing_the_folder(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cantopen = _wrapped(_sqlite_cantopen(tmp_path))
    # A folder that takes the probe file: SQLite's own words are all there is.
    assert classify(cantopen, tmp_path).kind == "io-error"
    assert classify(cantopen, tmp_path).describe() == (
        "the database refused the write: I/O error (unable to open database file)"
    )
    assert list(tmp_path.glob(".oscl-probe*")) == []  # the probe cleans up

    real_open = os.open

    def refusing(code: int) -> Callable[..., int]:
        def open_(path: Any, *args: Any, **kw: Any) -> int:
            if ".oscl-probe" in str(path):
                raise OSError(code, os.strerror(code), str(path))
            return real_open(path, *args, **kw)

        return open_

    monkeypatch.setattr(os, "open", refusing(errno.EROFS))
    ro = classify(cantopen, tmp_path)
    assert ro.kind == "read-only"
    assert ro.describe() == (
        "the database refused the write: read-only "
        "(unable to open database file: Read-only file system)"
    )
    monkeypatch.setattr(os, "open", refusing(errno.ENOSPC))
    assert classify(cantopen, tmp_path).kind == "disk-full"


def test_postgresql_errors_are_classified_by_sqlstate_or_a_lost_connection() -> None:
    ro = classify(
        _wrapped(pg_errors.ReadOnlySqlTransaction("cannot execute INSERT in a read-only txn"))
    )
    assert ro.kind == "read-only"
    assert classify(_wrapped(pg_errors.DiskFull("could not extend file"))).kind == "disk-full"
    killed = classify(_wrapped(pg_errors.AdminShutdown("terminating connection")))
    assert killed.kind == "unreachable"
    refused = classify(_wrapped(_pg_refused()))
    assert refused.kind == "unreachable"
    assert refused.describe().startswith("the database refused the write: unreachable (")
    assert "Connection refused" in refused.cause or "connection failed" in refused.cause


def test_other_errors_are_not_storage_faults(tmp_path: Path) -> None:
    trigger = classify(_wrapped(sqlite3.IntegrityError("refused by a trigger")))
    assert not trigger.storage
    assert trigger.describe() == "the database refused the write: refused by a trigger"
    assert trigger.kind == "content"
    dup = IntegrityError("INSERT", {}, pg_errors.UniqueViolation("duplicate key value"))
    assert classify(dup).kind == "content"
    assert classify(OSError(errno.ENOSPC, "No space left on device")).kind == "disk-full"
    assert classify(RuntimeError("a bug")).kind == "other"


def test_store_health_logs_one_line_per_episode(caplog: pytest.LogCaptureFixture) -> None:
    logger = logging.getLogger("oscl.test.health")
    health = StoreHealth("writes to the database", logger)
    assert health.public() == {"status": "ok"}
    with caplog.at_level(logging.WARNING, logger=logger.name):
        health.succeeded()
        for _ in range(3):
            health.failed(StoreFault("disk-full", "database or disk is full"))
        failing = health.public()
        health.succeeded()
        health.succeeded()
    assert failing["status"] == "failing"
    assert failing["problem"] == "disk full"
    assert failing["failures"] == 3
    assert health.public() == {"status": "ok"}
    lines = [r.getMessage() for r in caplog.records]
    assert lines[0] == "writes to the database fail: disk full (database or disk is full)"
    assert lines[1].startswith("writes to the database succeed again after 3 failures in ")
    assert len(lines) == 2


def test_values_the_database_refuses_are_content_not_storage_faults() -> None:
    nul = DataError("INSERT", {}, psycopg.DataError("PostgreSQL text fields cannot contain NUL"))
    long = DataError("INSERT", {}, pg_errors.StringDataRightTruncation("value too long"))
    big = DataError("INSERT", {}, pg_errors.NumericValueOutOfRange("integer out of range"))
    check = _wrapped(pg_errors.CheckViolation("new row violates check constraint"))
    for exc in (nul, long, big, check, OverflowError("Python int too large to convert")):
        fault = classify(exc)
        assert (fault.kind, fault.storage) == ("content", False), exc
    assert classify(nul).cause == "PostgreSQL text fields cannot contain NUL"
    # A transaction PostgreSQL gave up on is not the client's doing.
    assert classify(_wrapped(pg_errors.SerializationFailure("could not serialize"))).kind == "other"


# ------------------------------------------------------------------ writer
class FaultyRepository(Repository):
    """A store whose commits (and, with ``reads_fail``, reads) raise ``fault``.

    ``lose_ack``: the next commit is made durable, then reported as failed (a
    connection cut while COMMIT was answered).
    """

    def __init__(self, engine: Engine) -> None:
        super().__init__(engine)
        self.fault: BaseException | None = None
        self.reads_fail = False
        self.lose_ack = False
        self.writes = 0

    def write(self, ws: WriteSet) -> None:
        self.writes += 1
        if self.fault is not None:
            raise self.fault
        super().write(ws)
        if self.lose_ack:
            self.lose_ack = False
            raise _wrapped(pg_errors.AdminShutdown("terminating connection"))

    def next_ids(self) -> dict[str, int]:
        if self.reads_fail and self.fault is not None:
            raise self.fault
        return super().next_ids()


Opened = tuple[Writer, FaultyRepository, list[dict[str, Any]]]


@pytest.fixture
def open_writer(tmp_path: Path) -> Iterator[Callable[[str], Opened]]:
    """``open_writer(name)``: a started writer on ``tmp_path/name``, its store, its events."""
    with writer_opener(make_settings(tmp_path, omega=4, tau=0.05), FaultyRepository) as open_:

        def open_named(name: str) -> Opened:
            events: list[dict[str, Any]] = []
            w, repo = open_(tmp_path / name, publish=events.extend)
            return w, repo, events

        yield open_named


def _vectors(n: int, seed: int) -> list[np.ndarray]:
    means = np.random.default_rng(7).normal(0.0, 3.0, (4, D))
    rng = np.random.default_rng(seed)
    return [(means[rng.integers(4)] + rng.normal(0.0, 0.5, D)).astype(np.float32) for _ in range(n)]


def _insert(w: Writer, x: np.ndarray) -> dict[str, Any]:
    [rec] = w.insert([NewObject(stream="s", vector=x)]).result(WAIT_S)
    return dict(rec)


def _reloaded(tmp_path: Path, name: str) -> dict[str, Any]:
    """The graph a fresh writer loads from the store."""
    engine = make_engine(f"sqlite:///{tmp_path / name}", sqlite_synchronous="NORMAL")
    try:
        w = Writer(Repository(engine), make_settings(tmp_path))
        w.load()
        return w.snapshot("s")
    finally:
        engine.dispose()


def _canon(snap: dict[str, Any]) -> dict[str, Any]:
    return {**snap, "stored": [float(d).hex() for d in snap["stored"]]}


def test_a_store_that_cannot_be_read_back_keeps_the_writer_stale_until_it_answers(
    tmp_path: Path, open_writer: Callable[[str], Opened]
) -> None:
    w, repo, _ = open_writer("w.db")
    xs = _vectors(20, seed=1)
    recs = [_insert(w, x) for x in xs[:12]]
    before = _canon(w.snapshot("s"))
    qid = next(iter(w.snapshot("s")["open"].values()))

    repo.fault, repo.reads_fail = _wrapped(_pg_refused()), True
    first = w.insert([NewObject(stream="s", vector=xs[12])]).exception(WAIT_S)
    assert isinstance(first, Unavailable)
    assert str(first).startswith("the database refused the write: unreachable (")
    assert w.health.public()["problem"] == "unreachable"
    # The reload failed too: no learners are kept, and no command runs until it works.
    assert w.stream_names() == []
    writes = repo.writes
    for f in (w.answer(qid, "mug", None), w.insert([NewObject(stream="s", vector=xs[13])])):
        exc = f.exception(WAIT_S)
        assert isinstance(exc, Unavailable)
        assert "unreachable" in str(exc)
    assert repo.writes == writes
    assert w.running

    repo.fault, repo.reads_fail = None, False
    rec = _insert(w, xs[12])
    assert (rec["vertex"], rec["id"]) == (12, recs[-1]["id"] + 1)
    assert w.health.public() == {"status": "ok"}
    assert w.answer(qid, "mug", None).result(WAIT_S)["changed"] >= 1
    after = _canon(w.snapshot("s"))
    assert after["ids"] == [*before["ids"], rec["id"]]
    assert after == _canon(_reloaded(tmp_path, "w.db"))


def test_a_commit_reported_failed_but_durable_is_acknowledged(
    tmp_path: Path, open_writer: Callable[[str], Opened]
) -> None:
    w, repo, events = open_writer("w.db")
    xs = _vectors(6, seed=2)
    for x in xs[:4]:
        _insert(w, x)
    published = len(events)
    repo.lose_ack = True
    rec = _insert(w, xs[4])  # no Unavailable: the store holds it
    assert rec["vertex"] == 4
    assert w.health.public() == {"status": "ok"}
    assert events[published]["type"] == "object.created"
    assert events[published]["data"]["id"] == rec["id"]
    assert _canon(w.snapshot("s")) == _canon(_reloaded(tmp_path, "w.db"))
    assert _insert(w, xs[5])["id"] == rec["id"] + 1


def test_the_writer_thread_survives_an_error_in_its_own_failure_path(
    tmp_path: Path, open_writer: Callable[[str], Opened], monkeypatch: pytest.MonkeyPatch
) -> None:
    w, _, _ = open_writer("w.db")
    xs = _vectors(3, seed=3)
    _insert(w, xs[0])

    def broken(batch: Any) -> None:
        raise RuntimeError("a bug in the failure path")

    monkeypatch.setattr(w, "_apply_batch", broken)
    exc = w.insert([NewObject(stream="s", vector=xs[1])]).exception(WAIT_S)
    assert isinstance(exc, Unavailable)
    assert "internal error in the writer" in str(exc)
    assert w.running
    monkeypatch.undo()
    assert _insert(w, xs[1])["vertex"] == 1  # reloaded first, then applied


def _refuse_evil(repo: Repository) -> None:
    """A trigger that refuses an object whose source_ref is 'evil' (SQLITE_CONSTRAINT)."""
    with repo.engine.begin() as conn:
        conn.execute(
            text(
                "CREATE TRIGGER refuse_evil BEFORE INSERT ON objects "
                "WHEN NEW.source_ref = 'evil' "
                "BEGIN SELECT RAISE(ABORT, 'source_ref evil is refused'); END"
            )
        )


def test_a_command_the_database_refuses_fails_alone_and_its_group_commit_goes_through(
    tmp_path: Path, open_writer: Callable[[str], Opened]
) -> None:
    w, repo, events = open_writer("w.db")
    xs = _vectors(16, seed=4)
    for x in xs[:6]:
        _insert(w, x)
    [other] = w.insert([NewObject(stream="t", vector=xs[6])]).result(WAIT_S)
    untouched = w._streams["t"]
    qid = next(iter(w.snapshot("s")["open"].values()))
    _refuse_evil(repo)
    writes, published = repo.writes, len(events)

    # The writer waits for the first object's vector: the rest queue up behind it and
    # are committed as one group (with the first, or right after it).
    gate: Future[np.ndarray] = Future()
    first = w.insert([NewObject(stream="s", vector=gate)])
    good = w.insert([NewObject(stream="s", vector=xs[7], source_ref="fine")])
    bad = w.insert([NewObject(stream="s", vector=xs[8], source_ref="evil")])
    answer = w.answer(qid, "mug", None)
    later = w.insert([NewObject(stream="s", vector=xs[9])])
    gate.set_result(xs[10])

    refused = bad.exception(WAIT_S)
    assert isinstance(refused, InvalidInputError)
    assert str(refused) == "the database refused the objects: source_ref evil is refused"
    recs = [f.result(WAIT_S)[0] for f in (first, good, later)]
    assert answer.result(WAIT_S)["changed"] >= 1
    # One group commit refused, then each command in its own (the refused one too).
    assert repo.writes - writes <= 2 + 5
    assert w.health.public() == {"status": "ok"}
    assert [r["vertex"] for r in recs] == [6, 7, 8]
    assert [r["id"] for r in recs] == [other["id"] + 1, other["id"] + 2, other["id"] + 3]
    snap = w.snapshot("s")
    assert snap["ids"][-3:] == [r["id"] for r in recs]
    assert _canon(snap) == _canon(_reloaded(tmp_path, "w.db"))
    # Pushed: every stored object, the answer; nothing of the refused object.
    created = [e["data"]["id"] for e in events[published:] if e["type"] == "object.created"]
    assert created == [r["id"] for r in recs]
    assert any(e["type"] == "query.answered" for e in events[published:])
    assert all(e["data"].get("source_ref") != "evil" for e in events[published:])
    # Only the stream the batch touched was reloaded.
    assert w._streams["t"] is untouched

    # Alone in its batch, the refusal is the same; the next command goes through.
    again = w.insert([NewObject(stream="s", vector=xs[11], source_ref="evil")]).exception(WAIT_S)
    assert isinstance(again, InvalidInputError)
    assert _insert(w, xs[12])["id"] == recs[-1]["id"] + 1
    assert _canon(w.snapshot("s")) == _canon(_reloaded(tmp_path, "w.db"))


def test_a_storage_fault_while_committing_one_by_one_fails_the_rest(
    tmp_path: Path, open_writer: Callable[[str], Opened], monkeypatch: pytest.MonkeyPatch
) -> None:
    w, repo, _ = open_writer("w.db")
    xs = _vectors(8, seed=5)
    for x in xs[:3]:
        _insert(w, x)
    _refuse_evil(repo)
    full = _wrapped(_sqlite_full(tmp_path))
    real_write = repo.write
    calls: list[int] = []

    def write(ws: WriteSet) -> None:
        calls.append(len(ws.objects))
        # The third commit, the second command's own whether or not the writer took
        # the gated object alone: the disk filled up.
        if len(calls) == 3:
            raise full
        real_write(ws)

    monkeypatch.setattr(repo, "write", write)
    gate: Future[np.ndarray] = Future()
    fs = [w.insert([NewObject(stream="s", vector=gate)])]
    fs += [w.insert([NewObject(stream="s", vector=x)]) for x in xs[3:5]]
    fs.append(w.insert([NewObject(stream="s", vector=xs[5], source_ref="evil")]))
    gate.set_result(xs[6])
    outcome = [f.exception(WAIT_S) for f in fs]
    assert outcome[0] is None
    assert all(isinstance(e, Unavailable) and "disk full" in str(e) for e in outcome[1:])
    assert w.health.public()["problem"] == "disk full"
    monkeypatch.undo()
    assert _canon(w.snapshot("s")) == _canon(_reloaded(tmp_path, "w.db"))
    assert len(w.snapshot("s")["ids"]) == 4


# --------------------------------------------------------------- checkpoints
def test_the_checkpointer_survives_failures_and_logs_each_episode_once(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    engine = make_engine(f"sqlite:///{tmp_path / 'c.db'}", auto_checkpoint=False)
    migrate(engine)
    full = _wrapped(_sqlite_full(tmp_path))
    real_connect = engine.connect
    calls = threading.Semaphore(0)

    def failing() -> Any:
        calls.release()
        raise full

    ckpt = Checkpointer(engine, interval_s=0.01)
    with caplog.at_level(logging.WARNING, logger="oscl.db"):
        monkeypatch.setattr(engine, "connect", failing)
        ckpt.start()
        for _ in range(5):
            assert calls.acquire(timeout=WAIT_S)
        assert ckpt.health.public()["problem"] == "disk full"
        monkeypatch.setattr(engine, "connect", real_connect)
        ok = threading.Event()
        real_succeeded = ckpt.health.succeeded

        def succeeded() -> None:
            real_succeeded()
            ok.set()

        monkeypatch.setattr(ckpt.health, "succeeded", succeeded)
        assert ok.wait(WAIT_S)
        ckpt.stop()
    engine.dispose()
    assert ckpt.health.public() == {"status": "ok"}
    lines = [r.getMessage() for r in caplog.records if r.name == "oscl.db"]
    assert lines[0] == "WAL checkpoints fail: disk full (database or disk is full)"
    assert lines[1].startswith("WAL checkpoints succeed again after ")
    assert len(lines) == 2


def test_check_store_names_an_unreachable_database() -> None:
    url = f"postgresql+psycopg://postgres:secret@127.0.0.1:{free_port()}/x"
    with pytest.raises(Unavailable) as caught:
        check_store(url)
    text = str(caught.value)
    assert text.startswith("the store at postgresql+psycopg://postgres:***@127.0.0.1:")
    assert "cannot take writes: unreachable (" in text
    assert "secret" not in text


# ---------------------------------------------------------------- the API
def test_writes_get_503_naming_the_fault_and_healthz_shows_it(
    make_service: ServiceFactory, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    svc = make_service()
    robot = svc.robot()
    sup = svc.user("sup")
    svc.post_many(robot, "AB")
    before = svc.stats(sup)
    health = svc.client.get("/healthz").json()
    assert health == {
        "status": "ok",
        "writer": "running",
        "writer_backlog": 0,
        "store": {"status": "ok"},
        "wal_checkpoints": {"status": "ok"},
    }

    full = _wrapped(_sqlite_full(tmp_path))
    repo = svc.state.writer.repo

    def refuse(ws: WriteSet) -> None:
        raise full

    monkeypatch.setattr(repo, "write", refuse)
    r = svc.client.post("/api/v1/objects", json={"features": vec("C")}, headers=robot)
    assert r.status_code == 503
    assert r.json() == {
        "detail": "the database refused the write: disk full (database or disk is full)"
    }
    assert int(r.headers["Retry-After"]) >= 1
    assert svc.stats(sup) == before
    health = svc.client.get("/healthz")
    assert health.status_code == 200
    store = health.json()["store"]
    assert (store["status"], store["problem"], store["failures"]) == ("failing", "disk full", 1)
    assert health.json()["status"] == "ok"

    monkeypatch.undo()
    svc.post(robot, vec("C"))
    assert svc.client.get("/healthz").json()["store"] == {"status": "ok"}


def test_a_read_that_fails_on_the_store_is_503_and_a_bug_stays_500(
    make_service: ServiceFactory, monkeypatch: pytest.MonkeyPatch
) -> None:
    svc = make_service()
    sup = svc.user("sup")
    streams = svc.state.reads.streams
    lost = _wrapped(_pg_refused())

    def unreachable(stream: str | None = None) -> dict[str, Any]:
        raise lost

    monkeypatch.setattr(streams, "stats", unreachable)
    r = svc.client.get("/api/v1/stats", headers=sup)
    assert r.status_code == 503
    assert r.json()["detail"].startswith("the database is unavailable: unreachable (")
    assert "Retry-After" in r.headers

    def bug(stream: str | None = None) -> dict[str, Any]:
        raise IntegrityError("SELECT", {}, sqlite3.IntegrityError("not a storage fault"))

    monkeypatch.setattr(streams, "stats", bug)
    with pytest.raises(IntegrityError):
        svc.client.get("/api/v1/stats", headers=sup)


def test_healthz_reports_failing_wal_checkpoints(
    make_service: ServiceFactory, tmp_path: Path
) -> None:
    svc = make_service()
    checkpointer = svc.state.checkpointer
    assert checkpointer is not None  # SQLite
    checkpointer.health.failed(classify(_wrapped(_sqlite_full(tmp_path)), tmp_path))
    health = svc.client.get("/healthz")
    assert health.status_code == 200  # writes may still work: the WAL only grows
    ckpt = health.json()["wal_checkpoints"]
    assert (ckpt["status"], ckpt["problem"], ckpt["failures"]) == ("failing", "disk full", 1)
    assert health.json()["store"] == {"status": "ok"}
    checkpointer.health.succeeded()
    assert svc.client.get("/healthz").json()["wal_checkpoints"] == {"status": "ok"}


def test_healthz_is_503_when_the_writer_thread_is_gone(make_service: ServiceFactory) -> None:
    svc = make_service()
    svc.state.writer.stop()
    r = svc.client.get("/healthz")
    assert r.status_code == 503
    assert (r.json()["status"], r.json()["writer"]) == ("down", "stopped")


def test_healthz_sees_a_fault_end_without_a_new_write(
    make_service: ServiceFactory, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """An idle service tries the store on its own while a fault is on: once the store
    takes writes again, /healthz says so before any robot posts."""
    svc = make_service()
    robot = svc.robot()
    svc.post_many(robot, "AB")
    writer = svc.state.writer
    writer.probe_s = 0.05
    full = _wrapped(_sqlite_full(tmp_path))
    probes: list[str] = []

    def refuse(*_: object) -> None:
        raise full

    def probe_refused() -> None:
        probes.append("refused")
        raise full

    monkeypatch.setattr(writer.repo, "write", refuse)
    monkeypatch.setattr(writer.repo, "probe_write", probe_refused)
    r = svc.client.post("/api/v1/objects", json={"features": vec("C")}, headers=robot)
    assert r.status_code == 503
    deadline = time.monotonic() + WAIT_S
    while len(probes) < 3 and time.monotonic() < deadline:
        time.sleep(0.02)
    store = svc.client.get("/healthz").json()["store"]
    assert (store["status"], store["problem"]) == ("failing", "disk full")
    assert store["failures"] >= 1 + 3  # the commit, then the probes

    monkeypatch.undo()  # space is back; nothing is posted
    deadline = time.monotonic() + WAIT_S
    while svc.client.get("/healthz").json()["store"] != {"status": "ok"}:
        assert time.monotonic() < deadline, "the fault's end was never noticed"
        time.sleep(0.02)
    assert svc.post(robot, vec("C"))["vertex"] == 2

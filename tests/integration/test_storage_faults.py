"""Real storage faults under a real ``oscl serve``: a full disk, a file system that turns
read-only, a PostgreSQL database that refuses writes and then connections.

Each fault is the operating system's or the database's own, not a stand-in: the
SQLite file lives alone on a small tmpfs that a filler file fills to ENOSPC, or on an
ext4 image that the kernel remounts read-only after an error (``errors=remount-ro``);
PostgreSQL is told ``default_transaction_read_only`` and ``ALLOW_CONNECTIONS false``
and has the server's connections terminated under it. The server's logs stay in its
data folder on the normal disk.

The contract checked: a write the store refuses gets 503 with ``Retry-After`` and a
``detail`` naming the fault, and changes nothing; reads go on showing the state from
before the fault; ``/healthz`` reports the store as failing; the log has one line when
the fault begins and one when it ends, and no traceback; once the store is back, the
next writes succeed, and the state equals that of a reference server (SQLite on the
normal disk) fed the same successful requests — also after SIGKILL and a restart, with
``PRAGMA integrity_check`` ok in between.

Why not ``mount -o remount,ro`` under a running server: Linux refuses it (EBUSY) while
any process holds a file of that file system open for writing, as a database server
always does. A running database's file system turns read-only by the kernel's error
handling, which is what the ext4 test provokes (through ``trigger_fs_error``); a plain
remount is used where it works, on a stopped server (the start-up test).

Mounting needs root; without it (or without tmpfs, loop devices, ext4 tools) these
tests skip and say why. The PostgreSQL test follows the ``backend`` fixture: skipped
without a server on 127.0.0.1:5432, failed instead under ``OSCL_REQUIRE_POSTGRES=1``.
"""

from __future__ import annotations

import contextlib
import errno
import functools
import os
import shutil
import signal
import sqlite3
import subprocess
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import httpx
import pytest

from tests.support.api import (
    OBJECTS,
    Pair,
    all_objects,
    answer_all,
    burst,
    check_acknowledged,
    check_consistent,
    clustered,
    credentials,
    ok,
    post_all,
    reference_pair,
    state,
    stripped,
    with_refs,
)
from tests.support.postgres import PG_ADMIN_URL

from .conftest import ServerError

if TYPE_CHECKING:
    from .conftest import Backend, Live, LiveServer

pytestmark = pytest.mark.slow

DISK_MB = 32
EXT4_MB = 64
WRITES_FAIL = "writes to the database fail: "
WRITES_BACK = "writes to the database succeed again after "


# ------------------------------------------------------------ file systems
def _run(*cmd: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=False)


@functools.cache
def _cannot_mount() -> str | None:
    """Why a tmpfs cannot be mounted here, or ``None``."""
    if os.geteuid() != 0:
        return "mounting a tmpfs needs root"
    if shutil.which("mount") is None or shutil.which("umount") is None:
        return "no mount / umount command"
    with tempfile.TemporaryDirectory() as d:
        r = _run("mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", d)
        if r.returncode != 0:
            return f"cannot mount a tmpfs (needs CAP_SYS_ADMIN): {' '.join(r.stderr.split())}"
        _run("umount", d)
    return None


@functools.cache
def _cannot_use_ext4() -> str | None:
    """Why an ext4 image cannot be loop-mounted here, or ``None``."""
    reason = _cannot_mount()
    if reason is not None:
        return reason
    for tool in ("mkfs.ext4", "e2fsck", "losetup", "findmnt"):
        if shutil.which(tool) is None:
            return f"no {tool}"
    if "ext4" not in Path("/proc/filesystems").read_text():
        return "the kernel has no ext4"
    if not Path("/dev/loop-control").exists():
        return "no loop devices (/dev/loop-control)"
    return None


def _unmount(path: Path) -> None:
    r = _run("umount", str(path))
    if r.returncode != 0:  # something still holds it: detach it now, it goes when released
        r = _run("umount", "-l", str(path))
    assert r.returncode == 0, f"cannot unmount {path}: {r.stderr}"


def _read_only(path: Path) -> bool:
    """Whether creating a file in ``path`` fails with EROFS.

    (An ext4 that failed shows ``emergency_ro`` among its mount options, not ``ro``.)
    """
    try:
        (path / ".write-probe").touch()
    except OSError as exc:
        return exc.errno == errno.EROFS
    (path / ".write-probe").unlink()
    return False


@dataclass
class Disk:
    """A small file system at ``path`` that holds the database file and nothing else."""

    path: Path

    @property
    def db(self) -> Path:
        return self.path / "oscl.db"

    @property
    def url(self) -> str:
        return f"sqlite:///{self.db}"

    @property
    def filler(self) -> Path:
        return self.path / "filler"

    def fill(self) -> int:
        """Grow a filler file until the file system refuses one more byte; its size."""
        written = 0
        with self.filler.open("ab", buffering=0) as f:
            for chunk in (1 << 20, 4096, 1):
                while True:
                    try:
                        written += f.write(b"\0" * chunk) or 0
                    except OSError as exc:
                        if exc.errno != errno.ENOSPC:
                            raise
                        break
        assert written > 0
        return written

    def free(self) -> None:
        self.filler.unlink()

    def remount(self, mode: str) -> None:
        r = _run("mount", "-o", f"remount,{mode}", str(self.path))
        assert r.returncode == 0, r.stderr


@dataclass
class Ext4(Disk):
    """An ext4 image, loop-mounted with ``errors=remount-ro``, at ``path``."""

    image: Path

    def mount(self) -> None:
        r = _run("mount", "-o", "loop,errors=remount-ro", str(self.image), str(self.path))
        assert r.returncode == 0, r.stderr

    def trigger_error(self) -> None:
        """Report a file system error to ext4: the kernel remounts it read-only at once."""
        source = _run("findmnt", "-n", "-o", "SOURCE", "--target", str(self.path)).stdout
        trigger = Path("/sys/fs/ext4") / Path(source.strip()).name / "trigger_fs_error"
        if not trigger.exists():
            pytest.skip(f"this kernel has no {trigger}")
        trigger.write_text("oscl storage-fault test\n")
        assert _read_only(self.path)

    def repair(self) -> None:
        """What an operator does: unmount, check the file system, mount it again."""
        _unmount(self.path)
        r = _run("e2fsck", "-fy", str(self.image))
        assert r.returncode in (0, 1), r.stdout + r.stderr  # 1: errors corrected
        self.mount()


def _close_servers(live: Live) -> None:
    """Kill every server first: a mounted file system they hold open cannot go."""
    for s in live.servers:
        s.close()


@pytest.fixture
def disk(live: Live, tmp_path: Path) -> Iterator[Disk]:
    """A fresh tmpfs of ``DISK_MB`` MiB under ``tmp_path`` (unmounted at teardown)."""
    reason = _cannot_mount()
    if reason is not None:
        pytest.skip(reason)
    path = tmp_path / "disk"
    path.mkdir()
    r = _run("mount", "-t", "tmpfs", "-o", f"size={DISK_MB}m", "tmpfs", str(path))
    assert r.returncode == 0, r.stderr
    try:
        yield Disk(path)
    finally:
        _close_servers(live)
        _unmount(path)


@pytest.fixture
def ext4(live: Live, tmp_path: Path) -> Iterator[Ext4]:
    reason = _cannot_use_ext4()
    if reason is not None:
        pytest.skip(reason)
    image = tmp_path / "ext4.img"
    with image.open("wb") as f:
        f.truncate(EXT4_MB << 20)
    # No journal: an ext4 journal is aborted by the error, which fsck then replays.
    r = _run("mkfs.ext4", "-q", "-F", "-O", "^has_journal", str(image))
    assert r.returncode == 0, r.stderr
    fs = Ext4(tmp_path / "ext4", image)
    fs.path.mkdir()
    fs.mount()
    try:
        yield fs
    finally:
        _close_servers(live)
        _unmount(fs.path)


# ------------------------------------------------------------ the scenario
def _refused_writes(p: Pair, before: dict[str, Any], detail: str) -> None:
    """A post, a batch post and an answer, each answered 503 with ``detail`` and Retry-After."""
    robot = p.failing.robot(p.keys[0])
    sup = p.sups[0]
    [top, *_] = before["queries"]["pending"]
    answers = [
        robot.post(OBJECTS, json=p.items[30]),
        robot.post(f"{OBJECTS}/batch", json={"objects": [p.items[31], p.belt[0]]}),
        sup.post(f"/api/v1/queries/{top['id']}/answer", json={"label": "refused"}),
    ]
    for r in answers:
        assert r.status_code == 503, f"{r.request.url}: {r.status_code} {r.text}"
        assert r.json()["detail"].startswith(detail), r.text
        assert int(r.headers["Retry-After"]) >= 1


def _health(server: LiveServer) -> dict[str, Any]:
    body: dict[str, Any] = ok(httpx.get(f"{server.url}/healthz", timeout=30))
    assert (body["status"], body["writer"]) == ("ok", "running")
    return body


def _recovers(p: Pair) -> None:
    """The rest of the script on both servers; the faulty one ends equal to the reference."""
    for server, key, sup in p.both():
        post_all(server, key, p.items[30:] + p.belt)
        answer_all(sup, at_most=4)
    assert stripped(p.state()) == stripped(state(p.reference, p.sups[1], p.keys[1]))
    check_consistent(p.sups[0])
    assert _health(p.failing)["store"] == {"status": "ok"}


def _integrity(db: Path) -> None:
    with contextlib.closing(sqlite3.connect(db)) as conn:
        assert conn.execute("PRAGMA integrity_check").fetchall() == [("ok",)]


def _survives_sigkill(server: LiveServer, sup: httpx.Client, key: str, db: Path) -> None:
    """Nothing acknowledged is lost and nothing refused appears after kill -9 + restart."""
    before = state(server, sup, key)
    server.kill9()
    _integrity(db)
    server.start()
    assert state(server, sup, key) == before


def _empty_wal(db: Path) -> None:
    """Copy the WAL into the database file and truncate it to zero bytes.

    SQLite reuses the room a WAL already holds, so on a full disk a write that fits
    in it still succeeds (and rightly so). Emptied first, the very next write needs
    new space: every write after the fill is refused, whatever its size.
    """
    with contextlib.closing(sqlite3.connect(db, timeout=30)) as conn:
        for _ in range(100):
            busy, _, _ = conn.execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchone()
            if busy == 0:
                break
            time.sleep(0.1)  # a reader of the server still holds an older snapshot
        assert busy == 0, "the WAL stayed in use"
    assert Path(f"{db}-wal").stat().st_size == 0


def _log_lines(server: LiveServer, needle: str) -> list[str]:
    return [line for line in server.log_text().splitlines() if needle in line]


def _no_traceback(server: LiveServer) -> None:
    text = server.log_text()
    assert "Traceback" not in text, text


# ---------------------------------------------------------------- full disk
@pytest.mark.parametrize("backend", ["sqlite"], indirect=True)
def test_a_full_disk_refuses_writes_with_503_and_the_service_recovers_when_space_returns(
    live: Live, disk: Disk
) -> None:
    p = reference_pair(live, seed=70, database_url=disk.url)
    before = p.state()
    _empty_wal(disk.db)
    disk.fill()

    _refused_writes(p, before, "the database refused the write: disk full (")
    assert p.state() == before  # reads answer, and show the state before the fault
    store = _health(p.failing)["store"]
    assert (store["status"], store["problem"]) == ("failing", "disk full")
    assert store["failures"] >= 3

    disk.free()
    _recovers(p)
    [fail] = _log_lines(p.failing, WRITES_FAIL)
    assert "disk full (database or disk is full)" in fail
    assert len(_log_lines(p.failing, WRITES_BACK)) == 1
    _no_traceback(p.failing)
    _survives_sigkill(p.failing, p.sups[0], p.keys[0], disk.db)


@pytest.mark.parametrize("backend", ["sqlite"], indirect=True)
def test_a_disk_that_fills_during_a_burst_stores_every_201_and_no_503(
    live: Live, disk: Disk
) -> None:
    server = live.server("burst", sqlite=True, omega="3", database_url=disk.url)
    key = credentials(server)
    server.start()
    sup = server.supervisor("sup")  # signing in writes a token: before the disk fills
    items = with_refs(clustered(450, seed=72), "b")
    shares = [items[k::3] for k in range(3)]

    acked, unknown, _ = burst(
        server, key, shares, after_acks=40, end=disk.fill, unavailable_ok=True
    )

    assert unknown == []
    acked_refs = {p["source_ref"] for p, _ in acked}
    refused = [p for p in items if p["source_ref"] not in acked_refs]
    assert refused, "the disk filled, yet every post was stored"
    objs = all_objects(sup)
    check_acknowledged(objs, acked)
    assert {o["source_ref"] for o in objs} == acked_refs  # no 503 was stored
    assert _health(server)["store"]["problem"] == "disk full"

    disk.free()
    post_all(server, key, refused)
    objs = check_consistent(sup)
    assert sorted(o["source_ref"] for o in objs) == sorted(p["source_ref"] for p in items)
    # A smaller group commit may still fit where a larger one failed, so the burst can
    # hold more than one episode; each is logged, and each names the full disk.
    fails = _log_lines(server, WRITES_FAIL)
    assert fails
    assert all("disk full (" in line for line in fails), fails
    assert _log_lines(server, WRITES_BACK)
    _no_traceback(server)
    _survives_sigkill(server, sup, key, disk.db)


# ---------------------------------------------------------------- read-only
@pytest.mark.parametrize("backend", ["sqlite"], indirect=True)
def test_a_file_system_turned_read_only_refuses_writes_and_the_service_recovers_after_repair(
    live: Live, ext4: Ext4
) -> None:
    p = reference_pair(live, seed=70, database_url=ext4.url)
    before = p.state()
    ext4.trigger_error()

    _refused_writes(p, before, "the database refused the write: read-only (")
    assert p.state() == before
    store = _health(p.failing)["store"]
    assert (store["status"], store["problem"]) == ("failing", "read-only")
    assert len(_log_lines(p.failing, WRITES_FAIL)) == 1

    # The kernel keeps an ext4 that failed read-only until it is checked: the operator
    # stops the service (it shuts down cleanly), repairs the file system, starts it.
    assert p.failing.stop() in (0, -signal.SIGTERM)
    ext4.repair()
    _integrity(ext4.db)
    p.failing.start()
    assert p.state() == before
    _recovers(p)
    _no_traceback(p.failing)
    _survives_sigkill(p.failing, p.sups[0], p.keys[0], ext4.db)


@pytest.mark.parametrize("backend", ["sqlite"], indirect=True)
def test_a_full_or_read_only_store_stops_the_start_up_with_one_clear_line(
    live: Live, disk: Disk
) -> None:
    server = live.server("startup", sqlite=True, database_url=disk.url)
    key = credentials(server)
    server.start()
    post_all(server, key, with_refs(clustered(12, seed=73), "s"))
    sup = server.supervisor("sup")
    before = state(server, sup, key)
    assert server.stop() in (0, -signal.SIGTERM)

    def refused_start(reason: str) -> None:
        with pytest.raises(ServerError):
            server.start()
        assert server.proc is not None
        assert server.proc.returncode == 1
        text = server.log_text()
        want = f"oscl: error: cannot serve: the store at {disk.url} cannot take writes: {reason} ("
        assert want in text, text
        assert "Traceback" not in text, text

    disk.fill()
    refused_start("disk full")
    disk.free()
    disk.remount("ro")
    refused_start("read-only")
    disk.remount("rw")
    server.start()
    assert state(server, sup, key) == before
    _integrity(disk.db)


# ---------------------------------------------------------------- PostgreSQL
def _pg_admin(db: str, *statements: str) -> None:
    """Run ``statements`` as the superuser, then cut every connection to ``db``."""
    import psycopg

    with psycopg.connect(PG_ADMIN_URL, autocommit=True, connect_timeout=10) as conn:
        for sql in statements:
            conn.execute(sql)
        conn.execute(
            "SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
            "WHERE datname = %s AND pid <> pg_backend_pid()",
            (db,),
        )


@pytest.mark.parametrize("backend", ["postgres"], indirect=True)
def test_a_postgresql_database_that_refuses_writes_then_connections_gives_503_and_recovers(
    live: Live, backend: Backend
) -> None:
    db = backend.env["OSCL_DATABASE_URL"].rsplit("/", 1)[1]
    p = reference_pair(live, seed=70)
    before = p.state()

    # Read-only (as a hot standby after a failover would be), every connection cut.
    _pg_admin(db, f'ALTER DATABASE "{db}" SET default_transaction_read_only = on')
    _refused_writes(p, before, "the database refused the write: read-only (cannot execute ")
    assert p.state() == before  # the pool reconnected for the reads
    assert _health(p.failing)["store"]["problem"] == "read-only"

    # No connection at all: the writer cannot even reload its graph, and stays stale.
    _pg_admin(db, f'ALTER DATABASE "{db}" ALLOW_CONNECTIONS false')
    robot = p.failing.robot(p.keys[0])
    for r in (
        robot.post(OBJECTS, json=p.items[30]),
        robot.post(OBJECTS, json=p.items[31]),
        p.sups[0].get("/api/v1/stats"),
    ):
        assert r.status_code == 503, r.text
        assert "unreachable (" in r.json()["detail"], r.text
        assert int(r.headers["Retry-After"]) >= 1
    assert _health(p.failing)["store"]["problem"] == "unreachable"

    _pg_admin(
        db,
        f'ALTER DATABASE "{db}" ALLOW_CONNECTIONS true',
        f'ALTER DATABASE "{db}" RESET default_transaction_read_only',
    )
    assert p.state() == before
    _recovers(p)
    assert len(_log_lines(p.failing, WRITES_FAIL + "read-only")) == 1
    assert len(_log_lines(p.failing, WRITES_FAIL + "unreachable")) == 1
    assert len(_log_lines(p.failing, WRITES_BACK)) == 1
    _no_traceback(p.failing)

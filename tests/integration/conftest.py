"""A real ``oscl serve`` process for the live tests, on SQLite and on PostgreSQL.

:class:`LiveServer` starts ``python -m app.cli serve`` on a free loopback port, waits
for ``GET /healthz``, and can be killed (SIGKILL), stopped (SIGTERM) and restarted on
the same data folder or database. Credentials are made with the CLI (``keys add``,
``users add --password-stdin``) in a subprocess with the server's environment, so
``OSCL_DATABASE_URL`` applies to them too.

The ``backend`` fixture runs a test on SQLite (a file under ``tmp_path``) and on
PostgreSQL (a fresh database per test on ``127.0.0.1:5432``, user ``postgres``).
Without a reachable PostgreSQL the postgres case is skipped, unless
``OSCL_REQUIRE_POSTGRES=1``, where it fails.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import pytest
from websockets.sync.client import ClientConnection, connect

from tests.support.live import free_port, run_oscl
from tests.support.postgres import PG_SERVER_URL, postgres_database, require_postgres

REPO = Path(__file__).resolve().parents[2]
START_TIMEOUT_S = 60.0
STOP_TIMEOUT_S = 30.0
HTTP_TIMEOUT_S = 60.0
PASSWORD = "correct horse battery"


# ------------------------------------------------------------------ backends
@dataclass
class Backend:
    """Where a test's server keeps its store."""

    name: str
    env: dict[str, str] = field(default_factory=dict)


@pytest.fixture(params=["sqlite", "postgres"])
def backend(request: pytest.FixtureRequest) -> Iterator[Backend]:
    if request.param == "sqlite":
        yield Backend("sqlite")
        return
    require_postgres()
    with postgres_database() as db:
        # A session time zone other than UTC (libpq reads PGTZ): times must still come
        # back as UTC, equal to those the server returned before storing them.
        env = {"OSCL_DATABASE_URL": PG_SERVER_URL.format(db=db), "PGTZ": "Asia/Kolkata"}
        yield Backend("postgres", env)


# --------------------------------------------------------------- WebSocket
class EventReader:
    """A WebSocket client reading ``/api/v1/events`` in a thread, into a list.

    Connecting returns after the ``ready`` message, so the subscription is live and
    the replay (with ``after``) is complete; :attr:`replayed` holds the replay.
    """

    def __init__(self, url: str, headers: dict[str, str]) -> None:
        self.url = url
        self.headers = headers
        self.replayed: list[dict[str, Any]] = []
        self.ready: dict[str, Any] | None = None
        self.events: list[dict[str, Any]] = []
        self.error: BaseException | None = None
        self.closed = threading.Event()
        self._cond = threading.Condition()
        self._ws: ClientConnection | None = None
        self._thread: threading.Thread | None = None

    def __enter__(self) -> EventReader:
        # As a context manager: websockets ≥ 17.1 warns about a bare connect().
        self._ws = connect(self.url, additional_headers=self.headers, open_timeout=30).__enter__()
        while self.ready is None:
            msg = json.loads(self._ws.recv(timeout=60))
            if msg.get("type") == "ready":
                self.ready = msg
            else:
                self.replayed.append(msg)
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()
        return self

    def _read(self) -> None:
        assert self._ws is not None
        try:
            for text in self._ws:
                with self._cond:
                    self.events.append(json.loads(text))
                    self._cond.notify_all()
        except Exception as exc:  # a closed socket ends the loop; keep what ended it
            self.error = exc
        finally:
            self.closed.set()
            with self._cond:
                self._cond.notify_all()

    def wait_for(
        self, done: Callable[[list[dict[str, Any]]], bool], timeout: float = 60.0
    ) -> list[dict[str, Any]]:
        """Wait until ``done(events)``; a copy of the events read so far."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while not done(self.events):
                left = deadline - time.monotonic()
                if left <= 0 or self.closed.is_set():
                    seen = [(e.get("id"), e.get("type")) for e in self.events]
                    raise AssertionError(
                        f"WebSocket events never satisfied the condition "
                        f"(closed={self.closed.is_set()}, error={self.error!r}); "
                        f"got {len(seen)}, the last: {seen[-20:]}"
                    )
                self._cond.wait(min(left, 0.5))
            return list(self.events)

    def wait_for_id(self, last_id: int, timeout: float = 60.0) -> list[dict[str, Any]]:
        return self.wait_for(lambda ev: bool(ev) and ev[-1].get("id", -1) >= last_id, timeout)

    def __exit__(self, *exc: object) -> None:
        ws, self._ws = self._ws, None
        if ws is not None:
            ws.close()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(30)


# --------------------------------------------------------------- the server
class ServerError(RuntimeError):
    pass


class LiveServer:
    """One ``oscl serve`` subprocess on a data folder (and perhaps a PostgreSQL database).

    Parameters
    ----------
    data_dir : the ``--data-dir`` (the SQLite file and server logs live there).
    env : ``OSCL_*`` settings on top of the inherited environment.
    """

    def __init__(self, data_dir: Path, env: dict[str, str]) -> None:
        self.data_dir = data_dir
        self.data_dir.mkdir(parents=True, exist_ok=True)
        base = {k: v for k, v in os.environ.items() if not k.startswith("OSCL_")}
        # Streams of the paper's method unless a test asks for the default learner
        # (OSCL_LEARNER=active): these tests script its queries.
        quiet = {"OSCL_LOG_FORMAT": "text", "OSCL_LOG_LEVEL": "WARNING", "OSCL_LEARNER": "exemplar"}
        self.env = {**base, **quiet, **env}
        self.port: int | None = None
        self.proc: subprocess.Popen[bytes] | None = None
        self.starts = 0
        self._log: Path | None = None
        self._clients: list[httpx.Client] = []
        self._readers: list[EventReader] = []

    # -------------------------------------------------------- addresses
    @property
    def url(self) -> str:
        assert self.port is not None, "the server was never started"
        return f"http://127.0.0.1:{self.port}"

    def ws_url(self, after: int | None = None, stream: str | None = None) -> str:
        assert self.port is not None, "the server was never started"
        params = [f"after={after}"] if after is not None else []
        if stream is not None:
            params.append(f"stream={stream}")
        query = f"?{'&'.join(params)}" if params else ""
        return f"ws://127.0.0.1:{self.port}/api/v1/events{query}"

    # -------------------------------------------------------- command line
    def cli(self, *args: str, stdin: str | None = None) -> str:
        """Run ``python -m app.cli ARGS --data-dir D`` with the server's environment."""
        done = run_oscl(self.data_dir, self.env, *args, stdin=stdin)
        if done.returncode != 0:
            raise ServerError(
                f"oscl {' '.join(args)} exited with {done.returncode}:\n{done.stderr}"
            )
        return done.stdout

    def add_key(self, name: str) -> str:
        """A new robot key (``oscl keys add`` prints it on stdout)."""
        return self.cli("keys", "add", name).strip()

    def add_user(self, name: str, role: str = "supervisor", password: str = PASSWORD) -> None:
        self.cli("users", "add", name, "--role", role, "--password-stdin", stdin=password + "\n")

    # ------------------------------------------------------- life cycle
    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def start(self, wait: bool = True) -> None:
        """Start on the previous port (restarts keep the address), else a free one.

        ``wait=False`` returns as soon as the process exists (to kill it during its
        start-up); otherwise this waits until ``/healthz`` answers.
        """
        assert not self.running, "already running"
        for attempt in range(3):
            if self.port is None or attempt > 0:
                self.port = free_port()
            self.starts += 1
            self._log = self.data_dir / f"server-{self.starts}.log"
            with self._log.open("wb") as log:
                self.proc = subprocess.Popen(
                    [
                        sys.executable,
                        "-m",
                        "app.cli",
                        "serve",
                        "--host",
                        "127.0.0.1",
                        "--port",
                        str(self.port),
                        "--data-dir",
                        str(self.data_dir),
                    ],
                    cwd=REPO,
                    env=self.env,
                    stdin=subprocess.DEVNULL,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                )
            if not wait:
                return
            try:
                self._wait_healthy()
                return
            except ServerError:
                if "address already in use" in self.log_text().lower() and attempt < 2:
                    continue
                raise
        raise AssertionError("unreachable")  # pragma: no cover

    def _wait_healthy(self) -> None:
        assert self.proc is not None
        deadline = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise ServerError(
                    f"oscl serve exited with {self.proc.returncode} before it was healthy; "
                    f"its output:\n{self.log_text()}"
                )
            try:
                r = httpx.get(f"{self.url}/healthz", timeout=2.0)
                if r.status_code == 200:
                    return
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        self.proc.kill()
        self.proc.wait(STOP_TIMEOUT_S)
        raise ServerError(
            f"oscl serve was not healthy within {START_TIMEOUT_S:.0f} s; "
            f"its output:\n{self.log_text()}"
        )

    def log_text(self) -> str:
        if self._log is None or not self._log.exists():
            return ""
        return self._log.read_text(errors="replace")[-20_000:]

    def kill9(self) -> None:
        """SIGKILL: no shutdown, no flush; what was committed is all there is."""
        assert self.proc is not None
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(STOP_TIMEOUT_S)

    def stop(self) -> int:
        """SIGTERM and wait (the writer finishes what was queued); the exit status."""
        assert self.proc is not None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(STOP_TIMEOUT_S)
                raise ServerError(
                    f"oscl serve ignored SIGTERM for {STOP_TIMEOUT_S:.0f} s; "
                    f"its output:\n{self.log_text()}"
                ) from None
        return int(self.proc.returncode)

    def restart(self) -> None:
        """SIGTERM (if it still runs), then start again on the same store."""
        if self.running:
            self.stop()
        self.start()

    def close(self) -> None:
        for reader in self._readers:
            reader.__exit__(None, None, None)
        for c in self._clients:
            c.close()
        if self.running:
            assert self.proc is not None
            self.proc.kill()
            self.proc.wait(STOP_TIMEOUT_S)

    # ------------------------------------------------------------ clients
    def client(self, headers: dict[str, str]) -> httpx.Client:
        """An HTTP client to the current address (closed at teardown)."""
        c = httpx.Client(base_url=self.url, headers=headers, timeout=HTTP_TIMEOUT_S)
        self._clients.append(c)
        return c

    def robot(self, key: str) -> httpx.Client:
        return self.client({"X-API-Key": key})

    def token(self, name: str, password: str = PASSWORD) -> str:
        r = httpx.post(
            f"{self.url}/api/v1/auth/token",
            data={"username": name, "password": password},
            timeout=HTTP_TIMEOUT_S,
        )
        assert r.status_code == 200, r.text
        return str(r.json()["access_token"])

    def supervisor(self, name: str, password: str = PASSWORD) -> httpx.Client:
        """A client signed in as ``name`` with a fresh bearer token."""
        return self.client({"Authorization": f"Bearer {self.token(name, password)}"})

    def events(self, key: str, after: int | None = None, stream: str | None = None) -> EventReader:
        """A WebSocket reader (use it as a context manager) signed in with a robot key."""
        return self.events_with({"X-API-Key": key}, after, stream)

    def events_with(
        self, headers: dict[str, str], after: int | None = None, stream: str | None = None
    ) -> EventReader:
        reader = EventReader(self.ws_url(after, stream), headers)
        self._readers.append(reader)
        return reader

    def replay(self, key: str, after: int = 0) -> tuple[list[dict[str, Any]], int | None]:
        """Every logged event after ``after`` and the ``ready`` message's ``last_event_id``."""
        with self.events(key, after=after) as r:
            assert r.ready is not None
            return list(r.replayed), r.ready["last_event_id"]


@dataclass
class Live:
    """A test's servers, all on its backend; every one is killed at teardown."""

    backend: Backend
    root: Path
    servers: list[LiveServer] = field(default_factory=list)

    def server(self, name: str = "server", *, sqlite: bool = False, **settings: str) -> LiveServer:
        """A new (not yet started) server; ``settings`` are ``OSCL_*`` without the prefix.

        It uses the test's backend, or SQLite under its folder with ``sqlite=True``.
        """
        env = {} if sqlite else dict(self.backend.env)
        env.update({f"OSCL_{k.upper()}": v for k, v in settings.items()})
        s = LiveServer(self.root / name, env)
        self.servers.append(s)
        return s


@pytest.fixture
def live(backend: Backend, tmp_path: Path) -> Iterator[Live]:
    holder = Live(backend, tmp_path)
    try:
        yield holder
    finally:
        for s in holder.servers:
            s.close()

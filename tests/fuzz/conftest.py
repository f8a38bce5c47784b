"""One seeded service for the schema-driven fuzzing, and what every fuzzed request goes through.

The service is ``create_app(Settings(...))`` run in-process by Starlette's ``TestClient``
(lifespan entered: migrations, graph load, writer thread), on a real SQLite file. It is
seeded with a robot key, a supervisor, an admin and ``N_OBJECTS`` small feature vectors,
one of whose queries is answered, so ids, queries and labels exist for the fuzzer to hit.

Each generated case is prepared exactly as schemathesis' own ``requests`` transport would
send it (``requests.Request(...).prepare()`` on ``case.as_transport_kwargs()``) and then
sent through the ``TestClient``, so nothing leaves the process. Around every request:

- a snapshot of what is stored (``GET /api/v1/stats`` as admin, plus a digest of the
  tables a request can change) before, and after any 4xx: a refusal changes nothing;
- a watchdog: a request that has not answered after ``HANG_S`` dumps every thread's
  stack and fails the case (a hang is a bug, not a slow test);
- credentials repair: the fuzzer may legitimately disable our accounts, revoke our key or
  sign our token out (admin routes, ``DELETE /auth/token``); they are restored in-process
  after such a success, so later cases still run with valid credentials.

Feature extraction: a valid ``points`` or RGB-D payload goes to the HMP worker processes,
which cost 0.02–5 s of CPU per object (see ``test_api_fuzz`` for the numbers). The fuzzed
service replaces only the sparse coding by :class:`CheapFeatures`: every check that can
refuse a payload (the same ``prepare_lidar`` / ``prepare_rgbd`` the workers run) still
runs, and the result is a deterministic vector of the real dimension. The real worker
path is exercised by the targeted tests in ``test_api_fuzz.py`` on a separate service.
"""

from __future__ import annotations

import faulthandler
import hashlib
import os
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import requests
from argon2 import PasswordHasher
from fastapi.testclient import TestClient
from numpy.typing import NDArray
from sqlalchemy import text

from app import security
from app.api.deps import ServiceState
from app.errors import AuthError
from app.main import create_app
from app.services.features import FeatureService
from app.settings import Settings
from oscl_core.features.pipeline import prepare_lidar, prepare_rgbd

PASSWORD = "fuzz-password-1"
DIM = 8
N_OBJECTS = 20
HANG_S = 30.0
BASE_URL = "http://testserver"

# Quiet logs, a real file without an fsync per commit, ω = 3; and small input limits, so
# that the valid payloads the fuzzer draws stay cheap (beyond them: a 413).
SERVICE_SETTINGS: dict[str, Any] = {
    "log_format": "text",
    "log_level": "WARNING",
    "sqlite_synchronous": "NORMAL",
    "omega": 3,
    "dev": False,
    "max_points": 4,
    "max_image_pixels": 4096,
    "max_batch": 8,
    # The fuzzer's random sign-ins all come from one address ("testclient").
    "sign_in_failures_per_address": 10**9,
}

# Distinctive names: the fuzzer's random sign-ins never throttle them (10 failures per name).
ROBOT, SUPERVISOR, ADMIN = "fuzz-robot-q7", "fuzz-supervisor-q7", "fuzz-admin-q7"

# What may legitimately take our credentials away when it succeeds.
REVOKING = {
    "POST /api/v1/users/{user_id}/disable",
    "DELETE /api/v1/keys/{key_id}",
    "DELETE /api/v1/auth/token",
    "DELETE /api/v1/auth/session",
}

# The tables a request can change, reduced to what a refusal must leave alone.
_DIGEST = {
    "streams": "SELECT id, name, dim FROM streams ORDER BY id",
    "objects": "SELECT id, role, center_id, label, label_source, labelled_by, queried "
    "FROM objects ORDER BY id",
    "queries": "SELECT id, status, cluster_size, leased_by, lease_expires_at, answer, "
    "answered_by FROM queries ORDER BY id",
    "answers": "SELECT count(*), max(id) FROM answers",
    "features": "SELECT count(*) FROM features",
    "media": "SELECT count(*), sum(length(data)) FROM media",
    "users": "SELECT id, name, role, disabled FROM users ORDER BY id",
    "api_keys": "SELECT id, revoked_at FROM api_keys ORDER BY id",
    "tokens": "SELECT count(*), count(revoked_at) FROM tokens",
    "events": "SELECT count(*), max(id) FROM events",
}


def _vector(i: int) -> list[float]:
    """Five well separated cluster means in 8 dimensions, with a little jitter."""
    rng = np.random.default_rng(i)
    mean = np.full(DIM, 10.0 * (i % 5))
    return [float(x) for x in mean + rng.normal(0, 0.1, DIM)]


class CheapFeatures:
    """The feature service with the sparse coding replaced by a hash (see the module doc).

    ``prepare_lidar`` / ``prepare_rgbd`` are the workers' own input preparation: every
    refusal they raise (points at the origin, non-finite values, empty crops) is raised
    here too, from a thread, as a worker's would be.
    """

    def __init__(self, settings: Settings, dims: tuple[int, int]) -> None:
        self.settings = settings
        self.rgbd_dim, self.lidar_dim = dims
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="cheap-features")

    @staticmethod
    def _hashed(images: dict[str, NDArray[np.float64]], dim: int) -> NDArray[np.float32]:
        h = hashlib.sha256()
        for name in sorted(images):
            h.update(np.ascontiguousarray(images[name], dtype=np.float64).tobytes())
        rng = np.random.default_rng(int.from_bytes(h.digest()[:8], "little"))
        x = rng.random(dim).astype(np.float32)
        out: NDArray[np.float32] = x / np.linalg.norm(x)
        return out

    def in_order(self, robot: int) -> Any:
        """As the local service's: objects are inserted as their features are ready."""
        return FeatureService.in_order(self, robot)  # type: ignore[arg-type]

    def lidar(self, points: NDArray[np.float32]) -> Future[NDArray[np.float32]]:
        TALLY.features["points"] += 1

        def job() -> NDArray[np.float32]:
            images = prepare_lidar(points, resolution_deg=self.settings.resolution_deg)
            return self._hashed(images, self.lidar_dim)

        return self._pool.submit(job)

    def rgbd(
        self, rgb: NDArray[np.uint8], depth: NDArray[np.uint16], loc: tuple[int, int] | None
    ) -> Future[NDArray[np.float32]]:
        TALLY.features["rgbd"] += 1

        def job() -> NDArray[np.float32]:
            return self._hashed(prepare_rgbd(rgb, depth, loc), self.rgbd_dim)

        return self._pool.submit(job)

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


class Hang(Exception):
    """A request did not answer within ``HANG_S``."""


@dataclass
class Tally:
    """Requests the fuzzer generated (snapshots and repairs not counted), for the report."""

    requests: Counter[str] = field(default_factory=Counter)
    statuses: Counter[int] = field(default_factory=Counter)
    finished: set[str] = field(default_factory=set)
    features: Counter[str] = field(default_factory=Counter)
    started: float = field(default_factory=time.perf_counter)

    @property
    def total(self) -> int:
        return sum(self.requests.values())


TALLY = Tally()


@dataclass
class FuzzService:
    """The seeded service, its callers, and the request/snapshot/repair helpers."""

    client: TestClient
    settings: Settings
    features: CheapFeatures
    robot_key: str = ""
    tokens: dict[str, str] = field(default_factory=dict)

    @property
    def state(self) -> ServiceState:
        state: ServiceState = self.client.app.state.oscl  # type: ignore[attr-defined]
        return state

    # ------------------------------------------------------------ callers
    def headers(self, role: str | None) -> dict[str, str]:
        if role is None:
            return {}
        if role == "robot":
            return {"X-API-Key": self.robot_key}
        return {"Authorization": f"Bearer {self.tokens[role]}"}

    def throwaway_token(self) -> dict[str, str]:
        """A fresh supervisor token, for ``DELETE /auth/token`` to sign out."""
        token, _, _ = self.state.auth.login(SUPERVISOR, PASSWORD, "bearer")
        return {"Authorization": f"Bearer {token}"}

    def repair(self) -> None:
        """Give our accounts, key and tokens back if a successful request took them."""
        auth, accounts = self.state.auth, self.state.accounts
        for name in (SUPERVISOR, ADMIN):
            user = accounts.user_by_name(name)
            assert user is not None
            if user["disabled"]:
                accounts.set_user_disabled(int(user["id"]), False)
            try:
                auth.user(self.tokens[name_role(name)], "bearer")
            except AuthError:
                self.tokens[name_role(name)] = auth.login(name, PASSWORD, "bearer")[0]
        try:
            auth.robot(self.robot_key)
        except AuthError:
            self.robot_key = auth.add_key(ROBOT)[1]

    # ------------------------------------------------------------ requests
    def send(self, kwargs: dict[str, Any]) -> httpx.Response:
        """Send schemathesis' transport kwargs through the TestClient, as ``requests`` would."""
        kwargs = {k: v for k, v in kwargs.items() if k in _REQUEST_ARGS}
        prepared = requests.Request(**kwargs).prepare()
        headers = {
            k: v
            for k, v in prepared.headers.items()
            if k.lower() not in ("content-length", "transfer-encoding")
        }
        body = prepared.body
        assert prepared.method is not None
        assert prepared.url is not None
        with watchdog(f"{prepared.method} {prepared.url}"):
            response: httpx.Response = self.client.request(
                prepared.method, prepared.url, headers=headers, content=body or b""
            )
        return response

    # ------------------------------------------------------------ state
    def snapshot(self) -> dict[str, Any]:
        r = self.client.get("/api/v1/stats", headers=self.headers("admin"))
        assert r.status_code == 200, r.text
        stats = r.json()
        for volatile in ("writer_backlog", "websocket_clients"):
            stats.pop(volatile)
        with self.state.repo.engine.connect() as conn:
            tables = {name: conn.execute(text(sql)).all() for name, sql in _DIGEST.items()}
        return {"stats": stats, "tables": tables}


_REQUEST_ARGS = {"method", "url", "headers", "params", "cookies", "json", "data", "files", "auth"}


def name_role(name: str) -> str:
    return {SUPERVISOR: "supervisor", ADMIN: "admin"}[name]


class watchdog:
    """Fail a request that does not answer within ``seconds``; end the run at twice that.

    The alarm (main thread, POSIX) raises :class:`Hang` in the waiting test, which ends
    an ``async`` route at once; a sync route runs in a worker thread that the TestClient
    waits for even then, so a route stuck for good ends the process instead, with every
    thread's stack on stderr (``faulthandler``), rather than hanging the run silently.
    """

    def __init__(self, what: str, seconds: float = HANG_S) -> None:
        self.what, self.seconds = what, seconds
        self.armed = hasattr(signal, "SIGALRM") and threading.current_thread() is (
            threading.main_thread()
        )

    def _fire(self, signum: int, frame: Any) -> None:
        faulthandler.dump_traceback(file=sys.stderr, all_threads=True)
        raise Hang(f"no answer after {self.seconds:.0f} s: {self.what}")

    def __enter__(self) -> None:
        faulthandler.dump_traceback_later(2 * self.seconds, exit=True)
        if self.armed:
            self.previous = signal.signal(signal.SIGALRM, self._fire)
            signal.setitimer(signal.ITIMER_REAL, self.seconds)

    def __exit__(self, *exc: object) -> None:
        if self.armed:
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, self.previous)
        faulthandler.cancel_dump_traceback_later()


@pytest.fixture(scope="session")
def fuzz_service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[FuzzService]:
    """The seeded service every fuzzed case runs against (one per session: seeding is cheap,
    and the state the fuzzer builds up, objects and streams and answers, is part of the test).
    """
    with pytest.MonkeyPatch.context() as mp:
        # (Not the test suite's own OSCL_REQUIRE_*: this lasts the whole session.)
        settings_vars = [
            n for n in os.environ if n.startswith("OSCL_") and not n.startswith("OSCL_REQUIRE_")
        ]
        for name in settings_vars:
            mp.delenv(name)
        # The production Argon2 parameters cost ~0.3 s a hash; sign-ins are fuzzed too.
        mp.setattr(security, "_hasher", PasswordHasher(time_cost=1, memory_cost=64, parallelism=1))
        settings = Settings(data_dir=Path(tmp_path_factory.mktemp("fuzz")), **SERVICE_SETTINGS)
        with TestClient(create_app(settings)) as client:
            state: ServiceState = client.app.state.oscl  # type: ignore[attr-defined]
            features = CheapFeatures(settings, state.features.dims)
            state.features = features  # type: ignore[assignment]
            svc = FuzzService(client, settings, features)
            seed(svc)
            try:
                yield svc
            finally:
                features.close()


def seed(svc: FuzzService) -> None:
    auth = svc.state.auth
    svc.robot_key = auth.add_key(ROBOT)[1]
    for name, role in ((SUPERVISOR, "supervisor"), (ADMIN, "admin")):
        auth.add_user(name, role, PASSWORD)
        r = svc.client.post("/api/v1/auth/token", data={"username": name, "password": PASSWORD})
        assert r.status_code == 200, r.text
        svc.tokens[role] = r.json()["access_token"]
    for i in range(N_OBJECTS):
        r = svc.client.post(
            "/api/v1/objects",
            json={"features": _vector(i), "source_ref": f"seed-{i}", "ground_truth": f"c{i % 5}"},
            headers=svc.headers("robot"),
        )
        assert r.status_code == 201, r.text
    pending = svc.client.get("/api/v1/queries", headers=svc.headers("supervisor")).json()["data"]
    assert len(pending) >= 3, pending
    r = svc.client.post(
        f"/api/v1/queries/{pending[0]['id']}/answer",
        json={"label": "mug"},
        headers=svc.headers("supervisor"),
    )
    assert r.status_code == 200, r.text


def pytest_terminal_summary(terminalreporter: Any) -> None:
    if not TALLY.requests:
        return
    seconds = time.perf_counter() - TALLY.started
    statuses = ", ".join(f"{k}: {v}" for k, v in sorted(TALLY.statuses.items()))
    terminalreporter.write_line(
        f"fuzz: {TALLY.total} generated requests over {len(TALLY.requests)} operation runs "
        f"in {seconds:.0f} s (statuses {statuses})"
    )
    if terminalreporter.config.get_verbosity() > 0:
        for run, n in sorted(TALLY.requests.items()):
            terminalreporter.write_line(f"  {n:5d}  {run}")
        for path, n in sorted(TALLY.features.items()):
            terminalreporter.write_line(f"  {n:5d}  payloads reached feature extraction: {path}")

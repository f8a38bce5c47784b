"""Fixtures of the in-process service tests: a real SQLite file, the lifespan run by TestClient.

``app_client`` builds ``create_app(settings)`` and enters ``TestClient`` as a context
manager, so start-up runs as in production (migrations, graph load, writer thread).
``make_service`` does the same for tests that need other settings. Accounts and keys
are created through ``app.state.oscl.auth``; supervisors sign in through
``POST /api/v1/auth/token`` like any client.

Passwords are hashed with a deliberately cheap Argon2 configuration here: the
production parameters cost ~0.3 s per hash, which would dominate the suite.
"""

from __future__ import annotations

import base64
import io
import os
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from argon2 import PasswordHasher
from fastapi.testclient import TestClient
from numpy.typing import NDArray
from PIL import Image

from app import security
from app.api.deps import ServiceState
from app.db.engine import make_engine, migrate
from app.db.repository import Repository
from app.main import create_app
from app.services.writer import Writer
from app.settings import Settings

PASSWORD = "fixture password 1"  # the policy: 12 characters or more
DIM = 4

# Well separated cluster means (L1 distance ≥ 40 between any two). Exact
# duplicates of a mean never mark each other (Eq. 8 is a strict inequality), so
# with a small ω a cluster's second arrival becomes its center and pulls the first in.
MEANS: dict[str, NDArray[np.float64]] = {
    "A": np.zeros(DIM),
    "B": np.full(DIM, 10.0),
    "C": np.full(DIM, -10.0),
    "D": np.array([10.0, -10.0, 10.0, -10.0]),
    "E": np.array([-10.0, 10.0, -10.0, 10.0]),
}


def vec(name: str) -> list[float]:
    """The feature vector of cluster ``name`` as a JSON-ready list."""
    return [float(x) for x in MEANS[name]]


def png(array: NDArray[Any]) -> bytes:
    """A PNG of ``array``: (h, w, 3) uint8 → 8-bit RGB, (h, w) uint16 → 16-bit grey ('I;16')."""
    buf = io.BytesIO()
    Image.fromarray(array).save(buf, format="PNG")
    return buf.getvalue()


def b64(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def rgbd_crop(seed: int = 0, size: tuple[int, int] = (40, 40)) -> tuple[bytes, bytes]:
    """A random RGB-D crop as PNG files (8-bit RGB, 16-bit depth in millimetres)."""
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, (*size, 3), dtype=np.uint8)
    depth = rng.integers(600, 1400, size).astype(np.uint16)
    return png(rgb), png(depth)


def make_settings(data_dir: Path, **overrides: Any) -> Settings:
    """Test settings: a real SQLite file under ``data_dir``, quiet logs, no dev mode, ω = 2,
    streams of the paper's method (whose queries these tests script; the default learner
    has its own tests, ``learner="active"``)."""
    base: dict[str, Any] = {
        "learner": "exemplar",
        "data_dir": data_dir,
        "log_format": "text",
        "log_level": "WARNING",
        "dev": False,
        "omega": 2,
        "sqlite_synchronous": "NORMAL",  # a real file, without an fsync per commit
    }
    base.update(overrides)
    return Settings(**base)


def _isolate(mp: pytest.MonkeyPatch, *, env: bool = True, hashing: bool = True) -> None:
    if env:  # no OSCL_* variable of the developer's shell leaks into Settings
        for name in [n for n in os.environ if n.startswith("OSCL_")]:
            mp.delenv(name)
    if hashing:
        mp.setattr(security, "_hasher", PasswordHasher(time_cost=1, memory_cost=64, parallelism=1))


@pytest.fixture
def clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    _isolate(monkeypatch, hashing=False)


@pytest.fixture
def fast_passwords(monkeypatch: pytest.MonkeyPatch) -> None:
    _isolate(monkeypatch, env=False)


@contextmanager
def writer_opener(
    settings: Settings, repository: type[Repository] = Repository
) -> Iterator[Callable[..., tuple[Writer, Any]]]:
    """``open_(db_path, publish=None, start=True, **settings_overrides)`` → (writer, store).

    Each call migrates a SQLite file (or the database at a URL given as a string), wraps
    it in ``repository`` and loads a :class:`Writer` on it (started unless
    ``start=False``); every writer is stopped and every engine disposed on exit.
    """
    engines: list[Any] = []
    writers: list[Writer] = []

    def open_(
        path: Path | str,
        publish: Callable[[list[dict[str, Any]]], None] | None = None,
        start: bool = True,
        **overrides: Any,
    ) -> tuple[Writer, Any]:
        engine = (
            make_engine(path)
            if isinstance(path, str)
            else make_engine(f"sqlite:///{path}", sqlite_synchronous="NORMAL")
        )
        migrate(engine)
        engines.append(engine)
        repo = repository(engine)
        w = Writer(repo, settings.model_copy(update=overrides) if overrides else settings, publish)
        w.load()
        if start:
            w.start()
            writers.append(w)
        return w, repo

    try:
        yield open_
    finally:
        for w in writers:
            w.stop()
        for e in engines:
            e.dispose()


@contextmanager
def running_service(data_dir: Path, **overrides: Any) -> Iterator[Service]:
    """A started app outside a function-scoped fixture (for module-scoped ones)."""
    with pytest.MonkeyPatch.context() as mp:
        _isolate(mp)
        settings = make_settings(data_dir, **overrides)
        with TestClient(create_app(settings)) as client:
            yield Service(client, settings)


@dataclass
class Service:
    """A running app (lifespan entered) with helpers to create callers and post objects."""

    client: TestClient
    settings: Settings
    _users: int = field(default=0)

    @property
    def state(self) -> ServiceState:
        state: ServiceState = self.client.app.state.oscl  # type: ignore[attr-defined]
        return state

    # ------------------------------------------------------------ callers
    def robot(self, name: str = "robot") -> dict[str, str]:
        _, key = self.state.auth.add_key(name)
        return {"X-API-Key": key}

    def add_user(self, name: str, role: str = "supervisor", password: str = PASSWORD) -> int:
        return self.state.auth.add_user(name, role, password)

    def login(self, name: str, password: str = PASSWORD) -> dict[str, str]:
        r = self.client.post("/api/v1/auth/token", data={"username": name, "password": password})
        assert r.status_code == 200, r.text
        return {"Authorization": f"Bearer {r.json()['access_token']}"}

    def user(self, name: str, role: str = "supervisor") -> dict[str, str]:
        """Create an account and return the headers of a freshly signed-in bearer token."""
        self.add_user(name, role)
        return self.login(name)

    # ------------------------------------------------------------ objects
    def post(self, headers: dict[str, str], features: list[float], **extra: Any) -> dict[str, Any]:
        r = self.client.post(
            "/api/v1/objects", json={"features": features, **extra}, headers=headers
        )
        assert r.status_code == 201, r.text
        out: dict[str, Any] = r.json()
        return out

    def post_many(self, headers: dict[str, str], names: str, **extra: Any) -> list[dict[str, Any]]:
        """One POST per letter of ``names`` (cluster names of :data:`MEANS`)."""
        return [self.post(headers, vec(n), **extra) for n in names]

    def get(self, headers: dict[str, str], path: str, **params: Any) -> Any:
        r = self.client.get(path, headers=headers, params=params)
        assert r.status_code == 200, r.text
        return r.json()

    def stats(self, headers: dict[str, str]) -> dict[str, Any]:
        out: dict[str, Any] = self.get(headers, "/api/v1/stats")
        for volatile in ("writer_backlog", "websocket_clients"):
            out.pop(volatile)
        return out

    def obj(self, headers: dict[str, str], object_id: int) -> dict[str, Any]:
        out: dict[str, Any] = self.get(headers, f"/api/v1/objects/{object_id}")
        return out

    def queries(self, headers: dict[str, str], **params: Any) -> list[dict[str, Any]]:
        out: list[dict[str, Any]] = self.get(headers, "/api/v1/queries", **params)["data"]
        return out

    def answer(
        self, headers: dict[str, str], query_id: int, label: str, status: int = 200
    ) -> dict[str, Any]:
        r = self.client.post(
            f"/api/v1/queries/{query_id}/answer", json={"label": label}, headers=headers
        )
        assert r.status_code == status, r.text
        out: dict[str, Any] = r.json()
        return out


ServiceFactory = Callable[..., Service]


@pytest.fixture
def make_service(tmp_path: Path, clean_env: None, fast_passwords: None) -> Iterator[ServiceFactory]:
    """``make_service(**settings_overrides)``: a started app on its own SQLite file."""
    with ExitStack() as stack:
        count = 0

        def make(**overrides: Any) -> Service:
            nonlocal count
            count += 1
            settings = make_settings(tmp_path / f"service{count}", **overrides)
            client = stack.enter_context(TestClient(create_app(settings)))
            return Service(client, settings)

        yield make


@pytest.fixture
def settings(tmp_path: Path, clean_env: None) -> Settings:
    return make_settings(tmp_path / "data")


@pytest.fixture
def app_client(settings: Settings, fast_passwords: None) -> Iterator[TestClient]:
    with TestClient(create_app(settings)) as client:
        yield client


@pytest.fixture
def svc(app_client: TestClient, settings: Settings) -> Service:
    return Service(app_client, settings)


@pytest.fixture
def robot(svc: Service) -> dict[str, str]:
    return svc.robot()


@pytest.fixture
def sup(svc: Service) -> dict[str, str]:
    return svc.user("sup1")


@pytest.fixture
def sup2(svc: Service) -> dict[str, str]:
    return svc.user("sup2")


@pytest.fixture
def admin(svc: Service) -> dict[str, str]:
    return svc.user("root", role="admin")

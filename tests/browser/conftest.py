"""Browser tests: Playwright driving the Debian Chromium against a real ``oscl serve``.

One server per session (``python -m app.cli serve`` on a free loopback port, a
fresh data folder, ``OSCL_OMEGA=3`` so that clusters form after a few objects),
with accounts made by the command line: supervisors ``alice`` and ``bob``, the
admin ``root``, and a robot key. Each test streams its own objects into its own
``stream``, so that tests do not share a queue. The RGB-D crop and the point
cloud (whose HMP features take seconds on first use) are posted in a background
thread as soon as the server is up.

Every page a test opens is watched: a console error or an uncaught exception
fails the test. Screenshots go to ``test-artifacts/screenshots/``.
"""

from __future__ import annotations

import base64
import io
import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from PIL import Image

from tests.support.live import free_port, run_oscl

REPO = Path(__file__).resolve().parents[2]
SCREENSHOTS = REPO / "test-artifacts" / "screenshots"
CHROMIUM = Path(os.environ.get("OSCL_CHROMIUM", "/usr/bin/chromium"))
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
PASSWORD = "correct horse battery"
DESKTOP = {"width": 1280, "height": 800}
TABLET = {"width": 820, "height": 1180}
START_TIMEOUT_S = 180.0  # imports alone took 52 s at a load of 12 on 2 cores
DIM = 16


# ------------------------------------------------------------------ the data
BLOCKS = {"kettle": 3}  # a class that takes the last block whatever its position


def clustered(n_per: int, classes: list[str], seed: int) -> list[dict[str, Any]]:
    """Feature objects in well separated groups (one hot block per class), interleaved."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n_per * len(classes)):
        k = i % len(classes)
        block = BLOCKS.get(classes[k], k) % (DIM // 4)
        x = np.full(DIM, 0.3)
        x[4 * block : 4 * block + 4] = 5.0
        x = np.abs(x + rng.normal(0, 0.1, DIM))
        out.append({"features": x.round(4).tolist(), "ground_truth": classes[k]})
    return out


def _png(arr: np.ndarray) -> str:
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode()


def rgbd_object() -> dict[str, Any]:
    """A 48 × 48 crop: a red disc in front (700 mm) of a grey wall (1500 mm)."""
    yy, xx = np.mgrid[:48, :48]
    disc = (yy - 24) ** 2 + (xx - 24) ** 2 < 15**2
    rgb = np.where(disc[..., None], [200, 40, 30], [120, 120, 120]).astype(np.uint8)
    depth = np.where(disc, 700, 1500).astype(np.uint16)
    depth[:3, :3] = 0  # a hole: no reading
    return {"rgb": _png(rgb), "depth": _png(depth), "ground_truth": "ball"}


def points_object() -> dict[str, Any]:
    """A box-shaped LiDAR return, 4 m × 1.8 m × 1.5 m, 12 m ahead of the sensor."""
    rng = np.random.default_rng(7)
    p = rng.uniform([10.0, -0.9, -1.7], [14.0, 0.9, -0.2], size=(600, 3))
    return {"points": p.round(3).tolist(), "ground_truth": "car"}


# ---------------------------------------------------------------- the server
@dataclass
class Server:
    url: str
    key: str
    proc: subprocess.Popen[bytes]
    data_dir: Path
    media: dict[str, Any] = field(default_factory=dict)
    media_done: threading.Event = field(default_factory=threading.Event)

    def robot(self) -> httpx.Client:
        return httpx.Client(base_url=self.url, headers={"X-API-Key": self.key}, timeout=120)

    def user(self, name: str) -> httpx.Client:
        """An API client signed in as ``name`` with a bearer token."""
        r = httpx.post(
            f"{self.url}/api/v1/auth/token",
            data={"username": name, "password": PASSWORD},
            timeout=30,
        )
        r.raise_for_status()
        token = r.json()["access_token"]
        return httpx.Client(
            base_url=self.url, headers={"Authorization": f"Bearer {token}"}, timeout=30
        )

    def post(self, stream: str, objects: list[dict[str, Any]]) -> list[dict[str, Any]]:
        with self.robot() as c:
            r = c.post(
                "/api/v1/objects/batch",
                json={"objects": [{**o, "stream": stream} for o in objects]},
            )
            r.raise_for_status()
            data: list[dict[str, Any]] = r.json()["data"]
            return data


def _cli(data_dir: Path, env: dict[str, str], *args: str, stdin: str | None = None) -> str:
    done = run_oscl(data_dir, env, *args, stdin=stdin)
    if done.returncode != 0:
        raise RuntimeError(f"oscl {' '.join(args)} failed: {done.stderr.strip()}")
    return done.stdout


def start_server(
    data_dir: Path, settings: dict[str, str], users: tuple[tuple[str, str], ...]
) -> Server:
    """Accounts and a robot key by the command line, then ``oscl serve`` until /healthz."""
    base = {k: v for k, v in os.environ.items() if not k.startswith("OSCL_")}
    env = {
        **base,
        "OSCL_LOG_FORMAT": "text",
        "OSCL_LOG_LEVEL": "WARNING",
        "OSCL_FEATURE_WORKERS": "1",
        "OSCL_LEARNER": "exemplar",  # the labelling flows below script the paper's queries
        **settings,
    }
    for name, role in users:
        _cli(
            data_dir, env, "users", "add", name, "--role", role, "--password-stdin", stdin=PASSWORD
        )
    key = _cli(data_dir, env, "keys", "add", "robot").strip().splitlines()[-1].strip()
    port = free_port()
    log = (data_dir / "server.log").open("wb")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "app.cli",
            "serve",
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
            "--data-dir",
            str(data_dir),
        ],
        cwd=REPO,
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    log.close()  # the child has its own descriptor
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + START_TIMEOUT_S
    while True:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited: {(data_dir / 'server.log').read_text()[-2000:]}")
        try:
            if httpx.get(f"{url}/healthz", timeout=2).status_code == 200:
                break
        except httpx.HTTPError:
            pass
        if time.monotonic() > deadline:
            proc.kill()
            proc.wait()
            raise RuntimeError("server did not answer /healthz in time")
        time.sleep(0.2)
    return Server(url, key, proc, data_dir)


def stop_server(srv: Server) -> None:
    srv.proc.terminate()
    try:
        srv.proc.wait(30)
    except subprocess.TimeoutExpired:
        srv.proc.kill()
        srv.proc.wait()


@pytest.fixture(scope="session")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    users = (("alice", "supervisor"), ("bob", "supervisor"), ("root", "admin"))
    srv = start_server(tmp_path_factory.mktemp("oscl-browser"), {"OSCL_OMEGA": "3"}, users)

    def post_media() -> None:
        # Features of crops are computed by a worker process; the first one is slow.
        try:
            srv.media["rgbd"] = srv.post("rgbd", [rgbd_object()])[0]
            srv.media["points"] = srv.post("lidar", [points_object()])[0]
        except Exception as exc:  # reported by the test that needs them
            srv.media["error"] = repr(exc)
        finally:
            srv.media_done.set()

    threading.Thread(target=post_media, daemon=True).start()
    try:
        yield srv
    finally:
        srv.media_done.wait(120)
        stop_server(srv)


@pytest.fixture(scope="module")
def eager_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """A server whose clusters dissolve at once: ω = 2 from the second object on (τ large)."""
    srv = start_server(
        tmp_path_factory.mktemp("oscl-eager"),
        {"OSCL_OMEGA": "2", "OSCL_TAU": "10"},
        (("alice", "supervisor"),),
    )
    srv.media_done.set()
    try:
        yield srv
    finally:
        stop_server(srv)


# --------------------------------------------------------------- the browser
@pytest.fixture(scope="session")
def browser() -> Iterator[Any]:
    if not CHROMIUM.exists():
        pytest.skip(f"no Chromium at {CHROMIUM} (apt-get install chromium)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()


@dataclass
class Watched:
    """A page and what went wrong in it (console errors, uncaught exceptions, dialogs)."""

    page: Any
    errors: list[str] = field(default_factory=list)
    dialogs: list[str] = field(default_factory=list)


def _console_error(m: Any) -> list[str]:
    """A console error, but for the 409 of a refused lease: Chromium logs every failed
    request, and a lease taken by another supervisor is an outcome the page handles."""
    if m.type != "error":
        return []
    url = (m.location or {}).get("url", "")
    if "status of 409" in m.text and url.endswith("/lease"):
        return []
    return [f"console: {m.text} ({url})"]


@pytest.fixture
def open_page(browser: Any, request: pytest.FixtureRequest) -> Iterator[Callable[..., Watched]]:
    """``open_page(user=None, viewport=DESKTOP, on=server)`` → a :class:`Watched` page.

    Signed in as ``user`` if given; ``on`` is the server (the session's by default).
    """
    contexts: list[Any] = []
    watched: list[Watched] = []

    def make(
        user: str | None = None,
        viewport: dict[str, int] | None = None,
        on: Server | None = None,
    ) -> Watched:
        srv = on or request.getfixturevalue("server")
        ctx = browser.new_context(viewport=viewport or DESKTOP, base_url=srv.url)
        ctx.set_default_timeout(15_000)
        contexts.append(ctx)
        page = ctx.new_page()
        w = Watched(page)
        page.on("console", lambda m: w.errors.extend(_console_error(m)))
        page.on("pageerror", lambda e: w.errors.append(f"pageerror: {e}"))

        def on_dialog(d: Any) -> None:
            w.dialogs.append(d.message)
            d.dismiss()

        page.on("dialog", on_dialog)
        watched.append(w)
        if user is not None:
            login(page, user)
        return w

    yield make
    problems = [(w.errors, w.dialogs) for w in watched if w.errors or w.dialogs]
    for ctx in contexts:
        ctx.close()
    assert not problems, f"console errors or dialogs in the pages: {problems}"


def login(page: Any, user: str, next_path: str = "/") -> None:
    page.goto(f"/login?next={next_path}")
    page.get_by_label("User name").fill(user)
    page.get_by_label("Password").fill(PASSWORD)
    page.get_by_role("button", name="Sign in").click()
    page.wait_for_url(f"**{next_path}")


def shot(page: Any, name: str, full_page: bool = False) -> None:
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SCREENSHOTS / f"{name}.png"), full_page=full_page)


@pytest.fixture(scope="session", autouse=True)
def _fresh_screenshots() -> None:
    if SCREENSHOTS.exists():
        shutil.rmtree(SCREENSHOTS)
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)

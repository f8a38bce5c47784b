"""What the benchmarks of a running service share: the server, credentials, data, HTTP.

``service.py`` and ``load.py`` import it (both run as scripts from this folder).
:func:`start_server` runs ``oscl serve`` on a free loopback port with a fresh data
directory, robot key and supervisor accounts made with the CLI; :func:`object_doc`
and :func:`encode` turn synthetic clustered vectors into request bodies;
:func:`post_objects` posts them with a few retries on 503; the CPU and memory
readers look at ``/proc`` (Linux).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.parse
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from numpy.typing import NDArray

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from oscl_core.evaluation.metrics import timing_summary  # noqa: E402
from oscl_core.evaluation.synthetic import make_stream  # noqa: E402

__all__ = [
    "API",
    "DECIMALS",
    "RETRY_503",
    "ROOT",
    "WARM_UP_OBJECTS",
    "BenchError",
    "Counts",
    "Server",
    "bearer_token",
    "cpu_meter",
    "cpu_seconds",
    "encode",
    "feature_stream",
    "latency_stats",
    "object_doc",
    "post_objects",
    "process_tree",
    "refusal",
    "rss_bytes",
    "start_server",
    "stop_task",
    "wait_healthy",
    "warm_up",
    "ws_url",
]

API = "/api/v1"
# Decimals kept in the JSON of a synthetic vector: entries of a unit vector of
# 2,000 dims are ~0.02, so 7 decimals keep 5 significant digits and a body half
# the size of float32's shortest round-trip text.
DECIMALS = 7
RETRY_503 = (0.1, 0.2, 0.5, 1.0, 2.0)
WARM_UP_OBJECTS = 16


class BenchError(Exception):
    """A failure that ends the benchmark with a one-line message."""


@contextlib.contextmanager
def fresh_database(admin: str, prefix: str) -> Iterator[tuple[str, str]]:
    """A new database ``<prefix>_<random>`` on ``admin``'s PostgreSQL server, dropped after:
    (the server's SQLAlchemy URL for it, a psycopg DSN)."""
    try:
        import psycopg
    except ImportError as exc:
        raise BenchError(f"PostgreSQL needs psycopg: {exc}") from None
    name = f"{prefix}_{secrets.token_hex(4)}"
    parts = urllib.parse.urlsplit(admin)
    dsn = urllib.parse.urlunsplit(parts._replace(path=f"/{name}"))
    url = urllib.parse.urlunsplit(parts._replace(scheme="postgresql+psycopg", path=f"/{name}"))
    try:
        with psycopg.connect(admin, autocommit=True, connect_timeout=5) as conn:
            conn.execute(f'CREATE DATABASE "{name}"')
    except psycopg.Error as exc:
        raise BenchError(f"PostgreSQL at {admin}: {' '.join(str(exc).split())}") from None
    try:
        yield url, dsn
    finally:
        with psycopg.connect(admin, autocommit=True, connect_timeout=5) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


# --------------------------------------------------------------------------- statistics


def latency_stats(seconds: Sequence[float] | NDArray[np.float64]) -> dict[str, float]:
    """``n``, mean / p50 / p99 / max in milliseconds (numpy's linear percentiles).

    >>> s = latency_stats([0.001 * k for k in range(1, 101)])
    >>> s["n"], round(s["p50_ms"], 2), round(s["p99_ms"], 2), s["max_ms"]
    (100.0, 50.5, 99.01, 100.0)
    """
    t = np.asarray(seconds, dtype=np.float64)
    out = {k: v for k, v in timing_summary(t).items() if k != "total_s"}
    return {"n": float(t.size), **out}


# --------------------------------------------------------------------------- /proc


def process_tree(pid: int) -> list[int]:
    """``pid`` and its live descendants (Linux ``/proc``); [] once ``pid`` is gone."""
    if not Path(f"/proc/{pid}").exists():
        return []
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            # Field 4 of proc(5) stat is the parent; the name before it may hold spaces.
            ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        children.setdefault(ppid, []).append(int(entry.name))
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        todo.extend(children.get(p, []))
    return out


def rss_bytes(pid: int) -> int | None:
    """Resident memory (``VmRSS``) of one process, or None if it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def cpu_seconds(pid: int | None = None) -> float | None:
    """CPU seconds (user + system, all threads) of this process or of ``pid`` (Linux /proc)."""
    if pid is None:
        t = os.times()
        return t.user + t.system
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    # utime and stime are fields 14 and 15 of proc(5); [0] here is field 3.
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@contextlib.contextmanager
def cpu_meter(server_pid: int | None, into: dict[str, Any]) -> Iterator[None]:
    """Record the client's and (when started here) the server's CPU seconds of a block."""
    c0, s0 = cpu_seconds(), cpu_seconds(server_pid) if server_pid else None
    t0 = time.perf_counter()
    yield
    wall = time.perf_counter() - t0
    c1, s1 = cpu_seconds(), cpu_seconds(server_pid) if server_pid else None
    into["client_cpu_s"] = (c1 or 0.0) - (c0 or 0.0)
    into["server_cpu_s"] = None if s0 is None or s1 is None else s1 - s0
    into["scenario_wall_s"] = wall


# --------------------------------------------------------------------------- payloads


def feature_stream(
    n: int, d: int, *, classes: int, seed: int
) -> tuple[NDArray[np.float32], NDArray[np.int64]]:
    """``n`` L2-normalised float32 vectors of ``classes`` seeded Gaussian classes.

    The generator of ``benchmarks/insertion.py`` (a rank-5 covariance plus noise
    around random means), so the server sees the same kind of stream.
    """
    X, y = make_stream(n, d, n_classes=classes, seed=seed, dtype=np.float32)
    return X, y


def object_doc(x: NDArray[Any], stream: str, truth: str | None = None) -> dict[str, Any]:
    """The ``ObjectCreate`` JSON of one feature vector.

    >>> object_doc(np.array([0.5, 0.123456789], dtype=np.float32), "s", "c1")
    {'features': [0.5, 0.1234568], 'stream': 's', 'ground_truth': 'c1'}
    """
    doc: dict[str, Any] = {
        "features": np.round(x.astype(np.float64), DECIMALS).tolist(),
        "stream": stream,
    }
    if truth is not None:
        doc["ground_truth"] = truth
    return doc


def encode(doc: Any) -> bytes:
    """Compact JSON bytes (bodies are encoded before any clock starts)."""
    return json.dumps(doc, separators=(",", ":")).encode()


# --------------------------------------------------------------------------- HTTP helpers


def _detail(response: httpx.Response) -> str:
    try:
        return str(response.json().get("detail", response.text))
    except (ValueError, AttributeError):
        return response.text[:300]


def refusal(response: httpx.Response, what: str) -> BenchError:
    """The error to raise for an unexpected status (credentials named as such)."""
    status = response.status_code
    if status in (401, 403):
        return BenchError(
            f"{what}: the server refused the credentials ({status}: {_detail(response)})"
        )
    return BenchError(f"{what}: {status} {_detail(response)}")


@dataclass
class Counts:
    """What the acknowledgements said, summed over a run."""

    objects: int = 0
    centers: int = 0
    queries: int = 0
    retried_503: int = 0

    def add(self, acks: list[dict[str, Any]]) -> None:
        self.objects += len(acks)
        self.centers += sum(a.get("role") == "center" for a in acks)
        self.queries += sum(a.get("query_id") is not None for a in acks)


async def post_objects(
    client: httpx.AsyncClient, body: bytes, n: int, counts: Counts, *, batched: bool
) -> list[dict[str, Any]]:
    """POST one request to ``/objects`` or ``/objects/batch``, retrying 503 a few times."""
    route = f"{API}/objects/batch" if batched else f"{API}/objects"
    for attempt in range(len(RETRY_503) + 1):
        try:
            response = await client.post(
                route, content=body, headers={"Content-Type": "application/json"}
            )
        except httpx.TransportError as exc:
            raise BenchError(f"POST {route}: {type(exc).__name__}: {exc}") from None
        if response.status_code == 503 and attempt < len(RETRY_503):
            counts.retried_503 += 1
            await asyncio.sleep(RETRY_503[attempt])
            continue
        if response.status_code not in (200, 201):
            raise refusal(response, f"POST {route}")
        doc = response.json()
        acks: list[dict[str, Any]] = doc["data"] if batched else [doc]
        if len(acks) != n:
            raise BenchError(f"POST {route}: {len(acks)} acknowledgements for {n} objects")
        counts.add(acks)
        return acks
    raise AssertionError("unreachable")  # pragma: no cover


async def bearer_token(client: httpx.AsyncClient, username: str, password: str) -> str:
    response = await client.post(
        f"{API}/auth/token", data={"username": username, "password": password}
    )
    if response.status_code != 200:
        raise refusal(response, f"POST {API}/auth/token as {username!r}")
    return str(response.json()["access_token"])


def ws_url(url: str) -> str:
    """The WebSocket origin of an HTTP(S) base URL.

    >>> ws_url("http://127.0.0.1:8000"), ws_url("https://h")
    ('ws://127.0.0.1:8000', 'wss://h')
    """
    if url.startswith("https://"):
        return "wss://" + url[len("https://") :]
    return "ws://" + url[len("http://") :]


async def stop_task(task: asyncio.Task[Any]) -> None:
    """Cancel a background task and wait until it has stopped."""
    task.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await task


# --------------------------------------------------------------------------- the server


@dataclass
class Server:
    """Where the server is and how to sign in to it."""

    url: str
    api_key: str | None
    username: str | None
    password: str | None
    started_here: bool = False
    log: Path | None = None
    process: subprocess.Popen[bytes] | None = field(default=None, repr=False)
    data_dir: Path | None = None
    supervisors: tuple[str, ...] = ()

    def robot(self, **kwargs: Any) -> httpx.AsyncClient:
        if not self.api_key:
            raise BenchError("this scenario needs a robot key: --api-key or $OSCL_API_KEY")
        return httpx.AsyncClient(base_url=self.url, headers={"X-API-Key": self.api_key}, **kwargs)


def _oscl() -> list[str]:
    beside = Path(sys.executable).with_name("oscl")
    if beside.exists():
        return [str(beside)]
    on_path = shutil.which("oscl")
    return [on_path] if on_path else [sys.executable, "-m", "app.cli"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _run_oscl(
    argv: list[str], data_dir: Path, env: Mapping[str, str], stdin: bytes | None = None
) -> str:
    cmd = [*_oscl(), *argv, "--data-dir", str(data_dir)]
    done = subprocess.run(
        cmd, input=stdin, capture_output=True, cwd=ROOT, env=dict(env), check=False
    )
    if done.returncode != 0:
        raise BenchError(
            f"`{' '.join(cmd)}` failed ({done.returncode}): "
            f"{done.stderr.decode(errors='replace').strip()[-500:]}"
        )
    return done.stdout.decode()


def _log_tail(path: Path | None, lines: int = 20) -> str:
    """The server log's last lines, indented, on a new line; "" without a log."""
    if path is None or not path.exists():
        return ""
    tail = path.read_text(errors="replace").splitlines()[-lines:]
    return "".join(f"\n    {ln}" for ln in tail)


def wait_healthy(server: Server, timeout_s: float) -> None:
    """Poll ``/healthz`` until it answers 200 (or the server started here exits)."""
    deadline = time.monotonic() + timeout_s
    last = ""
    while time.monotonic() < deadline:
        if server.process is not None and server.process.poll() is not None:
            raise BenchError(
                f"oscl serve exited with {server.process.returncode} before it was healthy:"
                + _log_tail(server.log)
            )
        try:
            if httpx.get(f"{server.url}/healthz", timeout=2.0).status_code == 200:
                return
            last = "not 200"
        except httpx.TransportError as exc:
            last = type(exc).__name__
        time.sleep(0.2)
    raise BenchError(
        f"{server.url}/healthz did not answer 200 within {timeout_s:.0f} s ({last})"
        + _log_tail(server.log)
    )


@contextlib.contextmanager
def start_server(
    *,
    log: Path | None = None,
    startup_timeout: float = 120.0,
    env: Mapping[str, str] | None = None,
    supervisors: Sequence[str] = ("sup",),
    password: str = "bench-password",
) -> Iterator[Server]:
    """``oscl serve`` on a free port with a temporary data directory, stopped on exit.

    A robot key and one supervisor account per name in ``supervisors`` (all with
    ``password``) are made with ``oscl keys add`` / ``oscl users add``. ``env`` is
    added to this process's environment for the CLI and the server (for example
    ``OSCL_DATABASE_URL``); ``log`` keeps the server's output (default: inside the
    temporary directory, removed with it).
    """
    full_env = {**os.environ, **(env or {})}
    with tempfile.TemporaryDirectory(prefix="oscl-bench-") as tmp:
        data = Path(tmp)
        key = _run_oscl(["keys", "add", "bench"], data, full_env).strip().splitlines()[-1]
        for name in supervisors:
            _run_oscl(
                ["users", "add", name, "--role", "supervisor", "--password-stdin"],
                data,
                full_env,
                stdin=password.encode(),
            )
        port = free_port()
        log = log or data / "serve.log"
        cmd = [*_oscl(), "serve", "--host", "127.0.0.1", "--port", str(port), "--data-dir", tmp]
        with log.open("wb") as fh:
            proc = subprocess.Popen(
                cmd, stdout=fh, stderr=subprocess.STDOUT, cwd=ROOT, env=full_env
            )
        server = Server(
            f"http://127.0.0.1:{port}",
            key.strip(),
            supervisors[0] if supervisors else None,
            password,
            True,
            log,
            proc,
            data,
            tuple(supervisors),
        )
        try:
            wait_healthy(server, startup_timeout)
            yield server
        finally:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


async def warm_up(server: Server, d: int, run: str, seed: int) -> None:
    """A few objects first: the server's kernels compile and its caches fill off the clock."""
    X, y = feature_stream(WARM_UP_OBJECTS, d, classes=4, seed=seed + 99)
    counts = Counts()
    async with server.robot(timeout=120.0) as client:
        for x, label in zip(X, y, strict=True):
            body = encode(object_doc(x, f"{run}-warmup", str(label)))
            await post_objects(client, body, 1, counts, batched=False)

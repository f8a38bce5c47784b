"""The running service under load: robots posting, a supervisor answering, a browser listening.

    python benchmarks/service.py                               # starts its own server
    python benchmarks/service.py --scenario throughput --robots 8 --batch 64 --json svc.json
    python benchmarks/service.py --url http://127.0.0.1:8000 --api-key KEY \\
        --username sup --password pw                           # an already running server

Without ``--url`` the benchmark starts ``oscl serve`` on a free loopback port with a
fresh SQLite data directory (a robot key and a supervisor account are created
with ``oscl keys add`` and ``oscl users add``) and stops it at the end.

Scenarios (``--scenario``, default all):

``throughput``
    ``--robots`` concurrent robots (asyncio, one ``httpx.AsyncClient`` and
    connection each) post ``--n`` synthetic clustered float32 vectors of ``--d``
    dims (``--classes`` Gaussian classes, seeded) into one fresh stream as fast
    as the server acknowledges them: first one object per request, then, when
    ``--batch B`` > 1, B per request. Reports acknowledged objects/s and the
    p50 / p99 / max latency of a request and per object (a request's latency
    divided by the objects in it).
``latency``
    Open loop: single posts at ``--rate`` objects/s for ``--duration`` s, every
    send time fixed in advance; a latency runs from the *scheduled* send time to
    the acknowledgement, so a slow server cannot hide its backlog (no
    coordinated omission).
``propagation``
    ``--clusters`` times, in a fresh stream: one vector, then ``--satellites``
    near-duplicates of it, which all become satellites of its cluster; a
    WebSocket client (as the browser) listens on ``/api/v1/events`` while a
    supervisor leases that cluster's query and answers it. Measures the time from
    sending the answer to receiving the ``labels.changed`` event(s) that carry
    every satellite's new label (and the answer's own HTTP round trip).

The client runs on the same machine as a server it starts and shares its cores;
request bodies are encoded before the clock starts. Each scenario also reports
the CPU time the client and (a server started here, without its feature worker
processes) the server spent, as a share of one core over the scenario's wall
time, and the header the machine's CPU count and load average before the run:
other work on the machine moves every figure. ``--json FILE`` writes the same
figures.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import platform
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from numpy.typing import NDArray

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from oscl_core.metrics import timing_summary  # noqa: E402
from oscl_core.synthetic import make_stream  # noqa: E402

SCENARIOS = ("throughput", "latency", "propagation")
API = "/api/v1"
# Decimals kept in the JSON of a synthetic vector: entries of a unit vector of
# 2,000 dims are ~0.02, so 7 decimals keep 5 significant digits and a body half
# the size of float32's shortest round-trip text.
DECIMALS = 7
RETRY_503 = (0.1, 0.2, 0.5, 1.0, 2.0)
_LOAD_AT_START: list[float] = []


class BenchError(Exception):
    """A failure that ends the benchmark with a one-line message."""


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


def _fmt(stats: dict[str, float]) -> str:
    if not stats.get("n"):
        return "—"
    return f"{stats['p50_ms']:.1f} / {stats['p99_ms']:.1f} / {stats['max_ms']:.1f}"


def _cpu_s(pid: int | None = None) -> float | None:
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
    c0, s0 = _cpu_s(), _cpu_s(server_pid) if server_pid else None
    t0 = time.perf_counter()
    yield
    wall = time.perf_counter() - t0
    c1, s1 = _cpu_s(), _cpu_s(server_pid) if server_pid else None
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


def split_requests(
    docs: Sequence[dict[str, Any]], robots: int, batch: int
) -> list[list[tuple[bytes, int]]]:
    """Each robot's requests: robot r takes objects r, r + R, …, grouped ``batch`` at a time.

    Returns, per robot, ``(body, n_objects)`` pairs; ``batch == 1`` gives
    single-object bodies for ``/objects``, otherwise ``{"objects": [...]}``.

    >>> reqs = split_requests([{"i": i} for i in range(7)], robots=2, batch=2)
    >>> [[json.loads(b) for b, _ in r] for r in reqs]  # doctest: +NORMALIZE_WHITESPACE
    [[{'objects': [{'i': 0}, {'i': 2}]}, {'objects': [{'i': 4}, {'i': 6}]}],
     [{'objects': [{'i': 1}, {'i': 3}]}, {'objects': [{'i': 5}]}]]
    """
    out: list[list[tuple[bytes, int]]] = []
    for r in range(robots):
        mine = list(docs[r::robots])
        requests = []
        for start in range(0, len(mine), batch):
            group = mine[start : start + batch]
            body = encode(group[0]) if batch == 1 else encode({"objects": group})
            requests.append((body, len(group)))
        out.append(requests)
    return out


# --------------------------------------------------------------------------- HTTP helpers


def _detail(response: httpx.Response) -> str:
    try:
        return str(response.json().get("detail", response.text))
    except (ValueError, AttributeError):
        return response.text[:300]


def _refuse(response: httpx.Response, what: str) -> BenchError:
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
            raise _refuse(response, f"POST {route}")
        doc = response.json()
        acks: list[dict[str, Any]] = doc["data"] if batched else [doc]
        if len(acks) != n:
            raise BenchError(f"POST {route}: {len(acks)} acknowledgements for {n} objects")
        counts.add(acks)
        return acks
    raise AssertionError("unreachable")  # pragma: no cover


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


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _run_oscl(argv: list[str], data_dir: Path, stdin: bytes | None = None) -> str:
    cmd = [*_oscl(), *argv, "--data-dir", str(data_dir)]
    done = subprocess.run(cmd, input=stdin, capture_output=True, cwd=ROOT, check=False)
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


def _wait_healthy(server: Server, timeout_s: float) -> None:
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
def own_server(args: argparse.Namespace) -> Iterator[Server]:
    """``oscl serve`` on a free port with a temporary data directory, stopped on exit."""
    with tempfile.TemporaryDirectory(prefix="oscl-bench-") as tmp:
        data = Path(tmp)
        key = _run_oscl(["keys", "add", "bench"], data).strip().splitlines()[-1].strip()
        password = "bench-password"
        _run_oscl(
            ["users", "add", "sup", "--role", "supervisor", "--password-stdin"],
            data,
            stdin=password.encode(),
        )
        port = _free_port()
        log = args.server_log or data / "serve.log"
        cmd = [*_oscl(), "serve", "--host", "127.0.0.1", "--port", str(port), "--data-dir", tmp]
        with log.open("wb") as fh:
            proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, cwd=ROOT)
        server = Server(f"http://127.0.0.1:{port}", key, "sup", password, True, log, proc)
        try:
            _wait_healthy(server, args.startup_timeout)
            yield server
        finally:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


@contextlib.contextmanager
def given_server(args: argparse.Namespace) -> Iterator[Server]:
    server = Server(
        args.url.rstrip("/"),
        args.api_key or os.environ.get("OSCL_API_KEY"),
        args.username,
        args.password if args.password is not None else os.environ.get("OSCL_PASSWORD"),
    )
    _wait_healthy(server, 5.0)
    yield server


# --------------------------------------------------------------------------- scenarios


async def _warm_up(server: Server, d: int, run: str, seed: int) -> None:
    """A few objects first: the server's kernels compile and its caches fill off the clock."""
    X, y = feature_stream(16, d, classes=4, seed=seed + 99)
    counts = Counts()
    async with server.robot(timeout=120.0) as client:
        for x, label in zip(X, y, strict=True):
            body = encode(object_doc(x, f"{run}-warmup", str(label)))
            await post_objects(client, body, 1, counts, batched=False)


async def throughput(
    server: Server,
    X: NDArray[np.float32],
    y: NDArray[np.int64],
    *,
    robots: int,
    batch: int,
    stream: str,
) -> dict[str, Any]:
    """Closed loop: every robot posts its share back to back; one fresh stream for all."""
    docs = [object_doc(x, stream, f"class{label}") for x, label in zip(X, y, strict=True)]
    plans = split_requests(docs, robots, batch)
    request_s: list[float] = []
    per_object_s: list[float] = []
    counts = Counts()

    async def robot(plan: list[tuple[bytes, int]]) -> None:
        limits = httpx.Limits(max_connections=1, max_keepalive_connections=1)
        async with server.robot(timeout=120.0, limits=limits) as client:
            for body, n in plan:
                t0 = time.perf_counter()
                await post_objects(client, body, n, counts, batched=batch > 1)
                dt = time.perf_counter() - t0
                request_s.append(dt)
                per_object_s.extend([dt / n] * n)

    t0 = time.perf_counter()
    await asyncio.gather(*(robot(p) for p in plans))
    wall = time.perf_counter() - t0
    return {
        "robots": robots,
        "batch": batch,
        "objects": counts.objects,
        "wall_s": wall,
        "objects_per_s": counts.objects / wall if wall > 0 else 0.0,
        "requests": len(request_s),
        "request": latency_stats(request_s),
        "per_object": latency_stats(per_object_s),
        "centers": counts.centers,
        "queries": counts.queries,
        "retried_503": counts.retried_503,
    }


async def latency(
    server: Server,
    X: NDArray[np.float32],
    y: NDArray[np.int64],
    *,
    rate: float,
    duration: float,
    stream: str,
    connections: int,
) -> dict[str, Any]:
    """Open loop at ``rate``: object i is due at t0 + i / rate, whatever came before it."""
    n = max(1, int(rate * duration))
    bodies = [encode(object_doc(x, stream, f"class{label}")) for x, label in zip(X, y, strict=True)]
    lat = np.full(n, np.nan)
    lag = np.zeros(n)
    errors: Counter[str] = Counter()
    limits = httpx.Limits(max_connections=connections, max_keepalive_connections=connections)
    # No pool timeout: a request waiting for a free connection is part of its latency.
    timeout = httpx.Timeout(120.0, pool=None)
    async with server.robot(timeout=timeout, limits=limits) as client:
        start = time.perf_counter() + 0.2

        async def one(i: int) -> None:
            due = start + i / rate
            await asyncio.sleep(max(0.0, due - time.perf_counter()))
            lag[i] = time.perf_counter() - due
            try:
                response = await client.post(
                    f"{API}/objects",
                    content=bodies[i % len(bodies)],
                    headers={"Content-Type": "application/json"},
                )
            except httpx.TransportError as exc:
                errors[type(exc).__name__] += 1
                return
            if response.status_code in (401, 403):
                raise _refuse(response, "POST /objects")
            if response.status_code != 201:
                errors[str(response.status_code)] += 1
                return
            lat[i] = time.perf_counter() - due

        await asyncio.gather(*(one(i) for i in range(n)))
        wall = time.perf_counter() - start
    ok = lat[~np.isnan(lat)]
    return {
        "rate": rate,
        "duration_s": duration,
        "scheduled": n,
        "acknowledged": int(ok.size),
        "achieved_per_s": ok.size / wall if wall > 0 else 0.0,
        "wall_s": wall,
        "latency": latency_stats(ok),
        "max_send_lag_ms": float(lag.max() * 1e3),
        "errors": dict(errors),
    }


@dataclass
class _Listener:
    """The browser's side: every ``labels.changed`` message, stamped on arrival."""

    events: asyncio.Queue[tuple[float, dict[str, Any]]] = field(default_factory=asyncio.Queue)
    received: int = 0


async def _listen(ws: Any, listener: _Listener) -> None:
    async for raw in ws:
        t = time.perf_counter()
        listener.received += 1
        msg = json.loads(raw)
        if msg.get("type") == "labels.changed":
            listener.events.put_nowait((t, msg))


def _ws_url(url: str) -> str:
    if url.startswith("https://"):
        return "wss://" + url[len("https://") :]
    return "ws://" + url[len("http://") :]


async def _token(client: httpx.AsyncClient, username: str, password: str) -> str:
    response = await client.post(
        f"{API}/auth/token", data={"username": username, "password": password}
    )
    if response.status_code != 200:
        raise _refuse(response, f"POST {API}/auth/token as {username!r}")
    return str(response.json()["access_token"])


async def _lease(sup: httpx.AsyncClient, stream: str, center: int) -> dict[str, Any]:
    """Lease queries of ``stream`` until the one about ``center`` comes up."""
    seen = []
    for _ in range(50):
        response = await sup.post(f"{API}/queries/next", params={"stream": stream})
        if response.status_code == 204:
            break
        if response.status_code != 200:
            raise _refuse(response, f"POST {API}/queries/next")
        query: dict[str, Any] = response.json()
        if query.get("object_id") == center:
            return query
        seen.append(query.get("object_id"))
    raise BenchError(
        f"stream {stream}: no pending query about object {center} (leased queries of {seen})"
    )


async def _stop(task: asyncio.Task[None]) -> None:
    task.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await task


def _near_duplicates(rng: np.random.Generator, d: int, satellites: int) -> NDArray[np.float32]:
    """A unit vector and ``satellites`` noisy copies of it, the exact vector first.

    Each copy is closer to the original than to any other copy (the L1 norm of
    a difference of two independent noises is about √2 times one noise's), so
    no copy ever collects the marked satellites Eq. (8) asks of a new center:
    all of them stay satellites of the first vector.
    """
    base = rng.normal(size=d)
    base /= np.linalg.norm(base)
    noise = rng.normal(scale=1e-2 / np.sqrt(d), size=(satellites, d))
    return np.vstack([base, base + noise]).astype(np.float32)


async def _one_cluster(
    robot: httpx.AsyncClient,
    sup: httpx.AsyncClient,
    listener: _Listener,
    vectors: NDArray[np.float32],
    counts: Counts,
    *,
    stream: str,
    label: str,
    wait_s: float,
) -> dict[str, float]:
    """Build one cluster, answer its query, time the labels' arrival on the WebSocket."""
    acks: list[dict[str, Any]] = []
    docs = [object_doc(v, stream, label) for v in vectors]
    for start in range(0, len(docs), 256):
        group = docs[start : start + 256]
        acks += await post_objects(
            robot, encode({"objects": group}), len(group), counts, batched=True
        )
    # Insertion-time clusters; the largest one is the cluster whose query we answer.
    center, size = Counter(int(a["cluster"]) for a in acks).most_common(1)[0]
    members = {int(a["id"]) for a in acks if int(a["cluster"]) == center}
    query = await _lease(sup, stream, center)
    while not listener.events.empty():  # label changes of the insertions, not of the answer
        listener.events.get_nowait()
    t0 = time.perf_counter()
    response = await sup.post(f"{API}/queries/{query['id']}/answer", json={"label": label})
    t_answer = time.perf_counter()
    if response.status_code != 200:
        raise _refuse(response, f"POST {API}/queries/{query['id']}/answer")
    changed = int(response.json().get("changed", 0))
    got = 0
    t_first = t_last = None
    while got < max(changed, 1):
        try:
            t, msg = await asyncio.wait_for(listener.events.get(), timeout=wait_s)
        except TimeoutError:
            raise BenchError(
                f"stream {stream}: {got} of {changed} label changes arrived on the WebSocket "
                f"within {wait_s:.0f} s of the answer"
            ) from None
        data = msg.get("data") or {}
        changes = data.get("changes") or []
        # Insertions change labels too (cause "insert"): count only the answer's.
        ours = data.get("query_id") == query["id"] or (
            data.get("cause") == "answer" and any(c.get("object_id") in members for c in changes)
        )
        if ours:
            got += len(changes)
            t_first = t if t_first is None else t_first
            t_last = t
    assert t_first is not None
    assert t_last is not None
    return {
        "answer_http": t_answer - t0,
        "first_event": t_first - t0,
        "all_labels": t_last - t0,
        "cluster_size": float(size),
        "changed": float(changed),
        "event_changes": float(got),
    }


async def propagation(
    server: Server, *, clusters: int, satellites: int, d: int, run: str, seed: int, wait_s: float
) -> dict[str, Any]:
    """Answer → ``labels.changed`` latency for clusters of ``satellites`` near-duplicates."""
    if not (server.username and server.password):
        raise BenchError("the propagation scenario needs a supervisor: --username and --password")
    import websockets

    rng = np.random.default_rng(seed + 7)
    series: dict[str, list[float]] = {}
    counts = Counts()
    listener = _Listener()
    async with (
        server.robot(timeout=120.0) as robot,
        httpx.AsyncClient(base_url=server.url, timeout=120.0) as sup,
        contextlib.AsyncExitStack() as stack,
    ):
        token = await _token(sup, server.username, server.password)
        sup.headers["Authorization"] = f"Bearer {token}"
        try:
            ws = await stack.enter_async_context(
                websockets.connect(
                    f"{_ws_url(server.url)}{API}/events",
                    additional_headers={"Authorization": f"Bearer {token}"},
                    max_size=64 * 2**20,
                    open_timeout=10,
                )
            )
        except (OSError, websockets.exceptions.WebSocketException) as exc:
            raise BenchError(f"WebSocket {API}/events: {type(exc).__name__}: {exc}") from None
        # The browser's reader runs throughout, stamping every message as it arrives.
        stack.push_async_callback(_stop, asyncio.create_task(_listen(ws, listener)))
        for k in range(clusters):
            measured = await _one_cluster(
                robot,
                sup,
                listener,
                _near_duplicates(rng, d, satellites),
                counts,
                stream=f"{run}-prop-{k}",
                label=f"label-{k}",
                wait_s=wait_s,
            )
            for key, value in measured.items():
                series.setdefault(key, []).append(value)
    return {
        "clusters": clusters,
        "cluster_size": {"min": min(series["cluster_size"]), "max": max(series["cluster_size"])},
        "changed": {"min": min(series["changed"]), "max": max(series["changed"])},
        "event_changes": {"min": min(series["event_changes"]), "max": max(series["event_changes"])},
        "answer_http": latency_stats(series["answer_http"]),
        "first_event": latency_stats(series["first_event"]),
        "all_labels": latency_stats(series["all_labels"]),
        "ws_messages": listener.received,
    }


# --------------------------------------------------------------------------- main


def _run(args: argparse.Namespace, server: Server) -> dict[str, Any]:
    run = f"bench-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
    results: dict[str, Any] = {}
    wanted = args.scenario or list(SCENARIOS)
    if "throughput" in wanted or "latency" in wanted:
        asyncio.run(_warm_up(server, args.d, run, args.seed))
    pid = server.process.pid if server.process is not None else None
    cpu: dict[str, Any] = {}
    if "throughput" in wanted:
        X, y = feature_stream(args.n, args.d, classes=args.classes, seed=args.seed)
        for b in sorted({1, args.batch}):
            key = "throughput_single" if b == 1 else f"throughput_batch{b}"
            print(f"… {key}: {args.robots} robots, {args.n} objects", file=sys.stderr)
            with cpu_meter(pid, cpu):
                results[key] = asyncio.run(
                    throughput(server, X, y, robots=args.robots, batch=b, stream=f"{run}-{key}")
                )
            results[key] |= cpu
    if "latency" in wanted:
        n = min(max(1, int(args.rate * args.duration)), args.max_unique)
        X, y = feature_stream(n, args.d, classes=args.classes, seed=args.seed + 1)
        print(f"… latency: {args.rate:g}/s for {args.duration:g} s", file=sys.stderr)
        with cpu_meter(pid, cpu):
            results["latency"] = asyncio.run(
                latency(
                    server,
                    X,
                    y,
                    rate=args.rate,
                    duration=args.duration,
                    stream=f"{run}-latency",
                    connections=args.connections,
                )
            )
        results["latency"] |= cpu
    if "propagation" in wanted:
        print(
            f"… propagation: {args.clusters} clusters of {args.satellites} satellites",
            file=sys.stderr,
        )
        with cpu_meter(pid, cpu):
            results["propagation"] = asyncio.run(
                propagation(
                    server,
                    clusters=args.clusters,
                    satellites=args.satellites,
                    d=args.d,
                    run=run,
                    seed=args.seed,
                    wait_s=args.wait,
                )
            )
        results["propagation"] |= cpu
    return results


def _cpu_note(r: dict[str, Any]) -> str:
    wall = r.get("scenario_wall_s") or 0.0
    if not wall:
        return ""
    client = f"client {r['client_cpu_s'] / wall:.0%}"
    server = "" if r.get("server_cpu_s") is None else f", server {r['server_cpu_s'] / wall:.0%}"
    return f"CPU {client}{server} of one core"


def _print(args: argparse.Namespace, server: Server, results: dict[str, Any]) -> None:
    where = "started here, SQLite in a temp dir" if server.started_here else "given"
    load = ", ".join(f"{x:.2f}" for x in _LOAD_AT_START) if _LOAD_AT_START else "n/a"
    print(
        f"oscl service  {server.url} ({where})  CPUs {os.cpu_count()}  d={args.d}  "
        f"seed={args.seed}  load average before the run {load}"
    )
    head = f"  {'scenario':<28} {'objects':>8} {'obj/s':>8}  {'ms p50 / p99 / max':<26} notes"
    print(head)
    for key, r in results.items():
        if key.startswith("throughput"):
            mode = "single posts" if r["batch"] == 1 else f"batches of {r['batch']}"
            print(
                f"  {f'throughput, {mode}':<28} {r['objects']:>8} {r['objects_per_s']:>8.1f}  "
                f"{'request ' + _fmt(r['request']):<26} {r['robots']} robots, "
                f"{r['centers']} centers, {r['retried_503']} retried 503"
            )
            print(
                f"  {'':<28} {'':>8} {'':>8}  {'object  ' + _fmt(r['per_object']):<26} "
                f"{_cpu_note(r)}"
            )
        elif key == "latency":
            errors = ", ".join(f"{k}×{v}" for k, v in r["errors"].items()) or "no errors"
            mode = f"latency, {r['rate']:g}/s open loop"
            print(
                f"  {mode:<28} {r['acknowledged']:>8} "
                f"{r['achieved_per_s']:>8.1f}  {'ack     ' + _fmt(r['latency']):<26} "
                f"{r['duration_s']:g} s, {errors}, max send lag {r['max_send_lag_ms']:.1f} ms"
            )
            print(f"  {'':<28} {'':>8} {'':>8}  {'':<26} {_cpu_note(r)}")
        elif key == "propagation":
            size = r["cluster_size"]
            changed = r["changed"]
            print(
                f"  {'propagation (answer → ws)':<28} {r['clusters']:>8} {'':>8}  "
                f"{'labels  ' + _fmt(r['all_labels']):<26} clusters of {size['min']:.0f}–"
                f"{size['max']:.0f}, {changed['min']:.0f}–{changed['max']:.0f} labels changed"
            )
            print(f"  {'':<28} {'':>8} {'':>8}  {'first   ' + _fmt(r['first_event']):<26}")
            print(
                f"  {'':<28} {'':>8} {'':>8}  {'answer  ' + _fmt(r['answer_http']):<26} "
                f"{_cpu_note(r)}"
            )


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--scenario", action="append", choices=SCENARIOS, help="run only this one (repeatable)"
    )
    g = p.add_argument_group("server (default: start one here)")
    g.add_argument("--url", help="an already running server, e.g. http://127.0.0.1:8000")
    g.add_argument("--api-key", help="robot key for --url (default: $OSCL_API_KEY)")
    g.add_argument("--username", help="supervisor for --url (propagation)")
    g.add_argument("--password", help="the supervisor's password (default: $OSCL_PASSWORD)")
    g.add_argument("--startup-timeout", type=float, default=120.0, help="seconds (default 120)")
    g.add_argument(
        "--server-log", type=Path, help="keep the output of the server started here in this file"
    )
    g = p.add_argument_group("stream")
    g.add_argument("--d", type=int, default=2000, help="feature dimensions (default 2000)")
    g.add_argument("--classes", type=int, default=20, help="synthetic classes (default 20)")
    g.add_argument("--seed", type=int, default=0)
    g = p.add_argument_group("throughput")
    g.add_argument("--robots", type=int, default=4, help="concurrent robots (default 4)")
    g.add_argument("--n", type=int, default=3000, help="objects per run (default 3000)")
    g.add_argument(
        "--batch", type=int, default=32, help="objects per batched request (1: single posts only)"
    )
    g = p.add_argument_group("latency")
    g.add_argument("--rate", type=float, default=100.0, help="objects/s (default 100)")
    g.add_argument("--duration", type=float, default=20.0, help="seconds (default 20)")
    g.add_argument("--connections", type=int, default=64, help="connection pool (default 64)")
    g.add_argument(
        "--max-unique",
        type=int,
        default=20000,
        help="distinct vectors generated; a longer run posts them again (default 20000)",
    )
    g = p.add_argument_group("propagation")
    g.add_argument("--clusters", type=int, default=10, help="repetitions (default 10)")
    g.add_argument("--satellites", type=int, default=500, help="per cluster (default 500)")
    g.add_argument("--wait", type=float, default=30.0, help="seconds to wait for events")
    p.add_argument("--json", type=Path, help="write the figures to this file")
    args = p.parse_args(argv)
    for name in ("robots", "n", "batch", "d", "classes", "clusters", "satellites", "connections"):
        if getattr(args, name) < 1:
            p.error(f"--{name} must be at least 1")
    if args.batch > 256:
        p.error("--batch must be at most 256 (the server's batch limit)")
    if args.rate <= 0 or args.duration <= 0:
        p.error("--rate and --duration must be positive")

    started = time.perf_counter()
    # Printed with the figures: other work on the machine skews every number here.
    with contextlib.suppress(OSError):
        _LOAD_AT_START.extend(os.getloadavg())
    try:
        with given_server(args) if args.url else own_server(args) as server:
            results = _run(args, server)
    except BenchError as exc:
        print(f"service.py: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("service.py: interrupted", file=sys.stderr)
        return 130
    _print(args, server, results)
    if args.json:
        report = {
            "args": vars(args) | {"json": str(args.json), "password": None, "api_key": None},
            "machine": {
                "cpu_count": os.cpu_count(),
                "load_average_at_start": _LOAD_AT_START,
                "platform": platform.platform(),
                "python": platform.python_version(),
            },
            "server": {"url": server.url, "started_here": server.started_here},
            "total_s": time.perf_counter() - started,
            "results": results,
        }
        args.json.write_text(json.dumps(report, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())

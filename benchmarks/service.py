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
import sys
import time
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from _live import (
    API,
    BenchError,
    Counts,
    Server,
    bearer_token,
    cpu_meter,
    encode,
    feature_stream,
    latency_stats,
    object_doc,
    post_objects,
    refusal,
    start_server,
    stop_task,
    wait_healthy,
    warm_up,
    ws_url,
)
from numpy.typing import NDArray

SCENARIOS = ("throughput", "latency", "propagation")
_LOAD_AT_START: list[float] = []


def _fmt(stats: dict[str, float]) -> str:
    if not stats.get("n"):
        return "—"
    return f"{stats['p50_ms']:.1f} / {stats['p99_ms']:.1f} / {stats['max_ms']:.1f}"


# --------------------------------------------------------------------------- payloads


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


# --------------------------------------------------------------------------- the server


@contextlib.contextmanager
def own_server(args: argparse.Namespace) -> Iterator[Server]:
    """``oscl serve`` on a free port with a temporary data directory, stopped on exit."""
    with start_server(log=args.server_log, startup_timeout=args.startup_timeout) as server:
        yield server


@contextlib.contextmanager
def given_server(args: argparse.Namespace) -> Iterator[Server]:
    server = Server(
        args.url.rstrip("/"),
        args.api_key or os.environ.get("OSCL_API_KEY"),
        args.username,
        args.password if args.password is not None else os.environ.get("OSCL_PASSWORD"),
    )
    wait_healthy(server, 5.0)
    yield server


# --------------------------------------------------------------------------- scenarios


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
                raise refusal(response, "POST /objects")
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


async def _lease(sup: httpx.AsyncClient, stream: str, center: int) -> dict[str, Any]:
    """Lease queries of ``stream`` until the one about ``center`` comes up."""
    seen = []
    for _ in range(50):
        response = await sup.post(f"{API}/queries/next", params={"stream": stream})
        if response.status_code == 204:
            break
        if response.status_code != 200:
            raise refusal(response, f"POST {API}/queries/next")
        query: dict[str, Any] = response.json()
        if query.get("object_id") == center:
            return query
        seen.append(query.get("object_id"))
    raise BenchError(
        f"stream {stream}: no pending query about object {center} (leased queries of {seen})"
    )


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
        raise refusal(response, f"POST {API}/queries/{query['id']}/answer")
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
        token = await bearer_token(sup, server.username, server.password)
        sup.headers["Authorization"] = f"Bearer {token}"
        try:
            ws = await stack.enter_async_context(
                websockets.connect(
                    f"{ws_url(server.url)}{API}/events",
                    additional_headers={"Authorization": f"Bearer {token}"},
                    max_size=64 * 2**20,
                    open_timeout=10,
                )
            )
        except (OSError, websockets.exceptions.WebSocketException) as exc:
            raise BenchError(f"WebSocket {API}/events: {type(exc).__name__}: {exc}") from None
        # The browser's reader runs throughout, stamping every message as it arrives.
        stack.push_async_callback(stop_task, asyncio.create_task(_listen(ws, listener)))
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
        asyncio.run(warm_up(server, args.d, run, args.seed))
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

"""Raw robot input through the running service: RGB-D PNG crops or LiDAR point clouds.

    python benchmarks/ingest.py --kind rgbd --feature-workers 1 2 --json ingest.json
    python benchmarks/ingest.py --kind lidar
    python benchmarks/ingest.py --kind lidar --feature-workers 2 --workers-remote 1 2

Starts ``oscl serve`` (SQLite, default dictionaries) once per ``--feature-workers``
value, and ``--robots`` closed-loop robots post ``--n`` objects one per request:
100 × 100 synthetic RGB-D crops as base64 PNGs (8-bit RGB, 16-bit depth in mm), or
the KITTI drive-0001 crops' points (synthetic boxes without ``../shared/data``) as
``points_f32`` (``--points json``: as JSON numbers).
The server decodes them, computes the HMP feature in its worker processes
(42,000 or 21,000 dims), inserts and acknowledges. Reported: objects/s end to end,
acknowledgement latency, and the server's CPU seconds per object (all its
processes). ``benchmarks/features.py`` is the same extraction without HTTP.

``--workers-remote K …`` runs the same load with ``OSCL_BROKER_URL`` set and K
``oscl worker`` processes (RabbitMQ at ``--broker-url``, a fresh queue per run), the
CPU counted over the server and its workers; then, in this process, a
:class:`~app.services.remote.RemoteFeatureService` with one worker times
``--probe`` jobs one after the other: the broker's overhead per job is the round
trip less the worker's extraction time (encoding, publishing, delivery, the
worker's hand-off to its extraction process, the reply), for crops one at a time
(each its own job: p50 / p99, its share of the extraction, and the legs of the trip
from the stamps the reply carries), for bursts of ``--burst`` crops posted at once
(jobs of several crops; the overhead per crop is the burst's wall time less its
crops' extraction, over the crops), and streamed with
``--robots`` crops always waiting (per crop, and the extraction process's idle time
between jobs and within one). ``--probe-only`` runs the probe alone::

    python benchmarks/ingest.py --kind lidar --probe-only --probe 100
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import io
import json
import os
import secrets
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

ROOT = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT.parent))

from _live import (  # noqa: E402
    BenchError,
    Counts,
    cpu_seconds,
    encode,
    latency_stats,
    post_objects,
    process_tree,
    start_server,
)

from oscl_core.features.dictionaries import synthetic_scenes  # noqa: E402

KITTI = ROOT.parent.parent / "shared" / "data" / "kitti_raw_2011_09_26_drive_0001"
WARM_UP = 4  # objects per worker before the clock: the workers load and compile


def _png(array: np.ndarray) -> str:
    buf = io.BytesIO()
    Image.fromarray(array).save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode()


def clouds(seed: int) -> list[np.ndarray]:
    """The KITTI drive-0001 crops' points, or synthetic boxes without the data."""
    if (KITTI / "derived_object_crops" / "index.csv").exists():
        from oscl_core.readers import iter_kitti_crops

        return [c.points for c in iter_kitti_crops(KITTI)]
    rng = np.random.default_rng(seed)
    crops = []
    for _ in range(64):  # a 4 × 1.8 × 1.5 m box face 10–40 m ahead
        pts = rng.uniform([-2, -0.9, 0], [2, 0.9, 1.5], size=(rng.integers(50, 800), 3))
        pts[:, 0] = rng.uniform(10, 40)
        crops.append(pts.astype(np.float32))
    return crops


def bodies(kind: str, n: int, seed: int, encoding: str = "f32") -> list[bytes]:
    """The request bodies, encoded before any clock starts."""
    docs: list[dict[str, Any]] = []
    if kind == "rgbd":
        for rgb, depth in synthetic_scenes(n, size=100, seed=seed):
            docs.append({"rgb": _png(rgb), "depth": _png(depth), "loc": [200, 270]})
    else:
        crops = clouds(seed)
        for i in range(n):
            pts = crops[i % len(crops)][:, :3].astype("<f4")
            if encoding == "f32":
                raw = base64.b64encode(pts.tobytes()).decode()
                docs.append({"points_f32": raw, "point_fields": 3})
            else:
                docs.append({"points": pts.tolist()})
    return [encode({**doc, "stream": kind}) for doc in docs]


def server_cpu(pid: int) -> float:
    """CPU seconds of the server and its worker processes so far."""
    return sum(cpu_seconds(p) or 0.0 for p in process_tree(pid))


async def robots(server: Any, work: list[bytes], n_robots: int) -> dict[str, Any]:
    queue: asyncio.Queue[bytes] = asyncio.Queue()
    for body in work:
        queue.put_nowait(body)
    latencies: list[float] = []
    counts = Counts()

    async def robot() -> None:
        async with server.robot(timeout=120.0) as client:
            while not queue.empty():
                body = queue.get_nowait()
                t0 = time.perf_counter()
                await post_objects(client, body, 1, counts, batched=False)
                latencies.append(time.perf_counter() - t0)

    t0 = time.perf_counter()
    await asyncio.gather(*(robot() for _ in range(n_robots)))
    wall = time.perf_counter() - t0
    return {"wall_s": wall, "latencies": latencies, "counts": counts}


@contextmanager
def remote_workers(k: int, env: dict[str, str], timeout: float) -> Iterator[list[int]]:
    """``k`` ``oscl worker`` processes (their pids), stopped with SIGTERM on exit."""
    procs = []
    with tempfile.TemporaryDirectory(prefix="oscl-workers-") as tmp:
        try:
            for i in range(k):
                log = Path(tmp) / f"worker-{i}.log"
                with log.open("wb") as fh:
                    procs.append(
                        (
                            subprocess.Popen(
                                [sys.executable, "-m", "app.cli", "worker"],
                                cwd=ROOT.parent,
                                env={**os.environ, **env, "OSCL_LOG_LEVEL": "INFO"},
                                stdout=fh,
                                stderr=subprocess.STDOUT,
                                start_new_session=True,
                            ),
                            log,
                        )
                    )
            deadline = time.monotonic() + timeout
            for proc, log in procs:
                while "worker ready" not in log.read_text(errors="replace"):
                    if proc.poll() is not None or time.monotonic() > deadline:
                        raise BenchError(f"oscl worker did not start:\n{log.read_text()[-2000:]}")
                    time.sleep(0.1)
            yield [proc.pid for proc, _ in procs]
        finally:
            for proc, _ in procs:
                if proc.poll() is None:
                    proc.send_signal(signal.SIGTERM)
            for proc, _ in procs:
                try:
                    proc.wait(30)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait(30)


def broker_pids() -> list[int]:
    """RabbitMQ's Erlang VM on this machine (``beam.smp``), to count its CPU too."""
    out = []
    for entry in Path("/proc").iterdir():
        try:
            if entry.name.isdigit() and (entry / "comm").read_text().strip() == "beam.smp":
                out.append(int(entry.name))
        except OSError:
            continue
    return out


def _delete_queue(url: str, queue: str) -> None:
    import aio_pika

    async def delete() -> None:
        connection = await aio_pika.connect(url, timeout=5)
        try:
            channel = await connection.channel()
            for q in (queue, f"{queue}.dead"):
                await channel.queue_delete(q)
        finally:
            await connection.close()

    asyncio.run(delete())


def run(kind: str, workers: int, args: argparse.Namespace, remote: bool = False) -> dict[str, Any]:
    work = bodies(kind, args.n, args.seed, args.points)
    warm = bodies(kind, WARM_UP * workers, args.seed + 1, args.points)
    env = {"OSCL_FEATURE_WORKERS": str(workers)}
    queue = f"oscl.bench.{secrets.token_hex(4)}"
    if remote:
        env = {"OSCL_BROKER_URL": args.broker_url, "OSCL_BROKER_QUEUE": queue}
    try:
        with (
            remote_workers(workers if remote else 0, env, args.startup_timeout) as pids,
            start_server(env=env, startup_timeout=args.startup_timeout) as server,
        ):
            assert server.process is not None
            tree = [server.process.pid, *pids]
            rabbit = broker_pids() if remote else []
            asyncio.run(robots(server, warm, workers))
            cpu0 = sum(map(server_cpu, tree))
            rabbit0 = sum(cpu_seconds(p) or 0.0 for p in rabbit)
            done = asyncio.run(robots(server, work, args.robots))
            cpu = sum(map(server_cpu, tree)) - cpu0
            rabbit_cpu = sum(cpu_seconds(p) or 0.0 for p in rabbit) - rabbit0
    finally:
        if remote:
            _delete_queue(args.broker_url, queue)
    lat = latency_stats(done["latencies"])
    return {
        "kind": kind,
        "points": args.points if kind == "lidar" else None,
        "pool": "remote" if remote else "local",
        "feature_workers": workers,
        "robots": args.robots,
        "objects": done["counts"].objects,
        "objects_per_s": done["counts"].objects / done["wall_s"],
        "ack_ms": lat,
        "server_cpu_ms_per_object": 1e3 * cpu / max(1, done["counts"].objects),
        # RabbitMQ's CPU (all of the machine's broker, whoever else uses it meanwhile).
        "broker_cpu_ms_per_object": 1e3 * rabbit_cpu / max(1, done["counts"].objects),
        "request_kib": sum(map(len, work)) / len(work) / 1024,
        "retried_503": done["counts"].retried_503,
    }


def _segments(traces: list[tuple[float, ...]], results: list[float]) -> dict[str, float]:
    """p50 ms of each leg of the crops' trips (``RemoteFeatureService.traces``, in
    ``TRACE`` order; ``results``: when the caller had each feature)."""
    from app.services.remote import TRACE

    t = np.array(traces, dtype=np.float64)
    at = {name: t[:, i] for i, name in enumerate(TRACE)}
    legs = {
        "outbox_encode": at["sent"] - at["posted"],
        "publish_queue_deliver": at["delivered"] - at["sent"],
        "publish_confirm": at["confirmed"] - at["sent"],
        "worker_to_pipe": at["piped"] - at["delivered"],
        "pipe_down": at["received"] - at["piped"],
        "decode_lookup": at["started"] - at["received"],
        "extraction": at["ended"] - at["started"],
        "pipe_back": at["back"] - at["ended"],
        "worker_to_publish": at["replied"] - at["back"],
        "reply_transit": at["answered"] - at["replied"],
    }
    if len(results) == len(traces):
        legs["to_caller"] = np.array(results) - at["answered"]
    return {k: float(np.nanmedian(1e3 * v)) for k, v in legs.items()}


def broker_overhead(kind: str, args: argparse.Namespace) -> dict[str, Any]:
    """The broker's overhead through RemoteFeatureService and one worker, three ways.

    Alone: ``--probe`` crops one after the other, each its own job; per crop the round
    trip less its extraction (the worker's own clock, in the reply): what one crop's
    latency pays, with the legs of its trip (``_segments``). In bursts: ``--probe``
    crops in bursts of ``--burst`` posted at once, which the service sends as jobs of
    several crops; per burst its wall time less the extraction of its crops (one worker
    codes them one after the other), divided by the crops. Streamed: ``--probe`` crops
    with ``--robots`` always waiting (as closed-loop robots keep them); the wall time
    less every crop's extraction, over the crops: what the pool costs per crop when it
    is busy, i.e. how long the worker's extraction process waits between crops.
    """
    from app.services.remote import RemoteFeatureService
    from app.settings import Settings

    queue = f"oscl.bench.{secrets.token_hex(4)}"
    env = {"OSCL_BROKER_URL": args.broker_url, "OSCL_BROKER_QUEUE": queue}
    jobs: list[tuple[str, tuple[Any, ...]]]
    n = args.probe + WARM_UP
    if kind == "rgbd":
        scenes = synthetic_scenes(n, size=100, seed=args.seed)
        jobs = [("rgbd", (rgb, depth, (200, 270))) for rgb, depth in scenes]
    else:
        crops = clouds(args.seed)
        jobs = [("lidar", (crops[i % len(crops)][:, :3].copy(),)) for i in range(n)]
    rtt: list[float] = []
    got_at: list[float] = []
    per_crop: list[float] = []
    burst_extract: list[float] = []
    try:
        with remote_workers(1, env, args.startup_timeout) as pids:
            svc = RemoteFeatureService(Settings(broker_url=args.broker_url, broker_queue=queue))
            try:
                for i, (what, inputs) in enumerate(jobs):
                    if i == WARM_UP:
                        svc.overhead_ms.clear()
                        svc.extract_ms.clear()
                        svc.traces.clear()
                        cpu0 = sum(map(server_cpu, pids)) + _own_cpu()
                        wall0 = time.perf_counter()
                    t0 = time.perf_counter()
                    getattr(svc, what)(*inputs).result(args.startup_timeout)
                    if i >= WARM_UP:
                        rtt.append(1e3 * (time.perf_counter() - t0))
                        got_at.append(time.time())
                alone_cpu = sum(map(server_cpu, pids)) + _own_cpu() - cpu0
                alone_wall = time.perf_counter() - wall0
                overhead = np.array(svc.overhead_ms)
                alone_extract = np.array(svc.extract_ms)
                legs = _segments(list(svc.traces), got_at)
                svc.job_crops.clear()
                for start in range(WARM_UP, n - args.burst + 1, args.burst):
                    svc.extract_ms.clear()
                    t0 = time.perf_counter()
                    futures = [getattr(svc, w)(*x) for w, x in jobs[start : start + args.burst]]
                    for f in futures:
                        f.result(args.startup_timeout)
                    wall = 1e3 * (time.perf_counter() - t0)
                    burst_extract.extend(svc.extract_ms)
                    per_crop.append((wall - sum(svc.extract_ms)) / args.burst)
                sizes = list(svc.job_crops)
                stream = _stream(svc, jobs[WARM_UP:], args.robots, args.startup_timeout)
            finally:
                svc.close()
    finally:
        _delete_queue(args.broker_url, queue)
    round_trip = np.array(rtt)
    extract_p50 = float(np.median(alone_extract))
    burst_p50 = float(np.median(per_crop))
    return {
        "kind": kind,
        "probe_jobs": len(rtt),
        "round_trip_ms_p50": float(np.median(round_trip)),
        "extract_ms_p50": extract_p50,
        "overhead_ms_p50": float(np.median(overhead)),
        "overhead_ms_p99": float(np.percentile(overhead, 99)),
        "overhead_share_p50": float(np.median(overhead / alone_extract)),
        "alone_cpu_ms_per_crop": 1e3 * alone_cpu / len(rtt),
        "alone_wall_ms_per_crop": 1e3 * alone_wall / len(rtt),
        "legs_ms_p50": legs,
        "burst": args.burst,
        "bursts": len(per_crop),
        "crops_per_job_mean": float(np.mean(sizes)) if sizes else 0.0,
        "burst_overhead_ms_per_crop_p50": burst_p50,
        "burst_extract_ms_p50": float(np.median(burst_extract)),
        "burst_overhead_share": burst_p50 / float(np.median(burst_extract)),
        **stream,
    }


def _own_cpu() -> float:
    t = os.times()
    return t.user + t.system


def _stream(
    svc: Any, jobs: list[tuple[str, tuple[Any, ...]]], waiting: int, timeout: float
) -> dict[str, Any]:
    """``jobs`` through ``svc`` with ``waiting`` crops always waiting; the wall time less
    the crops' extraction, per crop (the pool's cost per crop when it is busy)."""
    from app.services.remote import TRACE

    svc.extract_ms.clear()
    svc.job_crops.clear()
    svc.traces.clear()
    futures: list[Any] = []
    t0 = time.perf_counter()
    for what, inputs in jobs:
        futures.append(getattr(svc, what)(*inputs))
        if len(futures) >= waiting:
            futures[len(futures) - waiting].result(timeout)
    for f in futures:
        f.result(timeout)
    wall = 1e3 * (time.perf_counter() - t0)
    extract = float(np.sum(svc.extract_ms))
    # The extraction process's idle time before each crop: within a job (the pipe) and
    # between jobs (the last reply's confirmation, the ack, the next delivery, the pipe).
    t = np.array(sorted(svc.traces, key=lambda r: r[TRACE.index("started")]))
    i_start, i_end, i_recv = (TRACE.index(k) for k in ("started", "ended", "received"))
    idle = 1e3 * (t[1:, i_start] - t[:-1, i_end])
    new_job = t[1:, i_recv] != t[:-1, i_recv]
    prev, nxt = t[:-1][new_job], t[1:][new_job]
    ix = {k: TRACE.index(k) for k in ("ended", "back", "replied", "delivered", "started")}
    gap_legs = {
        "pipe_back_and_reply": prev[:, ix["replied"]] - prev[:, ix["ended"]],
        "confirm_ack_next_delivery": nxt[:, ix["delivered"]] - prev[:, ix["replied"]],
        "pipe_down_decode": nxt[:, ix["started"]] - nxt[:, ix["delivered"]],
    }
    return {
        "stream_gap_legs_ms_p50": {k: float(np.median(1e3 * v)) for k, v in gap_legs.items()},
        "stream_idle_between_jobs_ms_p50": float(np.median(idle[new_job])) if new_job.any() else 0,
        "stream_idle_within_job_ms_p50": float(np.median(idle[~new_job]))
        if (~new_job).any()
        else 0.0,
        "stream_idle_ms_per_crop": float(np.mean(idle)),
        "stream_waiting": waiting,
        "stream_crops": len(jobs),
        "stream_crops_per_job_mean": float(np.mean(svc.job_crops)) if svc.job_crops else 0.0,
        "stream_overhead_ms_per_crop": (wall - extract) / len(jobs),
        "stream_extract_ms_mean": extract / len(jobs),
        "stream_overhead_share": (wall - extract) / extract,
    }


def _print(r: dict[str, Any]) -> None:
    a = r["ack_ms"]
    where = "oscl worker process(es)" if r["pool"] == "remote" else "local feature worker(s)"
    print(
        f"{r['kind']}{'' if r['points'] is None else ' (' + r['points'] + ')'}, "
        f"{r['feature_workers']} {where}, {r['robots']} robots: "
        f"{r['objects']} objects, {r['objects_per_s']:.1f}/s; ack p50 {a['p50_ms']:.0f} "
        f"/ p99 {a['p99_ms']:.0f} / max {a['max_ms']:.0f} ms; CPU "
        f"{r['server_cpu_ms_per_object']:.0f} ms/object"
        + (f" (+ RabbitMQ {r['broker_cpu_ms_per_object']:.1f})" if r["pool"] == "remote" else "")
        + f"; {r['request_kib']:.0f} KiB per request",
        flush=True,
    )


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--kind", choices=("rgbd", "lidar"), default="rgbd")
    p.add_argument(
        "--points",
        choices=("f32", "json"),
        default="f32",
        help="LiDAR payload: points_f32 (base64 float32, default) or points (JSON numbers)",
    )
    p.add_argument("--n", type=int, default=300, help="objects per run (default 300)")
    p.add_argument("--robots", type=int, default=4, help="concurrent robots (default 4)")
    p.add_argument("--feature-workers", type=int, nargs="*", default=[1, 2])
    p.add_argument(
        "--workers-remote",
        type=int,
        nargs="*",
        default=[],
        help="also run with OSCL_BROKER_URL and K `oscl worker` processes, per K given",
    )
    p.add_argument(
        "--probe-only", action="store_true", help="only the broker-overhead probe (no HTTP runs)"
    )
    p.add_argument("--broker-url", default="amqp://guest:guest@127.0.0.1:5672/")
    p.add_argument(
        "--probe", type=int, default=100, help="jobs of the broker-overhead probe (default 100)"
    )
    p.add_argument(
        "--burst", type=int, default=8, help="crops posted at once in the probe's bursts (8)"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--startup-timeout", type=float, default=120.0)
    p.add_argument("--json", type=Path)
    args = p.parse_args()
    reports = []
    try:
        for workers in [] if args.probe_only else args.feature_workers:
            reports.append(run(args.kind, workers, args))
            _print(reports[-1])
        for k in [] if args.probe_only else args.workers_remote:
            reports.append(run(args.kind, k, args, remote=True))
            _print(reports[-1])
        if args.workers_remote or args.probe_only:
            o = broker_overhead(args.kind, args)
            reports.append(o)
            legs = ", ".join(f"{k} {v:.2f}" for k, v in o["legs_ms_p50"].items())
            print(
                f"broker overhead per {o['kind']} job (one crop, {o['probe_jobs']} one at a "
                f"time, 1 worker; round trip less the worker's extraction): p50 "
                f"{o['overhead_ms_p50']:.2f} ms, p99 {o['overhead_ms_p99']:.2f} ms; extraction "
                f"p50 {o['extract_ms_p50']:.1f} ms, so the overhead is "
                f"{100 * o['overhead_share_p50']:.1f} % of it (target 5 % of a LiDAR crop's); "
                f"CPU {o['alone_cpu_ms_per_crop']:.1f} ms per crop (worker + this process) in "
                f"{o['alone_wall_ms_per_crop']:.1f} ms wall\n"
                f"  its legs, p50 ms: {legs}\n"
                f"broker overhead per {o['kind']} crop in bursts of {o['burst']} "
                f"({o['bursts']} bursts, {o['crops_per_job_mean']:.1f} crops a job): p50 "
                f"{o['burst_overhead_ms_per_crop_p50']:.2f} ms; extraction p50 "
                f"{o['burst_extract_ms_p50']:.1f} ms, so "
                f"{100 * o['burst_overhead_share']:.1f} % of it\n"
                f"broker overhead per {o['kind']} crop streamed ({o['stream_crops']} crops, "
                f"{o['stream_waiting']} always waiting, {o['stream_crops_per_job_mean']:.1f} "
                f"crops a job): {o['stream_overhead_ms_per_crop']:.2f} ms; extraction mean "
                f"{o['stream_extract_ms_mean']:.1f} ms, so "
                f"{100 * o['stream_overhead_share']:.1f} % of it; the extraction process "
                f"idle {o['stream_idle_ms_per_crop']:.2f} ms per crop (p50 "
                f"{o['stream_idle_between_jobs_ms_p50']:.2f} ms between jobs, "
                f"{o['stream_idle_within_job_ms_p50']:.2f} within one)\n  between jobs, p50 "
                "ms: " + ", ".join(f"{k} {v:.2f}" for k, v in o["stream_gap_legs_ms_p50"].items()),
                flush=True,
            )
    except BenchError as exc:
        raise SystemExit(f"ingest: {exc}") from None
    if args.json:
        args.json.write_text(json.dumps(reports, indent=2))


if __name__ == "__main__":
    main()

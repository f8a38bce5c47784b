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
trip less the worker's extraction time (encoding, publishing with its
confirmation, delivery, the worker's hand-off to its extraction process, the
confirmed reply), for crops one at a time (each its own job) and for bursts of
``--burst`` crops posted at once (jobs of several crops; the overhead per crop is
the burst's wall time less its crops' extraction, over the crops).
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


def broker_overhead(kind: str, args: argparse.Namespace) -> dict[str, Any]:
    """The broker's overhead through RemoteFeatureService and one worker, two ways.

    Alone: ``--probe`` crops one after the other, each its own job; per crop the round
    trip less its extraction (the worker's own clock, in the reply): what one crop's
    latency pays. In bursts: ``--probe`` crops in bursts of ``--burst`` posted at once
    (as robots do at once), which the service sends as jobs of several crops; per burst
    its wall time less the extraction of its crops (one worker codes them one after the
    other), divided by the crops: what the pool costs per crop when crops wait.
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
    per_crop: list[float] = []
    burst_extract: list[float] = []
    try:
        with remote_workers(1, env, args.startup_timeout):
            svc = RemoteFeatureService(Settings(broker_url=args.broker_url, broker_queue=queue))
            try:
                for i, (what, inputs) in enumerate(jobs):
                    if i == WARM_UP:
                        svc.overhead_ms.clear()
                        svc.extract_ms.clear()
                    t0 = time.perf_counter()
                    getattr(svc, what)(*inputs).result(args.startup_timeout)
                    if i >= WARM_UP:
                        rtt.append(1e3 * (time.perf_counter() - t0))
                overhead = np.array(svc.overhead_ms)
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
            finally:
                svc.close()
    finally:
        _delete_queue(args.broker_url, queue)
    round_trip = np.array(rtt)
    extract = round_trip - overhead
    extract_p50 = float(np.median(extract))
    burst_p50 = float(np.median(per_crop))
    return {
        "kind": kind,
        "probe_jobs": len(rtt),
        "round_trip_ms_p50": float(np.median(round_trip)),
        "extract_ms_p50": extract_p50,
        "overhead_ms_p50": float(np.median(overhead)),
        "overhead_ms_p90": float(np.percentile(overhead, 90)),
        "overhead_share_p50": float(np.median(overhead / extract)),
        "burst": args.burst,
        "bursts": len(per_crop),
        "crops_per_job_mean": float(np.mean(sizes)) if sizes else 0.0,
        "burst_overhead_ms_per_crop_p50": burst_p50,
        "burst_extract_ms_p50": float(np.median(burst_extract)),
        "burst_overhead_share": burst_p50 / float(np.median(burst_extract)),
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
        for workers in args.feature_workers:
            reports.append(run(args.kind, workers, args))
            _print(reports[-1])
        for k in args.workers_remote:
            reports.append(run(args.kind, k, args, remote=True))
            _print(reports[-1])
        if args.workers_remote:
            o = broker_overhead(args.kind, args)
            reports.append(o)
            print(
                f"broker overhead per {o['kind']} crop alone ({o['probe_jobs']} one at a time, "
                f"1 worker): p50 {o['overhead_ms_p50']:.2f} ms, p90 {o['overhead_ms_p90']:.2f} "
                f"ms; extraction p50 {o['extract_ms_p50']:.1f} ms, so the overhead is "
                f"{100 * o['overhead_share_p50']:.1f} % of it\n"
                f"broker overhead per {o['kind']} crop in bursts of {o['burst']} "
                f"({o['bursts']} bursts, {o['crops_per_job_mean']:.1f} crops a job): p50 "
                f"{o['burst_overhead_ms_per_crop_p50']:.2f} ms; extraction p50 "
                f"{o['burst_extract_ms_p50']:.1f} ms, so "
                f"{100 * o['burst_overhead_share']:.1f} % of it",
                flush=True,
            )
    except BenchError as exc:
        raise SystemExit(f"ingest: {exc}") from None
    if args.json:
        args.json.write_text(json.dumps(reports, indent=2))


if __name__ == "__main__":
    main()

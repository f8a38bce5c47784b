"""Raw robot input through the running service: RGB-D PNG crops or LiDAR point clouds.

    python benchmarks/ingest.py --kind rgbd --feature-workers 1 2 --json ingest.json
    python benchmarks/ingest.py --kind lidar

Starts ``oscl serve`` (SQLite, default dictionaries) once per ``--feature-workers``
value, and ``--robots`` closed-loop robots post ``--n`` objects one per request:
100 × 100 synthetic RGB-D crops as base64 PNGs (8-bit RGB, 16-bit depth in mm), or
the KITTI drive-0001 crops' points (synthetic boxes without ``../shared/data``) as
``points_f32`` (``--points json``: as JSON numbers).
The server decodes them, computes the HMP feature in its worker processes
(42,000 or 21,000 dims), inserts and acknowledges. Reported: objects/s end to end,
acknowledgement latency, and the server's CPU seconds per object (all its
processes). ``benchmarks/features.py`` is the same extraction without HTTP.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import io
import json
import sys
import time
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

from oscl_core.dictionaries import synthetic_scenes  # noqa: E402

KITTI = ROOT.parent.parent / "shared" / "data" / "kitti_raw_2011_09_26_drive_0001"
WARM_UP = 4  # objects per worker before the clock: the workers load and compile


def _png(array: np.ndarray) -> str:
    buf = io.BytesIO()
    Image.fromarray(array).save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode()


def bodies(kind: str, n: int, seed: int, encoding: str = "f32") -> list[bytes]:
    """The request bodies, encoded before any clock starts."""
    docs: list[dict[str, Any]] = []
    if kind == "rgbd":
        for rgb, depth in synthetic_scenes(n, size=100, seed=seed):
            docs.append({"rgb": _png(rgb), "depth": _png(depth), "loc": [200, 270]})
    else:
        if (KITTI / "derived_object_crops" / "index.csv").exists():
            from oscl_core.readers import iter_kitti_crops

            crops = [c.points for c in iter_kitti_crops(KITTI)]
        else:
            rng = np.random.default_rng(seed)
            crops = []
            for _ in range(64):  # a 4 × 1.8 × 1.5 m box face 10–40 m ahead
                pts = rng.uniform([-2, -0.9, 0], [2, 0.9, 1.5], size=(rng.integers(50, 800), 3))
                pts[:, 0] = rng.uniform(10, 40)
                crops.append(pts.astype(np.float32))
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


def run(kind: str, workers: int, args: argparse.Namespace) -> dict[str, Any]:
    work = bodies(kind, args.n, args.seed, args.points)
    warm = bodies(kind, WARM_UP * workers, args.seed + 1, args.points)
    env = {"OSCL_FEATURE_WORKERS": str(workers)}
    with start_server(env=env, startup_timeout=args.startup_timeout) as server:
        assert server.process is not None
        pid = server.process.pid
        asyncio.run(robots(server, warm, workers))
        cpu0 = server_cpu(pid)
        done = asyncio.run(robots(server, work, args.robots))
        cpu = server_cpu(pid) - cpu0
    lat = latency_stats(done["latencies"])
    return {
        "kind": kind,
        "points": args.points if kind == "lidar" else None,
        "feature_workers": workers,
        "robots": args.robots,
        "objects": done["counts"].objects,
        "objects_per_s": done["counts"].objects / done["wall_s"],
        "ack_ms": lat,
        "server_cpu_ms_per_object": 1e3 * cpu / max(1, done["counts"].objects),
        "request_kib": sum(map(len, work)) / len(work) / 1024,
        "retried_503": done["counts"].retried_503,
    }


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
    p.add_argument("--feature-workers", type=int, nargs="+", default=[1, 2])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--startup-timeout", type=float, default=120.0)
    p.add_argument("--json", type=Path)
    args = p.parse_args()
    reports = []
    try:
        for workers in args.feature_workers:
            r = run(args.kind, workers, args)
            reports.append(r)
            a = r["ack_ms"]
            print(
                f"{r['kind']}{'' if r['points'] is None else ' (' + r['points'] + ')'}, "
                f"{workers} feature worker(s), {r['robots']} robots: "
                f"{r['objects']} objects, {r['objects_per_s']:.1f}/s; ack p50 {a['p50_ms']:.0f} "
                f"/ p99 {a['p99_ms']:.0f} / max {a['max_ms']:.0f} ms; server CPU "
                f"{r['server_cpu_ms_per_object']:.0f} ms/object; {r['request_kib']:.0f} KiB "
                f"per request"
            )
    except BenchError as exc:
        raise SystemExit(f"ingest: {exc}") from None
    if args.json:
        args.json.write_text(json.dumps(reports, indent=2))


if __name__ == "__main__":
    main()

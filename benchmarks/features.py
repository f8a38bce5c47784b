"""Feature extraction speed: crops per second on this machine's cores, per stage.

    python benchmarks/features.py --kind rgbd --json rgbd.json
    python benchmarks/features.py --kind lidar --json lidar.json

``rgbd``: 100 × 100 (``--size``) synthetic RGB-D crops → the 42,000-dim vector (paper-sized
dictionaries). ``lidar``: the KITTI drive-0001 crops of ``../shared/data`` (or,
if absent, synthetic car-like point clouds) → the 21,000-dim depth-only vector.
Runs one single-threaded process per worker (``--workers``, default 2: the
machine's cores) and reports the aggregate ``crops_per_s``, plus the per-stage
seconds of one process. Dictionaries: ``--dictionaries FILE`` or the default set
(learned once into ``--cache``).
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from oscl_core.features.dictionaries import default_dictionaries, synthetic_scenes  # noqa: E402
from oscl_core.features.hmp import HMPDictionaries, StageTimes  # noqa: E402
from oscl_core.features.pipeline import FeatureExtractor  # noqa: E402

KITTI = ROOT.parent / "shared" / "data" / "kitti_raw_2011_09_26_drive_0001"


def _objects(kind: str, n: int, seed: int, size: int) -> list[Any]:
    if kind == "rgbd":
        return [(rgb, depth) for rgb, depth in synthetic_scenes(n, size=size, seed=seed)]
    if (KITTI / "derived_object_crops" / "index.csv").exists():
        from oscl_core.readers import iter_kitti_crops

        crops = [c.points for c in iter_kitti_crops(KITTI)]
        return [crops[i % len(crops)] for i in range(n)]
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):  # a 4 × 1.8 × 1.5 m box surface 10–40 m ahead
        dist = rng.uniform(10, 40)
        pts = rng.uniform([-2, -0.9, 0], [2, 0.9, 1.5], size=(rng.integers(50, 800), 3))
        pts[:, 0] = -2 + dist
        out.append(np.c_[pts, np.zeros(len(pts))].astype(np.float32))
    return out


_STATE: dict[str, Any] = {}


def _init(dict_path: str, resolution: float) -> None:
    import numba
    from threadpoolctl import threadpool_limits

    numba.set_num_threads(1)
    _STATE["limits"] = threadpool_limits(1)
    _STATE["fx"] = FeatureExtractor(HMPDictionaries.load(dict_path), resolution_deg=resolution)


def _run(job: tuple[str, list[Any]]) -> tuple[float, dict[str, float], int, float]:
    kind, objects = job
    fx: FeatureExtractor = _STATE["fx"]
    warm = objects[0]
    fx.rgbd(*warm, (200, 270)) if kind == "rgbd" else fx.lidar(warm)
    times = StageTimes()
    t0 = time.perf_counter()
    for obj in objects:
        if kind == "rgbd":
            fx.rgbd(obj[0], obj[1], (200, 270), times=times)
        else:
            fx.lidar(obj, times=times)
    elapsed = time.perf_counter() - t0
    # ru_maxrss is in KiB on Linux: the worker's peak, interpreter and dictionaries included
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return elapsed, vars(times), len(objects), peak_mib


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--kind", choices=("rgbd", "lidar"), default="rgbd")
    p.add_argument("--n", type=int, default=60, help="crops per worker")
    p.add_argument("--size", type=int, default=100, help="side of the RGB-D crops (pixels)")
    p.add_argument(
        "--resolution", type=float, default=0.2, help="LiDAR range-image degrees per pixel"
    )
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--dictionaries", type=Path)
    p.add_argument("--cache", type=Path, default=Path("/tmp/oscl-bench-dictionaries.npz"))
    p.add_argument("--json", type=Path)
    args = p.parse_args()

    if args.dictionaries:
        dict_path = args.dictionaries
    else:
        dict_path = args.cache
        if not dict_path.exists():
            default_dictionaries().save(dict_path)
    jobs = [
        (args.kind, _objects(args.kind, args.n, args.seed + w, args.size))
        for w in range(args.workers)
    ]
    ctx = get_context("spawn")
    with ProcessPoolExecutor(
        args.workers, mp_context=ctx, initializer=_init, initargs=(str(dict_path), args.resolution)
    ) as pool:
        start = time.perf_counter()
        results = list(pool.map(_run, jobs))
        wall = time.perf_counter() - start
    total = sum(r[2] for r in results)
    slowest = max(r[0] for r in results)
    stages = {k: v / results[0][2] * 1e3 for k, v in results[0][1].items()}
    from oscl_core.features.pipeline import prepare_lidar, prepare_rgbd  # noqa: F401  (for the note)

    report = {
        "kind": args.kind,
        "size": args.size if args.kind == "rgbd" else None,
        "resolution_deg": args.resolution if args.kind == "lidar" else None,
        "workers": args.workers,
        "crops": total,
        "crops_per_s": total / slowest,
        "crops_per_s_one_worker": results[0][2] / results[0][0],
        "wall_s_including_start": wall,
        "stage_ms_per_crop": stages,
        "hmp_ms_per_crop": sum(stages.values()),
        "total_ms_per_crop": results[0][0] / results[0][2] * 1e3,
        "peak_rss_mib_per_worker": max(r[3] for r in results),
    }
    print(
        f"{args.kind}: {report['crops_per_s']:.1f} crops/s on {args.workers} processes "
        f"({report['crops_per_s_one_worker']:.1f}/s per process, "
        f"{report['total_ms_per_crop']:.1f} ms per crop)"
    )
    for k, v in stages.items():
        print(f"  {k:<9} {v:7.2f} ms")
    rest = report["total_ms_per_crop"] - report["hmp_ms_per_crop"]
    print(f"  {'prepare':<9} {rest:7.2f} ms  (gray, normals, resize, range image)")
    print(f"peak RSS of a worker: {report['peak_rss_mib_per_worker']:.0f} MiB")
    if args.json:
        args.json.write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()

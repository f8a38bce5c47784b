"""Per-insertion cost of the clusterers on a synthetic clustered stream.

    python benchmarks/insertion.py --method exemplar --n 20000 --d 2000 --seed 0
    python benchmarks/insertion.py --method exemplar --n 5000 --d 2000 --compare-numpy
    python benchmarks/insertion.py --method active --budget 0.1 --n 20000 --d 2000

The stream is generated like the conformance streams (Gaussian classes with a rank-5
covariance plus noise, L2-normalised, float32) in chunks, so that only the clusterer's
own copy of the vectors is held (streams up to 1 GiB are generated before the timed
loop, larger ones chunk by chunk with single-threaded BLAS). Prints per-insertion mean /
p50 / p99 / max ms, total seconds (and the CPU seconds of the loop: on a shared machine,
with ``NUMBA_NUM_THREADS=1``, the steadier figure), peak resident memory and the raw
feature bytes; ``--json FILE`` writes the same figures. ``--method active`` is the
default learner (its exemplar clusterer plus its own queries and labels); a scripted
supervisor answers each of its questions at once with the stream's class, and the
answers' cost is reported beside the insertions'.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from oscl_core import ActiveLearner, warm_up
from oscl_core.cluster.exemplar import ExemplarClusterer
from oscl_core.cluster.star import OnlineStarClustering
from oscl_core.evaluation.metrics import timing_summary
from oscl_core.evaluation.synthetic import stream_chunks

PREGENERATE_BYTES = 1 << 30
ACTIVE, EXEMPLAR = ActiveLearner.default_params(), ExemplarClusterer.default_params()


def _single_threaded_blas(chunks):  # type: ignore[no-untyped-def]
    """Draw each chunk with BLAS limited to one thread (no spin-waiting pool after it)."""
    from threadpoolctl import threadpool_limits

    it = iter(chunks)
    while True:
        with threadpool_limits(1, user_api="blas"):
            try:
                item = next(it)
            except StopIteration:
                return
        yield item


def _peak_rss_bytes() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def _current_rss_bytes() -> int:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * resource.getpagesize()


def build(
    args: argparse.Namespace, backend: str
) -> ExemplarClusterer | OnlineStarClustering | ActiveLearner:
    common = {"dtype": args.dtype, "capacity": args.n, "backend": backend, "xi": args.xi}
    if args.method in ("exemplar", "active"):
        ex = ExemplarClusterer(omega=args.omega, q=args.q, prune=not args.no_prune, **common)
        if args.method == "exemplar":
            return ex
        lr = ActiveLearner(ex, budget=args.budget)
        if args.exact_pass:
            lr.coarse_min_work = 1 << 62  # never the 16-bit pass: every covered row exactly
        return lr
    return OnlineStarClustering(theta=args.theta, **common)


def run(args: argparse.Namespace, backend: str) -> dict[str, float]:
    # Compile the kernels outside the timed loop.
    warm_up()
    warm = build(args, backend)
    for X, _ in stream_chunks(64, args.d, seed=args.seed + 1, dtype=args.dtype, chunk=64):
        for x in X:
            warm.insert(x)
    del warm
    chunks = stream_chunks(args.n, args.d, seed=args.seed, dtype=args.dtype, n_classes=args.classes)
    if args.n * args.d * np.dtype(args.dtype).itemsize <= PREGENERATE_BYTES:
        # Generate first: the generator's BLAS threads must not compete with the
        # kernels' threads for the two cores while insertions are timed.
        chunks = iter(list(chunks))
    oc = build(args, backend)
    base_rss = _current_rss_bytes()
    seconds = np.empty(args.n)
    answers: list[float] = []
    i = 0
    cpu0 = time.process_time()
    for X, y in _single_threaded_blas(chunks):
        for x, label in zip(X, y, strict=True):
            t0 = time.perf_counter()
            ins = oc.insert(x)
            seconds[i] = time.perf_counter() - t0
            if isinstance(oc, ActiveLearner) and ins.ask:
                t0 = time.perf_counter()
                oc.answer(i, f"c{label}")
                answers.append(time.perf_counter() - t0)
            i += 1
            if args.limit_s and seconds[:i].sum() > args.limit_s:
                break
        if args.limit_s and seconds[:i].sum() > args.limit_s:
            break
    cpu_s = time.process_time() - cpu0
    seconds = seconds[:i]
    out = timing_summary(seconds)
    out["cpu_s"] = cpu_s  # insertions and answers, every thread of this process
    if answers:
        a = timing_summary(np.array(answers))
        out.update({"answer_mean_ms": a["mean_ms"], "answer_p99_ms": a["p99_ms"]})
    raw = i * args.d * np.dtype(args.dtype).itemsize
    out.update(
        {
            "n_inserted": float(i),
            "clusters": float(
                len(oc.clusterer.centers() if isinstance(oc, ActiveLearner) else oc.centers())
            ),
            "queries": float(oc.n_queries),
            "raw_feature_bytes": float(raw),
            "rss_growth_bytes": float(_current_rss_bytes() - base_rss),
            "peak_rss_bytes": float(_peak_rss_bytes()),
        }
    )
    out["rss_growth_over_raw"] = out["rss_growth_bytes"] / raw if raw else float("nan")
    for n_mark in (5000, 20000):
        if i >= n_mark:
            out[f"first_{n_mark}_s"] = float(seconds[:n_mark].sum())
    return out


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--method", choices=("exemplar", "osc", "active"), default="exemplar")
    p.add_argument(
        "--budget", type=float, default=ACTIVE["budget"], help="active: share asked about"
    )
    p.add_argument("--n", type=int, default=5000)
    p.add_argument("--d", type=int, default=2000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--classes", type=int, default=10)
    p.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    p.add_argument("--omega", type=int, default=EXEMPLAR["omega"])
    p.add_argument("--q", type=float, default=EXEMPLAR["q"])
    p.add_argument("--theta", type=float, default=OnlineStarClustering.default_params()["theta"])
    p.add_argument("--xi", type=float, default=EXEMPLAR["xi"])
    p.add_argument("--no-prune", action="store_true", help="disable the exact L1 pruning")
    p.add_argument(
        "--exact-pass",
        action="store_true",
        help="active: measure every asked object exactly (no 16-bit pass; same results)",
    )
    p.add_argument(
        "--compare-numpy",
        action="store_true",
        help="also run the plain-numpy backend on the same stream",
    )
    p.add_argument(
        "--limit-s",
        type=float,
        default=0.0,
        help="stop a run once its insertions took this many seconds",
    )
    p.add_argument("--json", type=Path, help="write the figures to this file")
    args = p.parse_args()

    results = {"numba": run(args, "numba")}
    if args.compare_numpy:
        results["numpy"] = run(args, "numpy")
    print(f"{args.method}  n={args.n}  d={args.d}  {args.dtype}  seed={args.seed}")
    for backend, r in results.items():
        mib = 2**20
        print(
            f"  {backend:<6} mean {r['mean_ms']:.3f} ms  p50 {r['p50_ms']:.3f}"
            f"  p99 {r['p99_ms']:.3f}  max {r['max_ms']:.1f}  total {r['total_s']:.2f} s"
            f" (CPU {r['cpu_s']:.2f} s)"
            f"  clusters {r['clusters']:.0f}  queries {r['queries']:.0f}"
            f"  RSS growth {r['rss_growth_bytes'] / mib:.0f} MiB"
            f" ({r['rss_growth_over_raw']:.2f}× raw)  peak RSS {r['peak_rss_bytes'] / mib:.0f} MiB"
        )
        if "answer_mean_ms" in r:
            print(
                f"         answers: mean {r['answer_mean_ms']:.3f} ms  p99 {r['answer_p99_ms']:.3f}"
            )
        for k in ("first_5000_s", "first_20000_s"):
            if k in r:
                print(f"         {k} = {r[k]:.2f} s")
    if "numpy" in results:
        a, b = results["numba"], results["numpy"]
        print(f"  speed-up numba / numpy (mean per insertion): {b['mean_ms'] / a['mean_ms']:.1f}×")
    if args.json:
        args.json.write_text(
            json.dumps(
                {"args": vars(args) | {"json": str(args.json)}, "results": results},
                indent=2,
                default=str,
            )
        )


if __name__ == "__main__":
    main()

"""Cost per signal of Batch-OMP: numba (serial, parallel) against scikit-learn.

    python benchmarks/omp.py
    python benchmarks/omp.py --scale 0.2 --repeat 1 --json omp.json

The HMP coding problems, on a seeded random unit-norm dictionary and Gaussian
signals: 5×5 gray/depth patches (m = 25, K = 75, 5 atoms), 5×5 RGB/normal patches
(m = 75, K = 150, 5 atoms), layer 2 (m = 1200, K = 500 and m = 2400, K = 1000,
10 atoms). The Gram matrix is computed once outside the timings, as when one
dictionary codes many images. "total" is :func:`oscl_core.features.omp.batch_omp` (the
BLAS ``X D`` plus the OMP plus the dense output); "omp only" is
:func:`oscl_core.features.omp.omp_gram` given ``X D``; scikit-learn is
``orthogonal_mp_gram(G, Dᵀ Xᵀ)`` including that product. Each figure is the best
of ``--repeat`` runs, in µs per signal. Serial and scikit-learn cases run first,
the parallel ones last, so that numba's spinning threads never sit beside a BLAS
call being timed. ``--json FILE`` writes the same figures.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sklearn.linear_model import orthogonal_mp_gram

from oscl_core.features.omp import batch_omp, omp_gram
from oscl_core.features.omp import warm_up as omp_warm_up

# name, m, K, n_nonzero, signals for numba, signals for scikit-learn
CASES = [
    ("5x5 gray/depth", 25, 75, 5, 50_000, 2_000),
    ("5x5 RGB/normal", 75, 150, 5, 50_000, 2_000),
    ("layer 2 gray/depth", 1200, 500, 10, 4_000, 200),
    ("layer 2 RGB/normal", 2400, 1000, 10, 2_000, 100),
]


def best_us(fn: Callable[[], Any], n: int, repeat: int) -> float:
    best = np.inf
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return float(best / n * 1e6)


def sklearn_omp(G: np.ndarray, D: np.ndarray, X: np.ndarray, k: int) -> np.ndarray:
    codes: np.ndarray = orthogonal_mp_gram(G, D.T @ X.T, n_nonzero_coefs=k)
    return codes


def problem(m: int, K: int, n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    D = rng.normal(size=(m, K))
    D /= np.linalg.norm(D, axis=0)
    X = rng.normal(size=(n, m))
    return D, X, D.T @ D


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--scale", type=float, default=1.0, help="multiply every signal count")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, help="write the figures to this file")
    args = p.parse_args()
    omp_warm_up()

    results: dict[str, dict[str, float]] = {}
    problems = {}
    for name, m, K, k, n_numba, n_sk in CASES:
        n_numba = max(1, int(n_numba * args.scale))
        n_sk = max(1, int(n_sk * args.scale))
        D, X, G = problem(m, K, n_numba, args.seed)
        XD = X @ D
        problems[name] = (D, X, G, XD, k)
        r = results[name] = {"m": m, "K": K, "n_nonzero": k, "signals": n_numba}
        r["numba_serial_us"] = best_us(partial(batch_omp, D, X, k, gram=G), n_numba, args.repeat)
        r["numba_serial_omp_only_us"] = best_us(partial(omp_gram, G, XD, k), n_numba, args.repeat)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # premature stops, if any
            r["sklearn_us"] = best_us(partial(sklearn_omp, G, D, X[:n_sk], k), n_sk, args.repeat)
        r["sklearn_signals"] = n_sk
    for name, (D, X, G, XD, k) in problems.items():
        r = results[name]
        n = X.shape[0]
        r["numba_parallel_omp_only_us"] = best_us(
            partial(omp_gram, G, XD, k, parallel=True), n, args.repeat
        )
        r["numba_parallel_us"] = best_us(
            partial(batch_omp, D, X, k, gram=G, parallel=True), n, args.repeat
        )

    print(f"µs per signal (best of {args.repeat})")
    head = f"{'case':<20} {'m':>5} {'K':>5} {'k':>3}"
    print(f"{head}  {'serial':>14} {'parallel':>14} {'scikit-learn':>12}  {'sk/serial':>9}")
    print(f"{'':<36}  {'total (omp)':>14} {'total (omp)':>14}")
    for name, r in results.items():
        ser = f"{r['numba_serial_us']:.2f} ({r['numba_serial_omp_only_us']:.2f})"
        par = f"{r['numba_parallel_us']:.2f} ({r['numba_parallel_omp_only_us']:.2f})"
        ratio = r["sklearn_us"] / r["numba_serial_us"]
        print(
            f"{name:<20} {r['m']:>5.0f} {r['K']:>5.0f} {r['n_nonzero']:>3.0f}  "
            f"{ser:>14} {par:>14} {r['sklearn_us']:>12.1f}  {ratio:>8.0f}×"
        )
    if args.json:
        args.json.write_text(
            json.dumps(
                {"args": vars(args) | {"json": str(args.json)}, "results": results}, indent=2
            )
        )


if __name__ == "__main__":
    main()

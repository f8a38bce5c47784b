"""The paper's kernel analysis (Sec. VI-A, Fig. 4): within- vs between-class similarity.

On a seeded sample of the data, every vector is L2-normalised (as the authors'
analysis did) and, for each kernel, the average similarity of every pair of
classes is computed: the diagonal averages all pairs of distinct samples of one
class, an off-diagonal entry all pairs across the two classes. A kernel suits
the clusterer when each class is more similar to itself than to any other
class; the report gives, per kernel, the fraction of classes for which that holds.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..cluster.kernels import Kernel
from .datasets import Dataset

__all__ = ["KernelReport", "class_similarity", "similarity_analysis", "write_similarity"]


@dataclass(frozen=True)
class KernelReport:
    kernel: str
    classes: list[str]
    matrix: NDArray[np.float64]  # (K, K) class-average similarity
    counts: NDArray[np.int64]

    @property
    def within(self) -> NDArray[np.float64]:
        return np.diag(self.matrix).copy()

    @property
    def self_best(self) -> NDArray[np.bool_]:
        """True for a class whose within-class average beats every other class in its row."""
        off = self.matrix.copy()
        np.fill_diagonal(off, -np.inf)
        best: NDArray[np.bool_] = self.within > off.max(axis=1)
        return best

    @property
    def fraction_self_best(self) -> float:
        valid = self.counts >= 2
        return float(self.self_best[valid].mean()) if valid.any() else float("nan")


def class_similarity(
    X: NDArray[Any], y: NDArray[Any], kernel: Kernel
) -> tuple[list[str], NDArray[np.float64], NDArray[np.int64]]:
    """Class-average similarity matrix of ``X`` under ``kernel`` (self-pairs excluded)."""
    classes, inv = np.unique(np.asarray(y).astype(str), return_inverse=True)
    n, k = X.shape[0], classes.shape[0]
    onehot = np.zeros((n, k))
    onehot[np.arange(n), inv] = 1.0
    sums = np.zeros((n, k))
    for i in range(n):
        s = kernel.similarity(X[i], X)
        s[i] = 0.0  # a sample is not compared with itself
        sums[i] = s @ onehot
    total = onehot.T @ sums
    counts = onehot.sum(axis=0).astype(np.int64)
    pairs = np.outer(counts, counts).astype(np.float64)
    np.fill_diagonal(pairs, counts * (counts - 1))
    with np.errstate(invalid="ignore", divide="ignore"):
        matrix = np.where(pairs > 0, total / np.where(pairs > 0, pairs, 1.0), np.nan)
    return classes.tolist(), matrix, counts


def similarity_analysis(
    data: Dataset, kernels: dict[str, Kernel], sample: int = 2000, seed: int = 0
) -> list[KernelReport]:
    """Run the analysis for each kernel on the same seeded sample."""
    rng = np.random.default_rng(seed)
    n = len(data)
    idx = np.sort(rng.choice(n, size=min(sample, n), replace=False))
    X = data.X[idx].astype(np.float64)
    norms = np.linalg.norm(X, axis=1, keepdims=True)
    X = np.divide(X, norms, out=np.zeros_like(X), where=norms > 0)
    reports = []
    for name, kernel in kernels.items():
        classes, matrix, counts = class_similarity(X, data.y[idx], kernel)
        reports.append(KernelReport(name, classes, matrix, counts))
    return reports


def write_similarity(
    reports: list[KernelReport], out: str | Path, meta: dict[str, Any]
) -> list[Path]:
    """Write the per-kernel matrices, the table, ``summary.json`` and ``fig4.png``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    for r in reports:
        p = out / f"similarity_{r.kernel}.csv"
        with p.open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["class", *r.classes])
            for c, row in zip(r.classes, r.matrix, strict=True):
                w.writerow([c, *(f"{v:.6g}" for v in row)])
        paths.append(p)
    p = out / "similarity_table.csv"
    with p.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["kernel", "class", "n", "within", "between_mean", "between_max", "self_best"])
        for r in reports:
            off = r.matrix.copy()
            np.fill_diagonal(off, np.nan)
            for j, c in enumerate(r.classes):
                row = off[j]
                finite = row[np.isfinite(row)]
                w.writerow(
                    [
                        r.kernel,
                        c,
                        int(r.counts[j]),
                        f"{r.within[j]:.6g}",
                        f"{finite.mean():.6g}" if finite.size else "",
                        f"{finite.max():.6g}" if finite.size else "",
                        int(r.self_best[j]),
                    ]
                )
    paths.append(p)
    summary = {
        **meta,
        "kernels": {
            r.kernel: {
                "fraction_self_best": r.fraction_self_best,
                "within_mean": float(np.nanmean(r.within)),
            }
            for r in reports
        },
    }
    p = out / "summary.json"
    p.write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n")
    paths.append(p)
    paths.append(_plot(reports, out / "fig4.png"))
    return paths


def _plot(reports: list[KernelReport], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(reports), 1, figsize=(8, 2.8 * len(reports)), squeeze=False)
    for ax, r in zip(axes[:, 0], reports, strict=True):
        k = len(r.classes)
        xs = np.arange(k)
        for j in range(k):
            others = np.delete(r.matrix[j], j)
            ax.scatter(
                np.full(others.shape, j), others, s=9, c=np.delete(xs, j), cmap="viridis", alpha=0.6
            )
        ax.plot(xs, r.within, "-", color="#c0392b", lw=1)
        ax.scatter(
            xs, r.within, s=22, facecolors="none", edgecolors="#1f5fbf", label="within class"
        )
        ax.set(
            title=f"{r.kernel}: within-class best for {r.fraction_self_best:.0%} of classes",
            ylabel="average similarity",
        )
        ax.set_xticks(xs, r.classes, rotation=90 if k > 12 else 0, fontsize=7 if k > 12 else 9)
        ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path

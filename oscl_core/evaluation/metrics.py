"""Evaluation of a partition and of a labelling loop (REFERENCE.md §1.7, §6).

* :func:`transductive_accuracy` — the paper's accuracy ("Hquery accuracy" of the
  C++): each vertex is predicted with the ground-truth label of its *current*
  center, centers count as correct; re-derived from the current partition, so a
  satellite that moves changes its prediction retroactively.
* :func:`prequential_accuracy` — the label a robot got back at insertion time,
  compared with the truth (an unanswered ``pending`` counts as wrong).
* homogeneity, completeness and V-measure (β = 1) — scikit-learn's, on the
  partition defined by the centers.
* :func:`clusters_per_vertex` (the green curve of the paper's Fig. 5) and
  :func:`timing_summary` of per-insertion times.

Example
-------
>>> import numpy as np
>>> transductive_accuracy(np.array([0, 0, 0, 3]), np.array(["a", "a", "b", "b"]))
0.75
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray
from sklearn.metrics import homogeneity_completeness_v_measure

from ..exceptions import DimensionMismatchError

__all__ = [
    "accuracy",
    "cluster_quality",
    "clusters_per_vertex",
    "prequential_accuracy",
    "timing_summary",
    "transductive_accuracy",
]


def _members(partition: NDArray[np.int64]) -> NDArray[np.bool_]:
    """Vertices that belong to a cluster (OSC deletion leaves −1)."""
    return np.asarray(partition) >= 0


def transductive_accuracy(partition: NDArray[np.int64], truth: NDArray[Any]) -> float:
    """(centers + satellites whose truth equals their center's truth) / n."""
    part = np.asarray(partition)
    y = np.asarray(truth)
    if part.shape != y.shape:
        raise DimensionMismatchError(f"partition {part.shape} and truth {y.shape} differ")
    keep = _members(part)
    if not keep.any():
        return float("nan")
    return float(np.mean(y[keep] == y[part[keep]]))


def accuracy(predicted: NDArray[Any], truth: NDArray[Any]) -> float:
    """Fraction of equal entries; a missing prediction (None) is wrong."""
    p = np.asarray(predicted, dtype=object)
    y = np.asarray(truth, dtype=object)
    if p.shape != y.shape:
        raise DimensionMismatchError(f"predictions {p.shape} and truth {y.shape} differ")
    return float(np.mean(p == y)) if p.size else float("nan")


def prequential_accuracy(at_insertion: NDArray[Any], truth: NDArray[Any]) -> float:
    """Accuracy of the labels returned at insertion time (None = pending = wrong)."""
    return accuracy(at_insertion, truth)


def cluster_quality(partition: NDArray[np.int64], truth: NDArray[Any]) -> dict[str, float]:
    """Homogeneity, completeness and V₁ of the center partition (scikit-learn)."""
    part = np.asarray(partition)
    keep = _members(part)
    h, c, v = homogeneity_completeness_v_measure(np.asarray(truth)[keep], part[keep])
    return {"homogeneity": float(h), "completeness": float(c), "v_measure": float(v)}


def clusters_per_vertex(partition: NDArray[np.int64]) -> float:
    part = np.asarray(partition)
    keep = _members(part)
    n = int(keep.sum())
    return float(np.sum(part[keep] == np.flatnonzero(keep)) / n) if n else float("nan")


def timing_summary(seconds: NDArray[np.floating[Any]]) -> dict[str, float]:
    """mean / p50 / p99 / max of per-insertion times, in milliseconds, and the total in s."""
    t = np.asarray(seconds, dtype=np.float64)
    if t.size == 0:
        return {"mean_ms": 0.0, "p50_ms": 0.0, "p99_ms": 0.0, "max_ms": 0.0, "total_s": 0.0}
    ms = t * 1e3
    return {
        "mean_ms": float(ms.mean()),
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(ms.max()),
        "total_s": float(t.sum()),
    }

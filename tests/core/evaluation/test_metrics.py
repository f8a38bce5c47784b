from __future__ import annotations

import numpy as np
import pytest
from sklearn.metrics import v_measure_score

from oscl_core.evaluation.metrics import (
    cluster_quality,
    clusters_per_vertex,
    prequential_accuracy,
    timing_summary,
    transductive_accuracy,
)


def test_transductive_accuracy_counts_centers_as_correct() -> None:
    part = np.array([0, 0, 0, 3, 3, -1])  # −1: a deleted OSC vertex, not counted
    y = np.array(["a", "a", "b", "b", "a", "a"])
    assert transductive_accuracy(part, y) == pytest.approx(3 / 5)


def test_cluster_quality_is_scikit_learns_on_the_partition() -> None:
    rng = np.random.default_rng(0)
    part = rng.integers(0, 5, 200)
    y = rng.integers(0, 3, 200)
    q = cluster_quality(part, y)
    assert q["v_measure"] == pytest.approx(v_measure_score(y, part))
    assert cluster_quality(np.arange(4), np.array([0, 0, 1, 1]))["homogeneity"] == pytest.approx(
        1.0
    )


def test_prequential_counts_pending_as_wrong() -> None:
    got = np.array(["a", None, "b", "b"], dtype=object)
    assert prequential_accuracy(got, np.array(["a", "a", "b", "a"])) == 0.5


def test_clusters_per_vertex_and_timing() -> None:
    assert clusters_per_vertex(np.array([0, 0, 2, 2, 2])) == pytest.approx(2 / 5)
    t = timing_summary(np.array([0.001, 0.002, 0.003, 0.010]))
    assert t["max_ms"] == pytest.approx(10.0)
    assert t["total_s"] == pytest.approx(0.016)
    assert t["p50_ms"] == pytest.approx(2.5)
    assert t["mean_ms"] == pytest.approx(4.0)

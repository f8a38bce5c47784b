"""The authors' C++ on fixed streams (shared/conformance): exact partitions."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.metrics import adjusted_rand_score

from oscl_core import ExemplarClusterer, OnlineStarClustering
from oscl_core.evaluation.metrics import cluster_quality, transductive_accuracy
from tests.conftest import conformance_stream

CASES = [("toy2d", [250], 0.2), ("stream_d100", [1000, 2000, 5000], 0.009)]
# Runs on 5,000 objects left to the whole suite (marked slow; ~10-25 s each): the baseline,
# and the exemplar method without pruning (pruning never changes the graph: test_properties).
OSC_CASES = [CASES[0], pytest.param(*CASES[1], marks=pytest.mark.slow)]
EXEMPLAR_CASES = [
    (*CASES[0], True),
    (*CASES[0], False),
    (*CASES[1], True),
    pytest.param(*CASES[1], False, marks=pytest.mark.slow),
]
# Cluster counts, label queries, accuracy and V-measure the C++ printed (conformance/README.md).
PRINTED = {
    ("stream_d100", "nn", 1000): (118, 199, 1.000, 0.654),
    ("stream_d100", "nn", 2000): (136, 259, 1.000, 0.642),
    ("stream_d100", "nn", 5000): (186, 362, 1.000, 0.614),
    ("stream_d100", "osc", 1000): (78, 259, 0.670, 0.525),
    ("stream_d100", "osc", 2000): (108, 490, 0.678, 0.536),
    ("stream_d100", "osc", 5000): (142, 953, 0.601, 0.493),
    ("toy2d", "nn", 250): (81, 94, 1.000, 0.486),
    ("toy2d", "osc", 250): (24, 62, 1.000, 0.796),
}


@pytest.mark.parametrize(("name", "checkpoints", "theta", "prune"), EXEMPLAR_CASES)
def test_exemplar_reproduces_every_cpp_partition(
    name: str, checkpoints: list[int], theta: float, prune: bool
) -> None:
    z = conformance_stream(name)
    oc = ExemplarClusterer(dtype="float64", xi=0.0, prune=prune)
    for i, x in enumerate(z["X"]):
        oc.insert(x)
        if i + 1 in checkpoints:
            np.testing.assert_array_equal(oc.partition(), z[f"nn_center_{i + 1}"])
            clusters, queries, acc, v = PRINTED[(name, "nn", i + 1)]
            assert len(oc.centers()) == clusters
            assert oc.n_queries == queries
            y = z["y"][: i + 1]
            assert transductive_accuracy(oc.partition(), y) == pytest.approx(acc, abs=5.01e-4)
            assert cluster_quality(oc.partition(), y)["v_measure"] == pytest.approx(v, abs=5.01e-4)


@pytest.mark.parametrize(("name", "checkpoints", "theta"), OSC_CASES)
def test_online_star_clustering_matches_the_cpp(
    name: str, checkpoints: list[int], theta: float
) -> None:
    # The heap reproduces libstdc++'s order of equal degrees, so the match is exact
    # (the README only asks for agreement; we report ARI = 1 and assert it).
    z = conformance_stream(name)
    osc = OnlineStarClustering(theta=theta, dtype="float64", xi=0.0)
    for i, x in enumerate(z["X"]):
        osc.insert(x)
        if i + 1 in checkpoints:
            ref = z[f"osc_center_{i + 1}"]
            assert adjusted_rand_score(ref, osc.partition()) == 1.0
            np.testing.assert_array_equal(osc.partition(), ref)
            clusters, queries, acc, v = PRINTED[(name, "osc", i + 1)]
            assert len(osc.centers()) == clusters
            assert osc.n_queries == queries
            y = z["y"][: i + 1]
            assert transductive_accuracy(osc.partition(), y) == pytest.approx(acc, abs=5.01e-4)
            # Same partition, yet at N = 5000 scikit-learn gives V = 0.49245 where the C++
            # printed 0.493: within 1e-3, the C++'s own rounding of its log-based sums.
            assert cluster_quality(osc.partition(), y)["v_measure"] == pytest.approx(v, abs=1e-3)


def test_float32_with_default_xi_stays_close_to_the_cpp() -> None:
    z = conformance_stream("stream_d100")
    oc = ExemplarClusterer()  # float32, ξ = 1e-6: the service's defaults
    for x in z["X"][:2000]:
        oc.insert(x)
    assert adjusted_rand_score(z["nn_center_2000"], oc.partition()) > 0.99

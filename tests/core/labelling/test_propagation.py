from __future__ import annotations

import warnings

import numpy as np
import pytest
import scipy.sparse as sp

from oscl_core import ConvergenceWarning, LabelPropagation, affinity_from_edges
from oscl_core.exceptions import DimensionMismatchError, InvalidInputError, InvalidParameterError


def random_graph(rng: np.random.Generator, n: int, m: int) -> sp.csr_matrix:
    return affinity_from_edges(n, rng.integers(0, n, m), rng.integers(0, n, m), rng.random(m))


@pytest.mark.parametrize("targets", ["one-hot", "signed"])
@pytest.mark.parametrize("seed", range(5))
def test_jacobi_iteration_converges_to_the_direct_solve(targets: str, seed: int) -> None:
    rng = np.random.default_rng(seed)
    W = random_graph(rng, 40, 120)
    labelled = rng.choice(40, size=6, replace=False)
    classes = rng.integers(0, 3, size=6)
    lp = LabelPropagation(alpha=0.3, epsilon=0.1, tol=1e-12, max_iter=100_000, targets=targets)
    Y = lp.fit(W, labelled, classes)
    np.testing.assert_allclose(Y, lp.solve(W, labelled, classes), atol=1e-9)
    assert lp.converged_


def test_update_rules_are_eqs_5_and_6_on_a_hand_graph() -> None:
    # Path 0 — 1 — 2 with unit weights; 0 labelled class 0. With α = 0.5, μ = 1:
    # fixed point of y0 = (y1 + 1)/(1 + 1 + ε), y1 = (y0 + y2)/(2 + ε), y2 = y1/(1 + ε).
    W = affinity_from_edges(3, np.array([0, 1]), np.array([1, 2]), np.array([1.0, 1.0]))
    eps = 0.5
    A = np.array([[2 + eps, -1, 0], [-1, 2 + eps, -1], [0, -1, 1 + eps]])
    expected = np.linalg.solve(A, [1.0, 0.0, 0.0])
    Y = LabelPropagation(alpha=0.5, epsilon=eps, tol=1e-14, max_iter=10_000).fit(
        W, np.array([0]), np.array([0])
    )
    np.testing.assert_allclose(Y[:, 0], expected, atol=1e-12)


def test_unreachable_vertices_get_no_label_and_ties_take_the_first_class() -> None:
    W = affinity_from_edges(4, np.array([0, 1]), np.array([1, 2]), np.array([1.0, 1.0]))
    pred = LabelPropagation().fit_predict(W, np.array([0, 2]), np.array([1, 0]))
    assert pred.tolist() == [1, 0, 0, -1]  # 1 is equidistant: first maximum (class 0)


def test_non_convergence_warns() -> None:
    rng = np.random.default_rng(0)
    W = random_graph(rng, 30, 90)
    with pytest.warns(ConvergenceWarning, match="did not converge in 2 iterations"):
        LabelPropagation(max_iter=2, tol=1e-15).fit(W, np.array([0]), np.array([0]))


def test_converging_run_does_not_warn() -> None:
    W = affinity_from_edges(2, np.array([0]), np.array([1]), np.array([1.0]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        lp = LabelPropagation()
        lp.fit(W, np.array([0]), np.array([0]))
    assert lp.converged_
    assert 1 <= lp.n_iter_ < lp.max_iter


def test_affinity_is_symmetric_without_diagonal_and_caps_infinite_weights() -> None:
    W = affinity_from_edges(
        3, np.array([0, 1, 2]), np.array([1, 1, 0]), np.array([2.0, 5.0, np.inf])
    ).toarray()
    assert np.array_equal(W, W.T)
    assert np.all(np.diag(W) == 0)
    assert W[0, 2] == 2.0  # +inf (duplicates, ξ = 0) replaced by the largest finite weight


def test_bad_inputs_are_refused() -> None:
    W = affinity_from_edges(3, np.array([0]), np.array([1]), np.array([1.0]))
    lp = LabelPropagation()
    with pytest.raises(DimensionMismatchError):
        lp.fit(sp.csr_matrix((2, 3)), np.array([0]), np.array([0]))
    with pytest.raises(InvalidInputError):
        lp.fit(W, np.array([5]), np.array([0]))
    with pytest.raises(InvalidInputError):
        lp.fit(-W, np.array([0]), np.array([0]))
    with pytest.raises(InvalidParameterError):
        LabelPropagation(alpha=1.0)

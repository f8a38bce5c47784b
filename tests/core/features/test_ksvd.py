from __future__ import annotations

import numpy as np
import pytest

from oscl_core.exceptions import (
    DimensionMismatchError,
    InvalidInputError,
    InvalidParameterError,
    NonFiniteInputError,
)
from oscl_core.features.ksvd import KSVDProgress, learn_dictionary
from oscl_core.features.omp import batch_omp


def planted(seed: int, N: int = 2000) -> tuple[np.ndarray, np.ndarray]:
    """Signals of 3 atoms of a random unit-norm 20 × 30 dictionary, Gaussian weights, σ = 0.01."""
    rng = np.random.default_rng(seed)
    m, K, k = 20, 30, 3
    D0 = rng.normal(size=(m, K))
    D0 /= np.linalg.norm(D0, axis=0)
    C = np.zeros((N, K))
    for row in C:
        row[rng.choice(K, k, replace=False)] = rng.normal(size=k)
    return D0, C @ D0.T + 0.01 * rng.normal(size=(N, m))


def recovered(D0: np.ndarray, D: np.ndarray) -> float:
    """Fraction of the planted atoms matched by a learned atom with |cos| > 0.99."""
    return float((np.abs(D0.T @ D).max(axis=1) > 0.99).mean())


@pytest.fixture(scope="module")
def data() -> tuple[np.ndarray, np.ndarray]:
    return planted(2)


def test_recovers_the_planted_dictionary(data: tuple[np.ndarray, np.ndarray]) -> None:
    # K-SVD is a local method: single runs of this size recover 83–100 % of the
    # atoms (Aharon et al. report the same spread); three seeds average above 90 %.
    D0, X = data
    rates = [recovered(D0, learn_dictionary(X, 30, 3, n_iter=30, seed=s)) for s in range(3)]
    assert np.mean(rates) >= 0.9
    assert min(rates) >= 0.8


def test_exact_update_recovers_the_planted_dictionary(
    data: tuple[np.ndarray, np.ndarray],
) -> None:
    D0, X = data
    assert recovered(D0, learn_dictionary(X, 30, 3, n_iter=30, approximate=False)) >= 0.9


def test_representation_error_decreases(data: tuple[np.ndarray, np.ndarray]) -> None:
    D0, X = data
    log: list[KSVDProgress] = []
    D = learn_dictionary(X, 30, 3, n_iter=20, callback=log.append)
    assert [p.iteration for p in log] == list(range(1, 21))
    rmse = np.array([p.rmse for p in log])
    assert rmse[-1] < 0.3 * rmse[0]
    # Between replacements a sweep only lowers the error of the codes it starts from;
    # OMP's greedy re-coding could in principle raise it, but on this data the
    # error never rises.
    steady = np.array([p.n_replaced == 0 for p in log[1:]])
    assert (np.diff(rmse)[steady] <= 1e-12).all()
    # The final error is that of the planted dictionary (noise and OMP's own misses).
    C0 = batch_omp(D0, X, 3)
    assert rmse[-1] < 1.1 * np.sqrt(np.mean((X - C0 @ D0.T) ** 2))
    np.testing.assert_array_equal(log[-1].dictionary, D)
    assert not log[-1].dictionary.flags.writeable


def test_same_seed_same_dictionary_other_seed_other(data: tuple[np.ndarray, np.ndarray]) -> None:
    _, X = data
    a = learn_dictionary(X, 30, 3, n_iter=3, seed=7)
    b = learn_dictionary(X, 30, 3, n_iter=3, seed=7)
    c = learn_dictionary(X, 30, 3, n_iter=3, seed=8)
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)


@pytest.mark.parametrize("approximate", [True, False])
def test_atoms_are_unit_norm_and_zero_mean_with_remove_dc(
    approximate: bool, rng: np.random.Generator
) -> None:
    X = rng.random((600, 25)) + 0.5  # strong DC component in every signal
    D = learn_dictionary(X, 40, 4, n_iter=4, remove_dc=True, approximate=approximate)
    assert D.shape == (25, 40)
    assert D.dtype == np.float64
    np.testing.assert_allclose(np.linalg.norm(D, axis=0), 1.0, atol=1e-12)
    np.testing.assert_allclose(D.mean(axis=0), 0.0, atol=1e-12)
    plain = learn_dictionary(X, 40, 4, n_iter=4, approximate=approximate)
    np.testing.assert_allclose(np.linalg.norm(plain, axis=0), 1.0, atol=1e-12)
    assert np.abs(plain.mean(axis=0)).max() > 0.1


def test_float32_signals_and_an_initial_dictionary(data: tuple[np.ndarray, np.ndarray]) -> None:
    D0, X = data
    X32 = X.astype(np.float32)
    D = learn_dictionary(X32, 30, 3, n_iter=2, init=D0)
    assert D.dtype == np.float64
    # Started at the answer, K-SVD stays there.
    assert recovered(D0, D) == 1.0
    # n_iter = 0 returns the normalised initial dictionary.
    np.testing.assert_allclose(learn_dictionary(X32, 30, 3, n_iter=0, init=3.0 * D0), D0)


def test_unused_and_duplicated_atoms_are_replaced(data: tuple[np.ndarray, np.ndarray]) -> None:
    D0, X = data
    start = D0.copy()
    start[:, 5] = start[:, 4]  # a duplicate: one of the two never gets used
    start[:, 6] = -start[:, 7] + 1e-3 * np.ones(20)  # |cos| > 0.99 with atom 7
    log: list[KSVDProgress] = []
    D = learn_dictionary(X, 30, 3, n_iter=1, init=start, callback=log.append)
    assert log[0].n_replaced >= 2
    G = np.abs(D.T @ D - np.eye(30))
    assert G.max() <= 0.99


def test_input_is_not_modified(data: tuple[np.ndarray, np.ndarray]) -> None:
    _, X = data
    before = X.copy()
    learn_dictionary(X, 30, 3, n_iter=1, remove_dc=True)
    np.testing.assert_array_equal(X, before)


def test_bad_arguments_raise(rng: np.random.Generator) -> None:
    X = rng.normal(size=(50, 10))
    good = {"n_atoms": 20, "n_nonzero": 3}
    for bad in (
        {"n_atoms": 0},
        {"n_atoms": 51},  # more atoms than signals to start from
        {"n_atoms": 2.5},
        {"n_nonzero": 0},
        {"n_nonzero": 21},
        {"n_iter": -1},
        {"seed": -3},
        {"seed": 1.5},
        {"init": "random"},
        {"approximate": "yes"},
        {"remove_dc": 1},
    ):
        with pytest.raises(InvalidParameterError):
            learn_dictionary(X, **{**good, **bad})  # type: ignore[arg-type]
    with pytest.raises(DimensionMismatchError):
        learn_dictionary(X[0], 20, 3)
    with pytest.raises(DimensionMismatchError):
        learn_dictionary(X, 20, 3, init=np.ones((10, 19)))
    nan = X.copy()
    nan[0, 0] = np.nan
    with pytest.raises(NonFiniteInputError):
        learn_dictionary(nan, 20, 3)
    with pytest.raises(InvalidInputError):
        learn_dictionary(np.zeros((50, 10)), 20, 3)  # no nonzero signal to start from

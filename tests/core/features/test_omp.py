from __future__ import annotations

import json
import subprocess
import sys
import warnings

import numpy as np
import pytest
from sklearn.linear_model import orthogonal_mp_gram
from threadpoolctl import threadpool_limits

from oscl_core.exceptions import (
    DimensionMismatchError,
    InvalidInputError,
    InvalidParameterError,
    NonFiniteInputError,
)
from oscl_core.features.omp import SparseCodes, batch_omp, omp_gram, sparse_code


def unit_dictionary(rng: np.random.Generator, m: int, K: int) -> np.ndarray:
    D = rng.normal(size=(m, K))
    D /= np.linalg.norm(D, axis=0)
    return D


def sklearn_codes(D: np.ndarray, X: np.ndarray, k: int) -> np.ndarray:
    codes: np.ndarray = orthogonal_mp_gram(D.T @ D, D.T @ X.T, n_nonzero_coefs=k).T
    return codes


@pytest.mark.parametrize(("m", "K", "k", "N"), [(25, 75, 5, 300), (1200, 500, 10, 8)])
def test_matches_scikit_learn_on_generic_signals(
    m: int, K: int, k: int, N: int, rng: np.random.Generator
) -> None:
    D = unit_dictionary(rng, m, K)
    X = rng.normal(size=(N, m))
    ours = batch_omp(D, X, k)
    ref = sklearn_codes(D, X, k)
    assert ours.shape == (N, K)
    assert ours.dtype == np.float64
    np.testing.assert_array_equal(ours != 0, ref != 0)
    assert ((ours != 0).sum(axis=1) == k).all()
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-8)


def test_support_lists_atoms_in_selection_order(rng: np.random.Generator) -> None:
    D = unit_dictionary(rng, 25, 75)
    X = rng.normal(size=(50, 25))
    codes = sparse_code(D, X, 5)
    # OMP's first pick is the atom most correlated with the signal.
    np.testing.assert_array_equal(codes.support[:, 0], np.abs(X @ D).argmax(axis=1))
    np.testing.assert_array_equal(codes.to_dense(75), batch_omp(D, X, 5))


def test_planted_sparse_signals_are_recovered_exactly(rng: np.random.Generator) -> None:
    m, K, k, N = 64, 128, 4, 200
    D = unit_dictionary(rng, m, K)
    truth = np.zeros((N, K))
    for row in truth:
        row[rng.choice(K, k, replace=False)] = rng.uniform(1.0, 2.0, k) * rng.choice([-1, 1], k)
    codes = batch_omp(D, truth @ D.T, k)
    np.testing.assert_array_equal(codes != 0, truth != 0)
    np.testing.assert_allclose(codes, truth, atol=1e-10)


def test_stops_early_once_the_signal_is_represented(rng: np.random.Generator) -> None:
    D = unit_dictionary(rng, 25, 75)
    x = 2.0 * D[:, 3] - 0.5 * D[:, 40]
    codes = sparse_code(D, x[None, :], 5)
    # After two atoms the residual vanishes: |α|² < 1e-14 ends the code there.
    assert sorted(codes.support[0, :2]) == [3, 40]
    np.testing.assert_array_equal(codes.support[0, 2:], [-1, -1, -1])
    np.testing.assert_array_equal(codes.coef[0, 2:], [0.0, 0.0, 0.0])
    np.testing.assert_allclose(batch_omp(D, x[None, :], 5)[0, [3, 40]], [2.0, -0.5], atol=1e-12)


def test_stops_on_a_singular_cholesky_update_like_the_authors() -> None:
    # d1 is within 5e-8 rad of d0: after d1 is picked, d0 still correlates with the
    # residual (α² ≈ 2.5e-13 > 1e-14) but 1 − ‖w‖² ≈ 2.5e-15 ≤ 1e-14, so the authors'
    # OMP stops with one atom. (scikit-learn's threshold is 2.2e-16: it adds d0 and
    # returns two coefficients of about ±2e8.)
    d1 = np.array([1.0, 5e-8, 0.0])
    D = np.stack([np.array([1.0, 0.0, 0.0]), d1 / np.linalg.norm(d1)], axis=1)
    codes = sparse_code(D, np.array([[2.0, 10.0, 0.0]]), 2)
    np.testing.assert_array_equal(codes.support, [[1, -1]])
    np.testing.assert_allclose(codes.coef[0, 0], 2.0 + 10.0 * 5e-8, rtol=1e-12)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        ref = sklearn_codes(D, np.array([[2.0, 10.0, 0.0]]), 2)
    assert np.abs(ref).max() > 1e6


def test_zero_signals_get_zero_codes(rng: np.random.Generator) -> None:
    D = unit_dictionary(rng, 25, 75)
    X = rng.normal(size=(3, 25))
    X[1] = 0.0
    codes = batch_omp(D, X, 5)
    assert not codes[1].any()
    assert (codes[[0, 2]] != 0).sum() == 10


def test_float32_in_float32_out(rng: np.random.Generator) -> None:
    D = unit_dictionary(rng, 25, 75)
    X = rng.normal(size=(40, 25)).astype(np.float32)
    c32 = batch_omp(D.astype(np.float32), X, 5)
    assert c32.dtype == np.float32
    # The computation is float64 either way: only the float32 dictionary differs.
    c64 = batch_omp(D, X.astype(np.float64), 5)
    np.testing.assert_array_equal(c32 != 0, c64 != 0)
    np.testing.assert_allclose(c32, c64, rtol=0, atol=1e-5)


def test_serial_and_parallel_agree_bit_for_bit(rng: np.random.Generator) -> None:
    D = unit_dictionary(rng, 25, 75)
    X = rng.normal(size=(1000, 25))  # many blocks of the parallel loop, one partial
    np.testing.assert_array_equal(batch_omp(D, X, 5), batch_omp(D, X, 5, parallel=True))


def test_chunks_and_a_given_gram_change_nothing(
    rng: np.random.Generator, monkeypatch: pytest.MonkeyPatch
) -> None:
    D = unit_dictionary(rng, 25, 75)
    X = rng.normal(size=(500, 25))
    whole = sparse_code(D, X, 5)
    with threadpool_limits(1):
        whole_one_thread = batch_omp(D, X, 5)
    monkeypatch.setattr("oscl_core.features.omp._CHUNK_VALUES", 75 * 64)
    # Multithreaded OpenBLAS splits a product by its shape, so Dᵀx of a row can round
    # differently in a 64-row chunk than in one 500-row call: same atoms, ulps apart.
    chunked = sparse_code(D, X, 5, gram=D.T @ D)
    np.testing.assert_array_equal(chunked.support, whole.support)
    np.testing.assert_allclose(chunked.coef, whole.coef, rtol=1e-13, atol=1e-15)
    # On one BLAS thread (as feature workers run) every row is computed alike: bit-equal.
    with threadpool_limits(1):
        np.testing.assert_array_equal(batch_omp(D, X, 5, gram=D.T @ D), whole_one_thread)


def test_omp_gram_is_the_same_computation(rng: np.random.Generator) -> None:
    D = unit_dictionary(rng, 25, 75)
    X = rng.normal(size=(20, 25))
    low = omp_gram(D.T @ D, X @ D, 5)
    assert isinstance(low, SparseCodes)
    assert low.support.shape == low.coef.shape == (20, 5)
    np.testing.assert_array_equal(low.to_dense(75), batch_omp(D, X, 5))


@pytest.mark.parametrize(("m", "K", "k", "N"), [(25, 75, 5, 400), (2400, 1000, 10, 40)])
def test_float32_working_precision_picks_the_float64_atoms(
    m: int, K: int, k: int, N: int, rng: np.random.Generator
) -> None:
    # omp_gram updates the correlations in the dtype of DtX: float32 here.
    D = unit_dictionary(rng, m, K)
    X = rng.normal(size=(N, m))
    G, C = D.T @ D, X @ D
    ref = omp_gram(G, C, k)
    low = omp_gram(G.astype(np.float32), C.astype(np.float32), k)
    assert low.coef.dtype == np.float64
    # Generic signals have no near-ties, so the same atoms in the same order; the
    # coefficients differ by float32's rounding of the correlations.
    np.testing.assert_array_equal(low.support, ref.support)
    np.testing.assert_allclose(low.coef, ref.coef, rtol=1e-4, atol=1e-5)
    # a float64 Gram matrix is converted to the working precision, not the reverse
    same = omp_gram(G, C.astype(np.float32), k)
    np.testing.assert_array_equal(same.coef, low.coef)
    np.testing.assert_array_equal(
        omp_gram(G.astype(np.float32), C.astype(np.float32), k, parallel=True).coef, low.coef
    )


def test_float32_stops_once_the_signal_is_represented(rng: np.random.Generator) -> None:
    # In float32 the residual correlations never fall below 1e-7 (α² < 1e-14 would not
    # end the code): the relative floor must, or noise atoms get picked.
    D = unit_dictionary(rng, 25, 75)
    X = np.stack([200.0 * D[:, 3] + 150.0 * D[:, 10], 0.002 * D[:, 7] - 0.001 * D[:, 60]])
    G = (D.T @ D).astype(np.float32)
    codes = omp_gram(G, (X @ D).astype(np.float32), 5)
    np.testing.assert_array_equal(np.sort(codes.support[:, :2]), [[3, 10], [7, 60]])
    np.testing.assert_array_equal(codes.support[:, 2:], -1)
    np.testing.assert_allclose(codes.coef[0, :2], [200.0, 150.0], rtol=1e-5)
    np.testing.assert_allclose(codes.coef[1, :2], [0.002, -0.001], rtol=1e-4)


def test_ties_go_to_the_first_atom_of_largest_magnitude() -> None:
    # |α| = (1, 3, −3, 2): atoms 1 and 2 tie; the first wins (scikit-learn's argmax of |α|).
    D = np.eye(4)
    for dt in (np.float32, np.float64):
        codes = omp_gram(D.astype(dt), np.array([[1.0, 3.0, -3.0, 2.0]], dtype=dt), 1)
        np.testing.assert_array_equal(codes.support, [[1]])
        codes = omp_gram(D.astype(dt), np.array([[1.0, -3.0, 3.0, 2.0]], dtype=dt), 2)
        np.testing.assert_array_equal(codes.support, [[1, 2]])
        np.testing.assert_allclose(codes.coef, [[-3.0, 3.0]])


def test_no_signals_give_an_empty_code_matrix(rng: np.random.Generator) -> None:
    D = unit_dictionary(rng, 25, 75)
    assert batch_omp(D, np.empty((0, 25)), 5).shape == (0, 75)


def test_inputs_are_not_modified(rng: np.random.Generator) -> None:
    D = unit_dictionary(rng, 25, 75)
    X = rng.normal(size=(10, 25))
    D0, X0 = D.copy(), X.copy()
    batch_omp(D, X, 5)
    np.testing.assert_array_equal(D, D0)
    np.testing.assert_array_equal(X, X0)


def test_bad_inputs_raise(rng: np.random.Generator) -> None:
    D = unit_dictionary(rng, 25, 75)
    X = rng.normal(size=(4, 25))
    with pytest.raises(DimensionMismatchError):
        batch_omp(D, X[:, :24], 5)
    with pytest.raises(DimensionMismatchError):
        batch_omp(D, X[0], 5)
    with pytest.raises(DimensionMismatchError):
        batch_omp(D[:, 0], X, 5)
    with pytest.raises(DimensionMismatchError):
        batch_omp(D, X, 5, gram=np.eye(74))
    bad = X.copy()
    bad[2, 3] = np.nan
    with pytest.raises(NonFiniteInputError):
        batch_omp(D, bad, 5)
    badD = D.copy()
    badD[0, 0] = np.inf
    with pytest.raises(NonFiniteInputError):
        batch_omp(badD, X, 5)
    with pytest.raises(InvalidInputError, match="unit L2 norm"):
        batch_omp(2.0 * D, X, 5)
    with pytest.raises(InvalidInputError):
        batch_omp(D, X.astype(str), 5)
    for k in (0, -1, 76, 2.5, True, "5"):
        with pytest.raises(InvalidParameterError):
            batch_omp(D, X, k)  # type: ignore[arg-type]
    with pytest.raises(DimensionMismatchError):
        omp_gram(D.T @ D, X @ D[:, :70], 5)


def test_warm_up_compiles_both_precisions_serial_and_parallel() -> None:
    # In a fresh interpreter: in this one other tests may have compiled the kernels already.
    probe = """
import json
from oscl_core.features import omp
def dtypes(kernel):  # of DtX, the second argument
    return sorted(str(sig[1].dtype) for sig in kernel.signatures)
before = [dtypes(omp._omp_serial), dtypes(omp._omp_parallel)]
omp.warm_up()
print(json.dumps([before, [dtypes(omp._omp_serial), dtypes(omp._omp_parallel)]]))
"""
    done = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, check=True, timeout=300
    )
    before, after = json.loads(done.stdout)
    assert before == [[], []]
    assert after == [["float32", "float64"]] * 2

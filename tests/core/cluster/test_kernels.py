from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from oscl_core import Cosine, DimensionMismatchError, Gaussian, InverseCityBlock, make_kernel
from oscl_core.exceptions import InvalidParameterError


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("name", ["icb", "gaussian", "cosine"])
def test_fused_kernels_match_plain_numpy(name: str, dtype: type, rng: np.random.Generator) -> None:
    X = rng.normal(size=(300, 257)).astype(dtype)
    x = rng.normal(size=257).astype(dtype)
    rows = rng.choice(300, size=40, replace=False)
    fast, ref = make_kernel(name, sigma=8.0), make_kernel(name, sigma=8.0, backend="numpy")
    for r in (None, rows):
        np.testing.assert_allclose(fast.similarity(x, X, r), ref.similarity(x, X, r), rtol=1e-9)


def test_parallel_and_serial_paths_agree_bit_for_bit(rng: np.random.Generator) -> None:
    X = rng.random((2000, 300), dtype=np.float32)
    x = X[7].copy()
    k = InverseCityBlock(xi=0.0)
    everything = k.l1(x, X)  # parallel path (2000 × 300 > threshold)
    one_by_one = np.array([k.l1(x, X, np.array([i]))[0] for i in range(0, 2000, 97)])
    assert np.array_equal(everything[::97], one_by_one)


@pytest.mark.parametrize("name", ["icb", "gaussian", "cosine"])
def test_kernels_are_symmetric_bit_for_bit(name: str, rng: np.random.Generator) -> None:
    # A satellite's stored similarity is measured from either end; both must agree exactly.
    X = rng.random((50, 1000), dtype=np.float32)
    k = make_kernel(name)
    for a, b in [(0, 1), (3, 40), (17, 2)]:
        assert (
            k.dissimilarity(X[a], X, np.array([b]))[0] == k.dissimilarity(X[b], X, np.array([a]))[0]
        )


def test_inverse_city_block_hand_values() -> None:
    X = np.array([[0.0, 0.0], [1.0, -2.0], [0.5, 0.5]])
    x = np.zeros(2)
    np.testing.assert_array_equal(InverseCityBlock(xi=0.0).dissimilarity(x, X), [0.0, 3.0, 1.0])
    np.testing.assert_allclose(InverseCityBlock(xi=1.0).similarity(x, X), [1.0, 0.25, 0.5])
    assert InverseCityBlock(xi=0.0).similarity(x, X)[0] == np.inf  # identical vectors, ξ = 0


def test_gaussian_and_cosine_hand_values() -> None:
    X = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, 0.0]])
    x = np.array([1.0, 0.0])
    np.testing.assert_allclose(
        Gaussian(sigma=1.0).similarity(x, X), np.exp(-np.array([0.0, 2.0, 4.0, 1.0]) / 2.0)
    )
    np.testing.assert_allclose(Cosine().similarity(x, X), [1.0, 0.0, -1.0, 0.0])
    # δ = 1/s, and +inf where s ≤ 0
    np.testing.assert_array_equal(Cosine().dissimilarity(x, X), [1.0, np.inf, np.inf, np.inf])
    big = np.array([[1000.0, 0.0]])
    assert Gaussian(sigma=1.0).dissimilarity(np.zeros(2), big)[0] == np.inf  # no overflow error


def test_wrong_shapes_and_parameters_are_refused() -> None:
    with pytest.raises(DimensionMismatchError):
        InverseCityBlock().l1(np.zeros(3), np.zeros((4, 2)))
    with pytest.raises(InvalidParameterError):
        InverseCityBlock(xi=-1.0)
    with pytest.raises(InvalidParameterError):
        Gaussian(sigma=0.0)
    with pytest.raises(InvalidParameterError):
        make_kernel("hamming")


def test_warm_up_compiles_every_variant() -> None:
    # In a fresh interpreter: in this one other tests may have compiled the kernels already.
    probe = """
import json
from oscl_core.cluster import kernels
names = [f"_{m}_{p}" for m in ("l1", "sq", "cos") for p in ("serial", "parallel")]
def dtypes():  # of X, the first argument
    return [sorted(str(s[0].dtype) for s in getattr(kernels, n).signatures) for n in names]
before = dtypes()
kernels.warm_up()
print(json.dumps([before, dtypes()]))
"""
    done = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, check=True, timeout=300
    )
    before, after = json.loads(done.stdout)
    assert before == [[]] * 6
    assert after == [["float32", "float64"]] * 6


_CACHE_PROBE = """
import numba
from oscl_core.cluster import kernels
kernels.warm_up()
missed = sorted(
    name
    for name, fn in vars(kernels).items()
    if isinstance(fn, numba.core.registry.CPUDispatcher) and fn.stats.cache_misses
)
print(",".join(missed))
"""


@pytest.mark.slow
def test_a_second_process_loads_every_kernel_from_numbas_cache() -> None:
    # The first process may compile (a cold cache); the second must find every kernel
    # in the cache, or each start of the service and each feature process compiles
    # them again (a kernel numba cannot cache stably, such as a closure over another
    # jitted function, misses every time).
    for _ in range(2):
        out = subprocess.run(
            [sys.executable, "-c", _CACHE_PROBE], capture_output=True, text=True, check=True
        )
    assert out.stdout.strip() == "", f"compiled again in a new process: {out.stdout.strip()}"

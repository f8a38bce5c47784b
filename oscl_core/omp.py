"""Batch orthogonal matching pursuit: Cholesky-update OMP on the Gram matrix, compiled.

Rubinstein, Zibulevsky and Elad (2008), "Efficient implementation of the K-SVD
algorithm using Batch Orthogonal Matching Pursuit" (Batch-OMP) — the coder of
the authors' HMP (``hmp/src/omp.cpp``, a port of ompbox's ``ompcore.c``). For a
dictionary ``D`` with unit-norm atoms (columns) and a signal ``x``, with
``G = DᵀD`` and ``α⁰ = Dᵀx`` computed once by BLAS for the whole batch, each
step n of a signal

1. picks the atom ``k = argmax_j |α_j|`` (the first on ties);
2. appends row ``[wᵀ, √(1 − wᵀw)]`` to the Cholesky factor ``L`` of
   ``G_{I,I}``, where ``L w = G_{I,k}`` (``G_{k,k} = 1`` for a unit-norm atom);
3. solves ``L Lᵀ γ_I = α⁰_I`` and sets ``α = α⁰ − G_{:,I} γ_I``.

It stops after ``n_nonzero`` atoms, or earlier — exactly where ompcore.c does —
when the picked atom is already in the support, when ``α_k² < 1e-14``, or when
the update is singular (``1 − wᵀw ≤ 1e-14``); then the code holds only the atoms
selected so far. A zero signal has a zero code. scikit-learn's
``orthogonal_mp_gram`` runs the same steps but with thresholds at machine
epsilon (2.2e-16), one signal per Python call.

Parallelism: ``parallel=True`` spreads the signals over numba's threads. Numba's
and OpenBLAS's thread pools both spin-wait after a call; on a machine with few
cores a parallel OMP followed at once by a BLAS call (the next batch's ``Dᵀx``)
competes with its own idle threads. The default is therefore serial; use
``parallel=True`` for one large batch.

Example
-------
>>> import numpy as np
>>> D = np.eye(3)[:, [0, 1, 2, 0]] * np.array([1.0, 1.0, 1.0, -1.0])
>>> batch_omp(D, np.array([[0.0, 3.0, -1.0]]), 2)
array([[ 0.,  3., -1.,  0.]])
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._validation import Param, validate_params
from .exceptions import (
    DimensionMismatchError,
    InvalidInputError,
    NonFiniteInputError,
)

__all__ = ["SparseCodes", "batch_omp", "omp_gram", "sparse_code", "warm_up"]

FloatArray = NDArray[np.floating[Any]]

# The authors' thresholds (ompcore.c): squared correlation and Cholesky pivot.
_EPS = 1e-14

# Signals per task of the parallel loop; each task allocates its scratch once.
_BLOCK = 64

# Values of Dᵀx (float64) computed per BLAS call, so that a large batch needs
# only this much scratch besides its output (32 MiB).
_CHUNK_VALUES = 1 << 22

# Largest tolerated | ‖d‖ − 1 | of an atom: float32 storage and the 8 digits of
# the authors' ASCII dictionaries are far inside it; an unnormalised one is not.
_NORM_TOL = 1e-4


@numba.njit(cache=True)
def _omp_signal(
    G: Any, dtx: Any, support: Any, coef: Any, alpha: Any, L: Any, w: Any, b: Any, chosen: Any
) -> None:  # pragma: no cover - compiled
    K = dtx.shape[0]
    T = support.shape[0]
    for j in range(K):
        alpha[j] = dtx[j]
    n = 0
    while n < T:
        # Compare squares, keep the first maximum: ompbox's maxabs().
        pos = 0
        best = alpha[0] * alpha[0]
        for j in range(1, K):
            v = alpha[j] * alpha[j]
            if v > best:
                best = v
                pos = j
        if chosen[pos] or best < _EPS:
            break
        if n > 0:
            # L w = G_{I,k} by forward substitution; L[0, 0] = 1 for a unit-norm atom.
            sumsq = 0.0
            for i in range(n):
                acc = G[support[i], pos]
                for q in range(i):
                    acc -= L[i, q] * w[q]
                acc /= L[i, i]
                w[i] = acc
                sumsq += acc * acc
            if 1.0 - sumsq <= _EPS:
                break
            for q in range(n):
                L[n, q] = w[q]
            L[n, n] = np.sqrt(1.0 - sumsq)
        support[n] = pos
        chosen[pos] = True
        n += 1
        # L Lᵀ γ_I = α⁰_I: forward (into b), then backward substitution.
        for i in range(n):
            acc = dtx[support[i]]
            for q in range(i):
                acc -= L[i, q] * b[q]
            b[i] = acc / L[i, i]
        for i in range(n - 1, -1, -1):
            acc = b[i]
            for q in range(i + 1, n):
                acc -= L[q, i] * coef[q]
            coef[i] = acc / L[i, i]
        if n < T:
            # α = α⁰ − G_{:,I} γ_I, read along rows of the symmetric G.
            for j in range(K):
                alpha[j] = dtx[j]
            for i in range(n):
                gi = coef[i]
                row = G[support[i]]
                for j in range(K):
                    alpha[j] -= gi * row[j]
    for i in range(n):
        chosen[support[i]] = False
    for i in range(n, T):
        support[i] = -1
        coef[i] = 0.0


@numba.njit(cache=True)
def _omp_rows(
    G: Any, DtX: Any, support: Any, coef: Any, start: int, stop: int
) -> None:  # pragma: no cover - compiled
    K = G.shape[0]
    T = support.shape[1]
    alpha = np.empty(K)
    L = np.zeros((T, T))
    L[0, 0] = 1.0
    w = np.empty(T)
    b = np.empty(T)
    chosen = np.zeros(K, dtype=np.bool_)
    for s in range(start, stop):
        _omp_signal(G, DtX[s], support[s], coef[s], alpha, L, w, b, chosen)


@numba.njit(cache=True)
def _omp_serial(G: Any, DtX: Any, support: Any, coef: Any) -> None:  # pragma: no cover
    _omp_rows(G, DtX, support, coef, 0, DtX.shape[0])


@numba.njit(parallel=True, cache=True)
def _omp_parallel(G: Any, DtX: Any, support: Any, coef: Any) -> None:  # pragma: no cover
    N = DtX.shape[0]
    for blk in numba.prange((N + _BLOCK - 1) // _BLOCK):
        _omp_rows(G, DtX, support, coef, blk * _BLOCK, min(N, (blk + 1) * _BLOCK))


class SparseCodes(NamedTuple):
    """The codes of a batch of signals in support form.

    Attributes
    ----------
    support : ndarray of int64, shape (N, n_nonzero)
        Atom indices in the order OMP selected them; ``-1`` pads a code that
        stopped early.
    coef : ndarray of float64, shape (N, n_nonzero)
        The coefficient of each selected atom; ``0`` in padded slots.
    """

    support: NDArray[np.int64]
    coef: NDArray[np.float64]

    def to_dense(self, n_atoms: int, dtype: Any = np.float64) -> NDArray[Any]:
        """The ``(N, n_atoms)`` code matrix of ``dtype``, zeros off the support."""
        rows, slots = np.nonzero(self.support >= 0)
        out = np.zeros((self.support.shape[0], n_atoms), dtype=dtype)
        out[rows, self.support[rows, slots]] = self.coef[rows, slots]
        return out


def _as_float_matrix(A: ArrayLike, name: str) -> FloatArray:
    arr = np.asarray(A)
    if arr.dtype.kind not in "biuf":
        raise InvalidInputError(f"{name} must be numeric, got dtype {arr.dtype}")
    if arr.ndim != 2:
        raise DimensionMismatchError(f"{name} must be 2-D, got shape {arr.shape}")
    if arr.dtype != np.float32:
        arr = arr.astype(np.float64, copy=False)
    if not np.isfinite(arr).all():
        raise NonFiniteInputError(f"{name} holds NaN or infinity")
    return arr


def _check_n_nonzero(n_nonzero: int, n_atoms: int) -> int:
    validate_params({"n_nonzero": Param(int, 1, n_atoms)}, {"n_nonzero": n_nonzero})
    return int(n_nonzero)


def _check_dictionary(D: ArrayLike) -> NDArray[np.float64]:
    D64 = np.asarray(_as_float_matrix(D, "dictionary D"), dtype=np.float64)
    if D64.shape[0] == 0 or D64.shape[1] == 0:
        raise DimensionMismatchError(f"dictionary D must be (m, K) with m, K >= 1, got {D64.shape}")
    norms = np.sqrt(np.einsum("ij,ij->j", D64, D64))
    if np.abs(norms - 1.0).max() > _NORM_TOL:
        raise InvalidInputError("the atoms (columns) of the dictionary D must have unit L2 norm")
    return D64


def _check_gram(gram: ArrayLike, n_atoms: int) -> NDArray[np.float64]:
    G = np.ascontiguousarray(_as_float_matrix(gram, "gram"), dtype=np.float64)
    if G.shape != (n_atoms, n_atoms):
        raise DimensionMismatchError(
            f"the Gram matrix must be ({n_atoms}, {n_atoms}), got {G.shape}"
        )
    return G


def omp_gram(
    G: ArrayLike, DtX: ArrayLike, n_nonzero: int, *, parallel: bool = False
) -> SparseCodes:
    """Batch-OMP of signals given only their correlations with the atoms.

    The lowest level: no dictionary is seen, so ``G`` is trusted to be the Gram
    matrix of unit-norm atoms (diagonal 1).

    Parameters
    ----------
    G : array_like, shape (K, K)
        ``DᵀD``.
    DtX : array_like, shape (N, K)
        Row ``i`` is ``Dᵀ x_i`` (that is, ``X @ D``).
    n_nonzero : int
        Most atoms per code, ``1 <= n_nonzero <= K``.
    parallel : bool, default False
        Spread the signals over numba's threads (see the module docstring).

    Returns
    -------
    SparseCodes
        Supports and coefficients, shape (N, n_nonzero) each.
    """
    K = np.shape(G)[0] if np.ndim(G) == 2 else 0
    G64 = _check_gram(G, K)
    C = np.ascontiguousarray(_as_float_matrix(DtX, "DtX"), dtype=np.float64)
    if C.shape[1] != K:
        raise DimensionMismatchError(f"DtX has {C.shape[1]} columns, G has {K} atoms")
    T = _check_n_nonzero(n_nonzero, K)
    support = np.empty((C.shape[0], T), dtype=np.int64)
    coef = np.empty((C.shape[0], T), dtype=np.float64)
    (_omp_parallel if parallel else _omp_serial)(G64, C, support, coef)
    return SparseCodes(support, coef)


def sparse_code(
    D: ArrayLike,
    X: ArrayLike,
    n_nonzero: int,
    *,
    gram: ArrayLike | None = None,
    parallel: bool = False,
) -> SparseCodes:
    """Batch-OMP codes of the rows of ``X`` in support form.

    Same as :func:`batch_omp` but returns :class:`SparseCodes`, which needs
    ``N × n_nonzero`` instead of ``N × K`` values. ``Dᵀx`` is computed by BLAS
    in chunks of a few thousand signals, so the scratch stays small.

    Parameters
    ----------
    D, X, n_nonzero, gram, parallel
        As in :func:`batch_omp`.

    Returns
    -------
    SparseCodes
    """
    D64 = _check_dictionary(D)
    m, K = D64.shape
    Xa = _as_float_matrix(X, "signals X")
    if Xa.shape[1] != m:
        raise DimensionMismatchError(
            f"signals X have {Xa.shape[1]} dimensions, the dictionary's atoms have {m}"
        )
    T = _check_n_nonzero(n_nonzero, K)
    G = _check_gram(gram, K) if gram is not None else np.ascontiguousarray(D64.T @ D64)
    N = Xa.shape[0]
    support = np.empty((N, T), dtype=np.int64)
    coef = np.empty((N, T), dtype=np.float64)
    kernel = _omp_parallel if parallel else _omp_serial
    step = max(1, _CHUNK_VALUES // K)
    for start in range(0, N, step):
        stop = min(N, start + step)
        DtX = np.ascontiguousarray(Xa[start:stop].astype(np.float64, copy=False) @ D64)
        kernel(G, DtX, support[start:stop], coef[start:stop])
    return SparseCodes(support, coef)


def batch_omp(
    D: ArrayLike,
    X: ArrayLike,
    n_nonzero: int,
    *,
    gram: ArrayLike | None = None,
    parallel: bool = False,
) -> NDArray[Any]:
    """Sparse codes of the rows of ``X`` over the atoms of ``D`` (Batch-OMP).

    Parameters
    ----------
    D : array_like, shape (m, K)
        Dictionary; its K columns (atoms) must have unit L2 norm.
    X : array_like, shape (N, m)
        Signals, one per row.
    n_nonzero : int
        Most atoms per code, ``1 <= n_nonzero <= K`` (HMP: 5 for layer 1, 10
        for layer 2).
    gram : array_like, shape (K, K), optional
        ``DᵀD`` if the caller already has it (coding many batches with one
        dictionary); computed otherwise.
    parallel : bool, default False
        Spread the signals over numba's threads (see the module docstring).

    Returns
    -------
    ndarray, shape (N, K)
        The codes, float32 if ``X`` is float32 and float64 otherwise; computed
        in float64 either way.

    Raises
    ------
    DimensionMismatchError
        ``D`` or ``X`` not 2-D, or their ``m`` differ.
    NonFiniteInputError
        NaN or infinity in ``D`` or ``X``.
    InvalidInputError
        An atom of ``D`` whose norm is not 1.
    InvalidParameterError
        ``n_nonzero`` not an integer in ``[1, K]``.
    """
    codes = sparse_code(D, X, n_nonzero, gram=gram, parallel=parallel)
    out_dtype = np.float32 if np.asarray(X).dtype == np.float32 else np.float64
    return codes.to_dense(np.shape(D)[1], out_dtype)


def warm_up() -> None:
    """Compile (or load from numba's cache) every OMP variant, for float32 and float64 input.

    The compiled kernels only ever see float64; the call also runs the
    conversions and checks of both input types once.
    """
    D = np.eye(4)[:, [0, 1, 2, 3, 0]]
    for dt in (np.float32, np.float64):
        X = np.ones((3, 4), dtype=dt)
        for parallel in (False, True):
            batch_omp(D, X, 2, parallel=parallel)

"""Batch orthogonal matching pursuit: Cholesky-update OMP on the Gram matrix, compiled.

Rubinstein, Zibulevsky and Elad (2008), "Efficient implementation of the K-SVD
algorithm using Batch Orthogonal Matching Pursuit" (Batch-OMP) — the coder of
the authors' HMP (``hmp/src/omp.cpp``, a port of ompbox's ``ompcore.c``). For a
dictionary ``D`` with unit-norm atoms (columns) and a signal ``x``, with
``G = DᵀD`` and ``α⁰ = Dᵀx`` computed once by BLAS for the whole batch, each
step n of a signal

1. picks the atom ``k = argmax_j |α_j|`` (the first on ties);
2. appends row ``[wᵀ, l]``, ``l = √(1 − wᵀw)``, to the Cholesky factor ``L`` of
   ``G_{I,I}``, where ``L w = G_{I,k}`` (``G_{k,k} = 1`` for a unit-norm atom);
3. updates the correlations of the residual with every atom.

Step 3 is where the time goes. Batch-OMP solves ``L Lᵀ γ_I = α⁰_I`` and recomputes
``α = α⁰ − G_{:,I} γ_I`` (n + 1 passes over K values and two triangular solves,
each a chain of divisions, per step). We keep instead the correlations of the
atoms with the orthonormal basis of the support, ``B = G_{:,I} L⁻ᵀ`` (K × n),
and ``b = L⁻¹ α⁰_I`` (the signal's coordinates in that basis). Appending atom k
adds one column and one coordinate,

    B_{:,n} = (G_{:,k} − B w) / l,        b_n = (α⁰_k − wᵀb) / l,

and since ``α = α⁰ − B b`` the new correlations are ``α ← α − b_n B_{:,n}``: the
same vector work, no re-solve, and ``γ_I = L⁻ᵀ b`` is solved once at the end.
``L`` and ``b`` are float64 always; ``α`` and ``B`` are kept in the dtype of
``α⁰`` — float32 halves the vector work of the large HMP dictionaries (their
supports then match float64's except on near-ties).

It stops after ``n_nonzero`` atoms, or earlier — exactly where ompcore.c does —
when the picked atom is already in the support, when ``α_k² < 1e-14``, or when
the update is singular (``1 − wᵀw ≤ 1e-14``); then the code holds only the atoms
selected so far. In float32 the correlations are only good to ~1e-7 of their
size, so there it also stops once ``|α_k|`` has fallen to 1e-5 of the first
pick's, and takes a pivot below 1e-6 as singular (``_PRECISION``). A zero signal
has a zero code. scikit-learn's ``orthogonal_mp_gram`` runs the same steps but
with thresholds at machine epsilon (2.2e-16), one signal per Python call.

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

from .._validation import Param, validate_params
from ..exceptions import (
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

# Per working precision: the integer type and mask of the atom pick (the IEEE
# bits of a float, read as a signed integer with the sign bit cleared, order like
# its absolute value: an integer max vectorises, numba's float max-with-index ran
# one element per 1.5 cycles), and two stopping thresholds. float64 has the
# authors' (α² < 1e-14, pivot ≤ 1e-14) alone. In float32, α carries rounding
# noise of ~1e-7 of the signal's correlations, so a represented signal would
# never reach α² < 1e-14 and would pick noise atoms: there the code also ends
# when |α_k| ≤ 1e-5·|α_first| (the first pick's correlation), and the pivot
# bound is 1e-6 (Gram entries rounded to float32 are off by ~6e-8).
_PRECISION = {
    np.dtype(np.float32): (np.int32, np.int32(0x7FFF_FFFF), 1e-5, 1e-6),
    np.dtype(np.float64): (np.int64, np.int64(0x7FFF_FFFF_FFFF_FFFF), 0.0, _EPS),
}


@numba.njit(boundscheck=False, inline="always")
def _argmax_abs(bits: Any, mask: Any) -> int:  # pragma: no cover - compiled
    top = bits[0] & mask
    for j in range(1, bits.shape[0]):
        top = max(top, bits[j] & mask)
    for j in range(bits.shape[0]):
        if bits[j] & mask == top:
            return j
    return 0


@numba.njit(boundscheck=False, inline="always")
def _append_direction(
    B: Any, n: int, g_k: Any, w: Any, inv_l: float, b_n: float, alpha: Any
) -> None:  # pragma: no cover - compiled
    # B_{:,n} = (G_{:,k} − B w) / l, then α −= b_n B_{:,n} (module docstring).
    col = B[n]
    for j in range(col.shape[0]):
        col[j] = g_k[j]
    for i in range(n):
        wi = col.dtype.type(w[i])
        Bi = B[i]
        for j in range(col.shape[0]):
            col[j] -= wi * Bi[j]
    scale = col.dtype.type(inv_l)
    step = col.dtype.type(b_n)
    for j in range(col.shape[0]):
        col[j] *= scale
        alpha[j] -= step * col[j]


@numba.njit(cache=True, boundscheck=False)
def _omp_rows(
    G: Any,
    DtX: Any,
    support: Any,
    coef: Any,
    start: int,
    stop: int,
    bits_of: Any,
    mask: Any,
    rel_stop: float,
    pivot_eps: float,
) -> None:  # pragma: no cover - compiled
    """Codes of signals ``start:stop``; ``bits_of`` is an empty array of the matching int
    type; ``rel_stop`` and ``pivot_eps`` are the precision's thresholds (``_PRECISION``)."""
    K = G.shape[0]
    T = support.shape[1]
    alpha = np.empty(K, dtype=DtX.dtype)
    bits = alpha.view(bits_of.dtype)
    B = np.empty((T, K), dtype=DtX.dtype)  # row i holds the column B_{:,i}
    L = np.zeros((T, T))
    inv_diag = np.ones(T)
    w = np.empty(T)
    b = np.empty(T)
    gamma = np.empty(T)
    picked = np.empty(T, dtype=np.int64)
    chosen = np.zeros(K, dtype=np.bool_)
    for s in range(start, stop):
        dtx = DtX[s]
        for j in range(K):
            alpha[j] = dtx[j]
        n = 0
        floor = 0.0
        while n < T:
            k = _argmax_abs(bits, mask)
            a_k = np.float64(alpha[k])
            if chosen[k] or a_k * a_k < _EPS or abs(a_k) <= floor:
                break
            if n == 0:
                floor = rel_stop * abs(a_k)
            # L w = G_{I,k} by forward substitution, and wᵀb on the way.
            sumsq = 0.0
            wb = 0.0
            for i in range(n):
                acc = np.float64(G[picked[i], k])
                for q in range(i):
                    acc -= L[i, q] * w[q]
                acc *= inv_diag[i]
                w[i] = acc
                sumsq += acc * acc
                wb += acc * b[i]
            if 1.0 - sumsq <= pivot_eps:
                break
            for q in range(n):
                L[n, q] = w[q]
            L[n, n] = np.sqrt(1.0 - sumsq)
            inv_diag[n] = 1.0 / L[n, n]
            b[n] = (np.float64(dtx[k]) - wb) * inv_diag[n]
            picked[n] = k
            chosen[k] = True
            if n + 1 < T:
                _append_direction(B, n, G[k], w, inv_diag[n], b[n], alpha)
            n += 1
        # γ_I = L⁻ᵀ b by backward substitution.
        for i in range(n - 1, -1, -1):
            acc = b[i]
            for q in range(i + 1, n):
                acc -= L[q, i] * gamma[q]
            gamma[i] = acc * inv_diag[i]
        for i in range(n):
            chosen[picked[i]] = False
            support[s, i] = picked[i]
            coef[s, i] = gamma[i]
        for i in range(n, T):
            support[s, i] = -1
            coef[s, i] = 0.0


@numba.njit(cache=True)
def _omp_serial(
    G: Any, DtX: Any, support: Any, coef: Any, bits_of: Any, mask: Any, rel: float, pivot: float
) -> None:  # pragma: no cover
    _omp_rows(G, DtX, support, coef, 0, DtX.shape[0], bits_of, mask, rel, pivot)


@numba.njit(parallel=True, cache=True)
def _omp_parallel(
    G: Any, DtX: Any, support: Any, coef: Any, bits_of: Any, mask: Any, rel: float, pivot: float
) -> None:  # pragma: no cover
    N = DtX.shape[0]
    for blk in numba.prange((N + _BLOCK - 1) // _BLOCK):
        start, stop = blk * _BLOCK, min(N, (blk + 1) * _BLOCK)
        _omp_rows(G, DtX, support, coef, start, stop, bits_of, mask, rel, pivot)


def _run_kernel(G: FloatArray, DtX: FloatArray, support: Any, coef: Any, parallel: bool) -> None:
    """Dispatch on the working dtype of ``DtX`` (``G`` must already have it)."""
    int_type, mask, rel_stop, pivot_eps = _PRECISION[DtX.dtype]
    kernel = _omp_parallel if parallel else _omp_serial
    kernel(G, DtX, support, coef, np.empty(0, dtype=int_type), mask, rel_stop, pivot_eps)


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


def _check_gram(gram: ArrayLike, n_atoms: int, dtype: Any = np.float64) -> FloatArray:
    G = np.ascontiguousarray(_as_float_matrix(gram, "gram"), dtype=dtype)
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
        Row ``i`` is ``Dᵀ x_i`` (that is, ``X @ D``). Its dtype is the working
        precision of the correlation updates: float32 (cast ``G`` to float32
        once beforehand, or every call pays the copy) or float64 (any other
        input). The Cholesky factor and the coefficients are float64 either way.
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
    C = _as_float_matrix(DtX, "DtX")
    C = np.ascontiguousarray(C, dtype=np.float32 if C.dtype == np.float32 else np.float64)
    Gw = _check_gram(G, K, C.dtype)
    if C.shape[1] != K:
        raise DimensionMismatchError(f"DtX has {C.shape[1]} columns, G has {K} atoms")
    T = _check_n_nonzero(n_nonzero, K)
    support = np.empty((C.shape[0], T), dtype=np.int64)
    coef = np.empty((C.shape[0], T), dtype=np.float64)
    _run_kernel(Gw, C, support, coef, parallel)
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
    step = max(1, _CHUNK_VALUES // K)
    for start in range(0, N, step):
        stop = min(N, start + step)
        DtX = np.ascontiguousarray(Xa[start:stop].astype(np.float64, copy=False) @ D64)
        _run_kernel(G, DtX, support[start:stop], coef[start:stop], parallel)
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
    """Compile (or load from numba's cache) every OMP kernel, serial and parallel.

    :func:`batch_omp` works in float64 whatever its input; :func:`omp_gram` also
    in float32, so both working precisions are compiled.
    """
    D = np.eye(4)[:, [0, 1, 2, 3, 0]]
    for dt in (np.float32, np.float64):
        X = np.ones((3, 4), dtype=dt)
        for parallel in (False, True):
            batch_omp(D, X, 2, parallel=parallel)
            omp_gram((D.T @ D).astype(dt), X @ D.astype(dt), 2, parallel=parallel)

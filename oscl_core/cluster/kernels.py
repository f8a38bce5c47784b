"""Similarity kernels of the paper: cosine (Eq. 1), Gaussian (Eq. 3), inverse city block (Eq. 4).

Every kernel answers one-vs-many questions: the similarity ``s(x, X[r])`` of a
query vector to selected rows of a stored matrix, computed in one fused pass
over memory (no temporary ``X - x`` matrix) and on all cores once the work is
large enough to pay for the threads.

The clusterers never look at the kernel's formula. They work on the
*dissimilarity* ``δ = 1 / s``: Algorithm 1 only compares ratios of similarities
(Eqs. 7, 8 and the selection rule s(v,c) > q_t·s(v,c_max)), and those ratio tests
read the same with δ (s(v,c) > q·s(v,c') ⇔ δ(v,c) < δ(v,c')/q). For the inverse
city block δ is the L1 distance plus ξ, so with ξ = 0 the clusterer performs
exactly the arithmetic of the authors' C++, which worked on L1 distances.

A similarity that is zero or negative (cosine of an obtuse angle, a Gaussian
that underflows) has δ = +inf: "not similar at all".

Example
-------
>>> import numpy as np
>>> X = np.array([[0.0, 0.0], [1.0, 2.0]], dtype=np.float32)
>>> InverseCityBlock(xi=1.0).similarity(np.zeros(2, np.float32), X)
array([1.  , 0.25])
>>> InverseCityBlock(xi=0.0).dissimilarity(np.zeros(2, np.float32), X)
array([0., 3.])
"""

from __future__ import annotations

import math
from typing import Any, Protocol, runtime_checkable

import numba
import numpy as np
from numpy.typing import NDArray

from .._validation import Options, Param, validate_params
from ..exceptions import DimensionMismatchError

__all__ = [
    "COARSE_ROUNDING",
    "Cosine",
    "Gaussian",
    "InverseCityBlock",
    "Kernel",
    "coarse_l1",
    "make_kernel",
    "quantise_row",
]

FloatArray = NDArray[np.floating[Any]]
IndexArray = NDArray[np.int64]

# Work (rows × dims) below which one thread is faster than waking the pool.
_PARALLEL_MIN_WORK = 1 << 17

# Reassociation lets LLVM vectorise the float64 reductions (several partial
# sums). The result is still a pure function of the two rows and their length,
# so a distance computed twice — alone or among other rows — is bit-identical,
# which the stored satellite–center distances rely on.
_FASTMATH = {"reassoc", "nsz", "contract"}


@numba.njit(fastmath=_FASTMATH, inline="always", cache=True)
def _l1(a: Any, b: Any) -> float:  # pragma: no cover - compiled
    acc = 0.0
    for j in range(a.shape[0]):
        acc += abs(np.float64(a[j]) - np.float64(b[j]))
    return acc


@numba.njit(fastmath=_FASTMATH, inline="always", cache=True)
def _sq(a: Any, b: Any) -> float:  # pragma: no cover - compiled
    acc = 0.0
    for j in range(a.shape[0]):
        t = np.float64(a[j]) - np.float64(b[j])
        acc += t * t
    return acc


@numba.njit(fastmath=_FASTMATH, inline="always", cache=True)
def _cos(a: Any, b: Any) -> float:  # pragma: no cover - compiled
    # Both norms are accumulated in the same pass, so s(a, b) == s(b, a) bit for bit.
    dot = 0.0
    na = 0.0
    nb = 0.0
    for j in range(a.shape[0]):
        aj = np.float64(a[j])
        bj = np.float64(b[j])
        dot += aj * bj
        na += aj * aj
        nb += bj * bj
    den = np.sqrt(na) * np.sqrt(nb)
    return dot / den if den > 0.0 else 0.0


@numba.njit(fastmath=_FASTMATH, cache=True, nogil=True)
def _l1_serial(X: Any, rows: Any, x: Any, out: Any) -> None:  # pragma: no cover
    for k in range(rows.shape[0]):
        out[k] = _l1(x, X[rows[k]])


@numba.njit(fastmath=_FASTMATH, parallel=True, cache=True, nogil=True)
def _l1_parallel(X: Any, rows: Any, x: Any, out: Any) -> None:  # pragma: no cover
    for k in numba.prange(rows.shape[0]):
        out[k] = _l1(x, X[rows[k]])


@numba.njit(fastmath=_FASTMATH, cache=True, nogil=True)
def _sq_serial(X: Any, rows: Any, x: Any, out: Any) -> None:  # pragma: no cover
    for k in range(rows.shape[0]):
        out[k] = _sq(x, X[rows[k]])


@numba.njit(fastmath=_FASTMATH, parallel=True, cache=True, nogil=True)
def _sq_parallel(X: Any, rows: Any, x: Any, out: Any) -> None:  # pragma: no cover
    for k in numba.prange(rows.shape[0]):
        out[k] = _sq(x, X[rows[k]])


@numba.njit(fastmath=_FASTMATH, cache=True, nogil=True)
def _cos_serial(X: Any, rows: Any, x: Any, out: Any) -> None:  # pragma: no cover
    for k in range(rows.shape[0]):
        out[k] = _cos(x, X[rows[k]])


@numba.njit(fastmath=_FASTMATH, parallel=True, cache=True, nogil=True)
def _cos_parallel(X: Any, rows: Any, x: Any, out: Any) -> None:  # pragma: no cover
    for k in numba.prange(rows.shape[0]):
        out[k] = _cos(x, X[rows[k]])


# The coarse pass over 16- or 8-bit rows (``coarse_l1``): float32 terms summed in
# float32 over blocks of a fixed length (so that LLVM vectorises the inner loop: a
# block length passed at run time is not, and measured 8× slower), the blocks in
# float64. Longer blocks cost less per element (the float32 sum of a block's vector
# lanes comes once a block) and round more. 16 bits keep 256: their own error
# (±0.003 % of a distance) is of the order of the rounding's, so longer blocks would
# widen the intervals. 8 bits, whose error is ±0.75 %, take 1,024: 18 % less time a
# row at d = 42,000 (4.6 → 3.7 µs, one thread, rows from memory), for a rounding bound
# still 100× below their own. The bounds are in ``coarse_l1``'s docstring.
_BLOCK16, _BLOCK8 = 256, 1024


@numba.njit(fastmath=_FASTMATH, inline="always", cache=True)
def _l1_coarse(x: Any, q: Any, scale: Any, block: int) -> float:  # pragma: no cover
    # Inlined into callers that pass a module constant: ``block`` is then a constant
    # trip count that LLVM vectorises. (A closure per block length would too, but
    # numba's cache cannot key closures over other jitted functions stably: they
    # were compiled again in every process.)
    n = x.shape[0]
    full = n - n % block
    acc = 0.0
    for j0 in range(0, full, block):
        part = np.float32(0.0)
        for j in range(block):
            part += abs(x[j0 + j] - scale * np.float32(q[j0 + j]))
        acc += np.float64(part)
    part = np.float32(0.0)
    for j in range(full, n):
        part += abs(x[j] - scale * np.float32(q[j]))
    return acc + np.float64(part)


@numba.njit(fastmath=_FASTMATH, cache=True, nogil=True)
def _coarse16_serial(Q: Any, scale: Any, x: Any, out: Any) -> None:  # pragma: no cover
    for k in range(out.shape[0]):
        out[k] = _l1_coarse(x, Q[k], scale[k], _BLOCK16)


@numba.njit(fastmath=_FASTMATH, parallel=True, cache=True, nogil=True)
def _coarse16_parallel(Q: Any, scale: Any, x: Any, out: Any) -> None:  # pragma: no cover
    for k in numba.prange(out.shape[0]):
        out[k] = _l1_coarse(x, Q[k], scale[k], _BLOCK16)


@numba.njit(fastmath=_FASTMATH, cache=True, nogil=True)
def _coarse8_serial(Q: Any, scale: Any, x: Any, out: Any) -> None:  # pragma: no cover
    for k in range(out.shape[0]):
        out[k] = _l1_coarse(x, Q[k], scale[k], _BLOCK8)


@numba.njit(fastmath=_FASTMATH, parallel=True, cache=True, nogil=True)
def _coarse8_parallel(Q: Any, scale: Any, x: Any, out: Any) -> None:  # pragma: no cover
    for k in numba.prange(out.shape[0]):
        out[k] = _l1_coarse(x, Q[k], scale[k], _BLOCK8)


# Several queries against the same 16-bit rows (``coarse_l1`` with a 2-D ``x``): each
# row is read from memory once for all of them. One query at a time, a pass over the
# rows of a long stream runs at the speed of memory (6.2 µs a row at d = 42,000, one
# thread, rows out of cache); four queries a row take 4.4 µs each, near the kernel's
# arithmetic (measured 2026-12-18). Each entry is ``_l1_coarse`` of one query and one
# row, as in the single-query kernels.
@numba.njit(fastmath=_FASTMATH, cache=True, nogil=True)
def _coarse16_many_serial(Q: Any, scale: Any, xs: Any, out: Any) -> None:  # pragma: no cover
    for k in range(out.shape[1]):
        for b in range(xs.shape[0]):
            out[b, k] = _l1_coarse(xs[b], Q[k], scale[k], _BLOCK16)


@numba.njit(fastmath=_FASTMATH, parallel=True, cache=True, nogil=True)
def _coarse16_many_parallel(Q: Any, scale: Any, xs: Any, out: Any) -> None:  # pragma: no cover
    for k in numba.prange(out.shape[1]):
        for b in range(xs.shape[0]):
            out[b, k] = _l1_coarse(xs[b], Q[k], scale[k], _BLOCK16)


_CoarseKernels = dict[np.dtype[Any], tuple[Any, Any]]
_COARSE: _CoarseKernels = {
    np.dtype(np.int16): (_coarse16_serial, _coarse16_parallel),
    np.dtype(np.int8): (_coarse8_serial, _coarse8_parallel),
}
_COARSE_MANY: _CoarseKernels = {
    np.dtype(np.int16): (_coarse16_many_serial, _coarse16_many_parallel)
}


def _rounding(block: int) -> float:
    """A relative bound of a coarse pass's rounding with float32 blocks of ``block``
    terms, against ‖x‖₁ + ‖r̂‖₁, with a margin of 30 % (see coarse_l1)."""
    return 1.3 * (block - 1 + 2.01) * 2.0**-24


#: Relative bound of the coarse pass's rounding against ‖x‖₁ + ‖r̂‖₁, by the rows'
#: integer type (see coarse_l1): 2.0e-5 for int16, 8.0e-5 for int8.
COARSE_ROUNDING = {np.dtype(np.int16): _rounding(_BLOCK16), np.dtype(np.int8): _rounding(_BLOCK8)}


def coarse_l1(
    x: NDArray[np.float32],
    Q: NDArray[np.int16] | NDArray[np.int8],
    scale: NDArray[np.float32],
    n: int,
) -> NDArray[np.float64]:
    """L1 distances of float32 ``x`` to the first ``n`` rows ``scale[k] · Q[k]`` (int16
    or int8: a half or a quarter of the memory traffic of a float32 pass); for a 2-D
    ``x`` (int16 rows only) those of each of its rows, shape (len(x), n), in one pass.

    Computed in float32 (twice the SIMD width of float64) and therefore not exact: each term
    ``|x_j − s·q_j|`` is off by at most 2⁻²⁴·(|x_j| + 2.01·|s·q_j|), and a block sum
    of B such terms (256 for int16, 1,024 for int8), in whatever order, by at most
    (B − 1)·2⁻²⁴ of its terms' sum, which is ≤ ‖x‖₁ + ‖r̂‖₁. So the result is within
    ``COARSE_ROUNDING[Q.dtype]`` · (‖x‖₁ + ‖r̂‖₁) of the exact L1 distance to ``r̂``
    ((B + 1.01)·2⁻²⁴ with a margin of 30 %).
    :class:`~oscl_core.labelling._coarse.CoarseRows` adds that to its bounds.
    """
    if x.dtype != np.float32 or x.ndim not in (1, 2) or Q.ndim != 2 or Q.shape[1] != x.shape[-1]:
        raise DimensionMismatchError(
            f"query of shape {x.shape} ({x.dtype}) does not match coarse rows of shape {Q.shape}"
        )
    kernels = _COARSE if x.ndim == 1 else _COARSE_MANY
    if Q.dtype not in kernels:
        want = "int16 or int8" if x.ndim == 1 else "int16 for several queries"
        raise DimensionMismatchError(f"coarse rows of {Q.dtype}, expected {want}")
    out = np.empty((*x.shape[:-1], n), dtype=np.float64)
    if n and out.size:
        # (the same threshold in bytes read as the float32 kernels')
        parallel = n > 1 and n * Q.shape[1] * Q.itemsize >= 4 * _PARALLEL_MIN_WORK
        serial, threads = kernels[Q.dtype]
        (threads if parallel else serial)(Q[:n], scale[:n], np.ascontiguousarray(x), out)
    return out


@numba.njit(fastmath=_FASTMATH, cache=True, nogil=True)
def _quantise(row: Any, top: int, out: Any) -> tuple[float, float, float]:  # pragma: no cover
    peak = 0.0
    for j in range(row.shape[0]):
        peak = max(peak, abs(np.float64(row[j])))
    scale = np.float32(peak / top) if 0.0 < peak < np.inf else np.float32(1.0)
    s = np.float64(scale)
    inv = 1.0 / s  # (any integer q will do: the error below is of the q written)
    err = 0.0
    norm = 0.0
    for j in range(row.shape[0]):
        r = np.float64(row[j])
        q = min(max(np.rint(r * inv), -top), top)
        out[j] = q
        approx = s * q  # exact in float64 (a 24-bit scale times a 16-bit integer)
        err += abs(r - approx)
        norm += abs(approx)
    return np.float64(scale), err, norm


def quantise_row(
    row: FloatArray, out: NDArray[np.int16] | NDArray[np.int8]
) -> tuple[np.float32, float, float]:
    """Write ``row`` rounded to ``scale · out`` into ``out`` (int16 or int8, the scale
    ``max|row| / max|q|`` in float32); returns the scale, ``‖row − scale · out‖₁`` and
    ``‖scale · out‖₁``, both summed in float64 (in any order: a relative 1e-12 at most,
    inside the slack of :class:`~oscl_core.labelling._coarse.CoarseRows`)."""
    top = 32767 if out.dtype == np.int16 else 127
    if out.dtype not in (np.int16, np.int8) or out.shape != row.shape or row.ndim != 1:
        raise DimensionMismatchError(f"a row of shape {row.shape} into {out.dtype} {out.shape}")
    scale, err, norm = _quantise(row, top, out)
    return np.float32(scale), float(err), float(norm)


_ARANGE_CACHE: list[IndexArray] = [np.arange(0, dtype=np.int64)]


def all_rows(n: int) -> IndexArray:
    """``arange(n)`` as int64, from a cache that grows by doubling."""
    cached = _ARANGE_CACHE[0]
    if cached.shape[0] < n:
        cached = np.arange(max(n, 2 * cached.shape[0], 1024), dtype=np.int64)
        _ARANGE_CACHE[0] = cached
    return cached[:n]


def _prepare(
    x: FloatArray, X: FloatArray, rows: IndexArray | None
) -> tuple[FloatArray, IndexArray, bool]:
    if x.ndim != 1 or X.ndim != 2 or X.shape[1] != x.shape[0]:
        raise DimensionMismatchError(
            f"query of shape {x.shape} does not match stored rows of shape {X.shape}"
        )
    if x.dtype != X.dtype:
        x = x.astype(X.dtype)
    idx = all_rows(X.shape[0]) if rows is None else np.ascontiguousarray(rows, dtype=np.int64)
    parallel = idx.shape[0] > 1 and idx.shape[0] * X.shape[1] >= _PARALLEL_MIN_WORK
    return x, idx, parallel


def _numpy_rows(X: FloatArray, rows: IndexArray | None) -> NDArray[np.float64]:
    sub = X if rows is None else X[np.asarray(rows, dtype=np.int64)]
    return sub.astype(np.float64, copy=False)


@runtime_checkable
class Kernel(Protocol):
    """What a clusterer needs from a similarity kernel."""

    name: str

    def similarity(
        self, x: FloatArray, X: FloatArray, rows: IndexArray | None = None
    ) -> NDArray[np.float64]:
        """``s(x, X[r])`` for each ``r`` in ``rows`` (all rows if None), float64."""
        ...

    def dissimilarity(
        self, x: FloatArray, X: FloatArray, rows: IndexArray | None = None
    ) -> NDArray[np.float64]:
        """``δ = 1/s`` (``+inf`` where ``s <= 0``), float64; smaller is more similar."""
        ...

    def params(self) -> dict[str, float | str]:
        """The kernel's name and parameters, for saving and reports."""
        ...


class _KernelBase:
    name = "kernel"
    _table: dict[str, Param | Options] = {"backend": Options(("numba", "numpy"))}

    def __init__(self, backend: str) -> None:
        self.backend = backend

    def params(self) -> dict[str, float | str]:
        return {"kernel": self.name, "backend": self.backend}

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.params().items() if k != "kernel")
        return f"{type(self).__name__}({args})"

    def similarity(
        self, x: FloatArray, X: FloatArray, rows: IndexArray | None = None
    ) -> NDArray[np.float64]:
        raise NotImplementedError

    def dissimilarity(
        self, x: FloatArray, X: FloatArray, rows: IndexArray | None = None
    ) -> NDArray[np.float64]:
        s = self.similarity(x, X, rows)
        with np.errstate(divide="ignore"):
            return np.where(s > 0.0, 1.0 / np.where(s > 0.0, s, 1.0), np.inf)


class InverseCityBlock(_KernelBase):
    """Eq. (4): ``s(a, b) = 1 / (Σ_k |a_k − b_k| + ξ)``; ``δ = L1 + ξ``.

    ``xi = 0`` is what the authors' code used (identical vectors then have
    s = +inf, δ = 0); the default ξ = 1e-6 keeps s finite and changes the
    ratio tests of Algorithm 1 only in the last digits for L1 ~ 100.
    """

    name = "icb"
    _table = {**_KernelBase._table, "xi": Param(float, 0.0)}

    def __init__(self, xi: float = 1e-6, backend: str = "numba") -> None:
        validate_params(self._table, {"xi": xi, "backend": backend})
        super().__init__(backend)
        self.xi = float(xi)

    def params(self) -> dict[str, float | str]:
        return {**super().params(), "xi": self.xi}

    def l1(
        self, x: FloatArray, X: FloatArray, rows: IndexArray | None = None
    ) -> NDArray[np.float64]:
        """Plain L1 distances (without ξ)."""
        if self.backend == "numpy":
            d: NDArray[np.float64] = np.abs(_numpy_rows(X, rows) - x.astype(np.float64)).sum(1)
            return d
        x, idx, parallel = _prepare(x, X, rows)
        out = np.empty(idx.shape[0], dtype=np.float64)
        (_l1_parallel if parallel else _l1_serial)(X, idx, x, out)
        return out

    def dissimilarity(
        self, x: FloatArray, X: FloatArray, rows: IndexArray | None = None
    ) -> NDArray[np.float64]:
        d = self.l1(x, X, rows)
        if self.xi:
            d += self.xi
        return d

    def similarity(
        self, x: FloatArray, X: FloatArray, rows: IndexArray | None = None
    ) -> NDArray[np.float64]:
        with np.errstate(divide="ignore"):
            return 1.0 / self.dissimilarity(x, X, rows)


class Gaussian(_KernelBase):
    """Eq. (3): ``s(a, b) = exp(−‖a − b‖² / (2σ²))``.

    The paper's form with σ²; the authors' code divided by 2σ instead (σ as a
    variance): pass ``sigma = sqrt(σ_code)`` to reproduce it.
    """

    name = "gaussian"
    _table = {**_KernelBase._table, "sigma": Param(float, 0.0, low_open=True)}

    def __init__(self, sigma: float = 1.0, backend: str = "numba") -> None:
        validate_params(self._table, {"sigma": sigma, "backend": backend})
        super().__init__(backend)
        self.sigma = float(sigma)

    def params(self) -> dict[str, float | str]:
        return {**super().params(), "sigma": self.sigma}

    def squared_distance(
        self, x: FloatArray, X: FloatArray, rows: IndexArray | None = None
    ) -> NDArray[np.float64]:
        if self.backend == "numpy":
            diff = _numpy_rows(X, rows) - x.astype(np.float64)
            sq: NDArray[np.float64] = np.einsum("ij,ij->i", diff, diff)
            return sq
        x, idx, parallel = _prepare(x, X, rows)
        out = np.empty(idx.shape[0], dtype=np.float64)
        (_sq_parallel if parallel else _sq_serial)(X, idx, x, out)
        return out

    def similarity(
        self, x: FloatArray, X: FloatArray, rows: IndexArray | None = None
    ) -> NDArray[np.float64]:
        return np.exp(-self.squared_distance(x, X, rows) / (2.0 * self.sigma**2))

    def dissimilarity(
        self, x: FloatArray, X: FloatArray, rows: IndexArray | None = None
    ) -> NDArray[np.float64]:
        # 1/s = exp(+‖a−b‖²/2σ²), computed directly; overflow to +inf is the intended limit.
        with np.errstate(over="ignore"):
            return np.exp(self.squared_distance(x, X, rows) / (2.0 * self.sigma**2))


class Cosine(_KernelBase):
    """Eq. (1): ``s(a, b) = ⟨a, b⟩ / (‖a‖ ‖b‖)``, 0 where a norm is 0."""

    name = "cosine"

    def __init__(self, backend: str = "numba") -> None:
        validate_params(self._table, {"backend": backend})
        super().__init__(backend)

    def similarity(
        self, x: FloatArray, X: FloatArray, rows: IndexArray | None = None
    ) -> NDArray[np.float64]:
        if self.backend == "numpy":
            xf = x.astype(np.float64)
            xnorm = math.sqrt(float(xf @ xf))
            sub = _numpy_rows(X, rows)
            den = xnorm * np.sqrt(np.einsum("ij,ij->i", sub, sub))
            dot = sub @ xf
            cos: NDArray[np.float64] = np.divide(dot, den, out=np.zeros_like(dot), where=den > 0)
            return cos
        x, idx, parallel = _prepare(x, X, rows)
        out = np.empty(idx.shape[0], dtype=np.float64)
        (_cos_parallel if parallel else _cos_serial)(X, idx, x, out)
        return out


def make_kernel(
    name: str, *, xi: float = 1e-6, sigma: float = 1.0, backend: str = "numba"
) -> InverseCityBlock | Gaussian | Cosine:
    """Build a kernel from its name (``icb``, ``gaussian``, ``cosine``) and parameters."""
    Options(("icb", "gaussian", "cosine")).check("kernel", name)
    if name == "icb":
        return InverseCityBlock(xi=xi, backend=backend)
    if name == "gaussian":
        return Gaussian(sigma=sigma, backend=backend)
    return Cosine(backend=backend)


def warm_up() -> None:
    """Compile (or load from numba's cache) every kernel variant for float32 and float64.

    The first call of a numba function compiles it; a service calls this at
    start-up so that no request pays for it.
    """
    for dt in (np.float32, np.float64):
        X = np.zeros((2, 4), dtype=dt)
        rows = np.arange(2, dtype=np.int64)
        out = np.empty(2)
        for fn in (_l1_serial, _l1_parallel, _sq_serial, _sq_parallel, _cos_serial, _cos_parallel):
            fn(X, rows, X[0], out)
    scale = np.ones(2, dtype=np.float32)
    for qt in (np.int16, np.int8):
        for dt in (np.float32, np.float64):
            _quantise(np.zeros(4, dtype=dt), 127, np.zeros(4, dtype=qt))
        for coarse in _COARSE[np.dtype(qt)]:
            coarse(np.zeros((2, 4), dtype=qt), scale, np.zeros(4, dtype=np.float32), np.empty(2))
    for many in _COARSE_MANY[np.dtype(np.int16)]:
        xs = np.zeros((3, 4), dtype=np.float32)
        many(np.zeros((2, 4), dtype=np.int16), scale, xs, np.empty((3, 2)))

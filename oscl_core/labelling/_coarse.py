"""16-bit copies of a growing set of rows, with exact bounds on L1 distances to them.

The default learner measures every new object against all the objects asked about
so far (one L1 pass per insertion). In the dimensions of HMP features that pass is
memory-bound and grows with the answers: at the paper's scale, a 10 % budget means
~4,000 rows of 42,000 float32 per insertion. Triangle-inequality pruning (pivots,
the rows' own centers) was measured to rule out too few rows in these dimensions
(``benchmarks/README.md``).

:class:`CoarseRows` keeps each row ``r`` as ``r̂ = s·q`` (``q`` int16, one float32
scale ``s = max|r| / 32767`` per row) together with ``e = ‖r − r̂‖₁``, computed once in
float64. For any query ``x`` the triangle inequality gives

    ‖x − r̂‖₁ − e ≤ ‖x − r‖₁ ≤ ‖x − r̂‖₁ + e,

and :func:`~oscl_core.cluster.kernels.coarse_l1` computes ‖x − r̂‖₁ reading two
bytes per element instead of four, with its own rounding bounded. :meth:`CoarseRows.bounds` returns
the interval; a caller measures exactly only the rows whose interval leaves a
decision open (the learner: the rows that may be nearer than θ, and the candidates
for its k nearest answers), so every decision equals the full exact pass's.

Why 16 bits: the bound is the worst case over all queries, d·s/4 on average, while
the real error of a query mostly cancels (~√d times smaller). With 8 bits the
interval was ±0.75 % of the distance at d = 42,000, and since the distances of
such vectors concentrate, a third of the rows stayed open (measured on the
51-class synthetic stream of ``benchmarks/insertion.py``): the pass got only 20 %
cheaper. With 16 bits it is ±0.003 % and 2 % of the rows stay open.

No library does this: FAISS's scalar quantiser and scikit-learn's neighbours give
approximate or exact *results*, not certified bounds that let the caller keep its
own exact arithmetic.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ..cluster.kernels import COARSE_ROUNDING, coarse_l1

__all__ = ["CoarseRows"]

_TOP = 32767  # the largest |q|: int16

# Added to the relative rounding slack: the float64 sums of e and of the exact L1
# pass (≤ d · 2⁻⁵³ of their terms' sum) are far below it, but a bound must hold.
_SLACK = COARSE_ROUNDING + 1e-9


class CoarseRows:
    """Rows ``append``-ed one at a time, kept as 16-bit copies with their L1 error.

    Parameters
    ----------
    dim : the length of every row.
    """

    def __init__(self, dim: int) -> None:
        self.dim = int(dim)
        self._n = 0
        self._q = np.zeros((0, self.dim), dtype=np.int16)
        self._scale = np.zeros(0, dtype=np.float32)
        self._err = np.zeros(0, dtype=np.float64)  # ‖r − r̂‖₁
        self._norm = np.zeros(0, dtype=np.float64)  # ‖r̂‖₁, for the rounding slack

    def __len__(self) -> int:
        return self._n

    @property
    def nbytes(self) -> int:
        return int(self._q.nbytes + self._scale.nbytes + self._err.nbytes + self._norm.nbytes)

    def append(self, row: NDArray[np.floating]) -> None:
        """Keep a 16-bit copy of ``row`` (float32 or float64, length ``dim``)."""
        r = np.asarray(row, dtype=np.float64)
        if r.shape != (self.dim,):
            raise ValueError(f"a row of shape {r.shape}, expected ({self.dim},)")
        if self._n == self._q.shape[0]:
            self._grow(max(64, 2 * self._n))
        top = float(np.abs(r).max()) if r.size else 0.0
        scale = np.float32(top / _TOP) if top > 0 and np.isfinite(top) else np.float32(1.0)
        q = np.clip(np.rint(r / np.float64(scale)), -_TOP, _TOP).astype(np.int16)
        approx = np.float64(scale) * q  # exact in float64 (24-bit × 16-bit mantissas)
        i = self._n
        self._q[i], self._scale[i] = q, scale
        self._err[i] = float(np.abs(r - approx).sum())
        self._norm[i] = float(np.abs(approx).sum())
        self._n += 1

    def clear(self) -> None:
        self._n = 0

    def bounds(self, x: NDArray[np.floating]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(lower, upper)`` with ``lower[i] ≤ ‖x − row_i‖₁ ≤ upper[i]`` for every row.

        The pass compares ``x`` rounded to float32; for a float64 ``x`` the rounding's
        own L1 size widens the interval.
        """
        x64 = np.asarray(x, dtype=np.float64)
        xv = np.ascontiguousarray(x64, dtype=np.float32)
        x32 = xv.astype(np.float64)
        approx = coarse_l1(xv, self._q, self._scale, self._n)
        slack = _SLACK * (float(np.abs(x32).sum()) + self._norm[: self._n])
        width = self._err[: self._n] + slack + float(np.abs(x64 - x32).sum())
        return approx - width, approx + width

    def _grow(self, size: int) -> None:
        q = np.zeros((size, self.dim), dtype=np.int16)
        q[: self._n] = self._q[: self._n]
        self._q = q
        for name in ("_scale", "_err", "_norm"):
            old = getattr(self, name)
            new = np.zeros(size, dtype=old.dtype)
            new[: self._n] = old[: self._n]
            setattr(self, name, new)

"""16- or 8-bit copies of a growing set of rows, with exact bounds on L1 distances to them.

The default learner measures every new object against all the objects asked about
so far (one L1 pass per insertion). In the dimensions of HMP features that pass is
memory-bound and grows with the answers: at the paper's scale, a 10 % budget means
~4,000 rows of 42,000 float32 per insertion. Triangle-inequality pruning (pivots,
the rows' own centers) was measured to rule out too few rows in these dimensions
(``benchmarks/README.md``).

:class:`CoarseRows` keeps each row ``r`` as ``r̂ = s·q`` (``q`` int16, one float32
scale ``s = max|r| / 32767`` per row; or int8 and ``max|r| / 127``) together with
``e = ‖r − r̂‖₁``, computed once in
float64. For any query ``x`` the triangle inequality gives

    ‖x − r̂‖₁ − e ≤ ‖x − r‖₁ ≤ ‖x − r̂‖₁ + e,

and :func:`~oscl_core.cluster.kernels.coarse_l1` computes ‖x − r̂‖₁ reading two
bytes per element (or one) instead of four, with its own rounding bounded.
:meth:`CoarseRows.bounds` returns
the interval; a caller measures exactly only the rows whose interval leaves a
decision open (the learner: the rows that may be nearer than θ, and the candidates
for its k nearest answers), so every decision equals the full exact pass's.

Why 16 bits: the bound is the worst case over all queries, d·s/4 on average, while
the real error of a query mostly cancels (~√d times smaller). With 8 bits the
interval was ±0.75 % of the distance at d = 42,000, and since the distances of
such vectors concentrate, a third of the rows stayed open (measured on the
51-class synthetic stream of ``benchmarks/insertion.py``): the pass got only 20 %
cheaper. With 16 bits it is ±0.003 % and 2 % of the rows stay open.

The answer's pass is the other way round: it asks whether a new answer beats each
object's k-th nearest answer, and on the same stream the median object is 25 %
farther from a new answer than from its own k-th, so the 8-bit interval leaves ~5 %
of the rows open; reading one byte per element is what pays there.

No library does this: FAISS's scalar quantiser and scikit-learn's neighbours give
approximate or exact *results*, not certified bounds that let the caller keep its
own exact arithmetic.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from numpy.typing import NDArray

from ..cluster._store import RowStore
from ..cluster.kernels import COARSE_ROUNDING, coarse_l1, quantise_row

__all__ = ["CoarseRows", "insertion_open_rows"]

_BITS = (16, 8)

# Added to the relative rounding slack: the float64 sums of e and of the exact L1
# pass (≤ d · 2⁻⁵³ of their terms' sum) are far below it, but a bound must hold.
_EXTRA_SLACK = 1e-9

# Queries that bounds_many sends through one pass over the 16-bit rows: 8 of 42,000
# float32 are 1.3 MB, about what the caches keep beside the row being read.
_QUERIES_A_PASS = 8


class CoarseRows:
    """Rows ``append``-ed one at a time, kept as 16- or 8-bit copies with their L1 error.

    Parameters
    ----------
    dim : the length of every row.
    bits : 16 (int16 copies) or 8 (int8).
    """

    def __init__(self, dim: int, bits: int = 16) -> None:
        if bits not in _BITS:
            raise ValueError(f"bits must be 16 or 8, got {bits}")
        self.dim, self.bits = int(dim), bits
        self._n = 0
        # The copies grow without copying (a reserved mapping, as the features'): a
        # copy of every row of a paper-scale stream is 1.8 GB at 8 bits.
        self._q = RowStore(self.dim, np.dtype(np.int16 if bits == 16 else np.int8))
        self._slack = COARSE_ROUNDING[self._q.dtype] + _EXTRA_SLACK
        self._row = np.zeros(self.dim, dtype=self._q.dtype)  # a blank row to append
        self._scale = np.zeros(0, dtype=np.float32)
        self._err = np.zeros(0, dtype=np.float64)  # ‖r − r̂‖₁
        self._norm = np.zeros(0, dtype=np.float64)  # ‖r̂‖₁, for the rounding slack

    @classmethod
    def of(cls, X: NDArray[np.floating], rows: Iterable[int], bits: int = 16) -> CoarseRows:
        """Copies of the rows ``rows`` of ``X``, in that order."""
        out = cls(X.shape[1], bits)
        for u in rows:
            out.append(X[u])
        return out

    def __len__(self) -> int:
        return self._n

    @property
    def nbytes(self) -> int:
        return int(self._q.nbytes + (4 + 8 + 8) * self._n)  # + scale, error, norm

    def append(self, row: NDArray[np.floating]) -> None:
        """Keep a coarse copy of ``row`` (float32 or float64, length ``dim``)."""
        r = np.asarray(row)
        if r.shape != (self.dim,):
            raise ValueError(f"a row of shape {r.shape}, expected ({self.dim},)")
        if r.dtype not in (np.float32, np.float64):
            r = r.astype(np.float64)
        if self._n == self._scale.shape[0]:
            self._grow(max(64, 2 * self._n))
        i = self._n
        self._q.append(self._row)  # the next row, written in place below
        self._scale[i], self._err[i], self._norm[i] = quantise_row(r, self._q.row(i))
        self._n += 1

    def bounds(
        self, x: NDArray[np.floating], start: int = 0
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(lower, upper)`` with ``lower[i] ≤ ‖x − row_i‖₁ ≤ upper[i]`` for every row
        from ``start`` on.

        The pass compares ``x`` rounded to float32; for a float64 ``x`` the rounding's
        own L1 size widens the interval.
        """
        lower, upper = self.bounds_many(np.asarray(x)[None, :], start)
        return lower[0], upper[0]

    def bounds_many(
        self, xs: NDArray[np.floating], start: int = 0
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """:meth:`bounds` of each row of ``xs``, as two arrays of shape (len(xs), rows),
        in one pass over the copies (16-bit ones: ``coarse_l1`` of several queries)."""
        x64 = np.asarray(xs, dtype=np.float64)
        xv = np.ascontiguousarray(x64, dtype=np.float32)
        x32 = xv.astype(np.float64)
        rows = slice(start, self._n)
        Q, scale = self._q.view()[rows], self._scale[rows]
        if xv.shape[0] == 1 or self.bits == 8:
            approx = np.stack([coarse_l1(x, Q, scale, Q.shape[0]) for x in xv])
        else:  # (queries a pass at a time: beyond a few, they would not stay in cache)
            approx = np.concatenate(
                [
                    coarse_l1(xv[i : i + _QUERIES_A_PASS], Q, scale, Q.shape[0])
                    for i in range(0, xv.shape[0], _QUERIES_A_PASS)
                ]
            )
        x_norm = np.abs(x32).sum(axis=1)[:, None]
        slack = self._slack * (x_norm + self._norm[rows])
        width = self._err[rows] + slack + np.abs(x64 - x32).sum(axis=1)[:, None]
        return approx - width, approx + width

    def _grow(self, size: int) -> None:
        for name in ("_scale", "_err", "_norm"):
            old = getattr(self, name)
            new = np.zeros(size, dtype=old.dtype)
            new[: self._n] = old[: self._n]
            setattr(self, name, new)


def insertion_open_rows(
    lower: NDArray[np.float64],
    upper: NDArray[np.float64],
    theta: float,
    labelled: NDArray[np.int64],
    k: int,
) -> tuple[NDArray[np.int64], float | None]:
    """Which covered rows an insertion must measure exactly, from their bounds, so that
    its decisions equal the full exact pass's; and, where the bounds settle novelty, a
    stand-in distance that gives the same decision (else None: the exact minimum).

    ``lower``/``upper`` bound the new row's distances to the covered rows, ``theta``
    is the novelty threshold, ``labelled`` the positions of the answered rows among
    them, ``k`` the length of a neighbour list. Open rows: for the nearest covered row,
    those whose lower bound is at most the smallest upper bound; for novelty (is the
    nearest covered row farther than θ?), the rows whose lower bound is below θ, unless
    one upper bound settles it; for the k nearest answers, the answered rows whose lower
    bound is below the k-th smallest upper bound (every other row is provably farther
    than k of those). Decided thresholds keep a relative margin of 1e-9 so that the
    caller's log-scale comparison with θ cannot round the other way.
    """
    near, far = theta * (1.0 - 1e-9), theta * (1.0 + 1e-9)
    top = float(upper.min())
    need = lower <= top
    settled: float | None = None
    if top < near:
        settled = top  # some row is surely nearer than θ: not novel
    elif float(lower.min()) > far:
        settled = float(lower.min())  # every row is surely farther: novel
    else:
        need |= lower <= far
    if labelled.size > k:
        kth = float(np.partition(upper[labelled], k - 1)[k - 1])
        need[labelled[lower[labelled] <= kth]] = True
    else:
        need[labelled] = True
    return np.flatnonzero(need), settled

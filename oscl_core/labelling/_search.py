"""Whose neighbour lists a new answer enters: the answer's search over the stream.

An answer ``a`` enters the list of every object ``u`` whose k-th nearest answer is
farther than ``a`` (by (distance, vertex)); those objects' predictions are the only
ones it can change, so :class:`AnswerSearch` finds exactly them, and measures each
of their distances to ``a`` exactly.

In few dimensions the triangle inequality rules most objects out without measuring
them (:meth:`AnswerSearch.reach`). In the dimensions of HMP features it rules out a
tenth, so once the stream is long (rows × dims ≥ the learner's ``coarse_min_work``)
the search reads 8-bit copies of every object instead (:class:`CoarseRows`: a
quarter of the bytes, and a quarter of the raw features' memory) and measures only
the objects whose certified lower bound does not rule them out, ~1–2 % of them on
the 51-class stream of ``benchmarks/insertion.py``: the same lists either way.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..cluster.kernels import InverseCityBlock
from ._coarse import CoarseRows
from ._neighbours import NeighbourLists

__all__ = ["AnswerSearch"]


class AnswerSearch:
    """The objects a new answer's distance enters the k-nearest-answer lists of.

    Parameters
    ----------
    lists : the learner's lists (read here, never written).
    metric : its L1 kernel.
    """

    def __init__(self, lists: NeighbourLists, metric: InverseCityBlock) -> None:
        self.lists, self.metric = lists, metric
        # 8-bit copies of every row, built on the first search that is long enough
        # (one pass over the stream, after a restart too) and kept up with insertions.
        self.every: CoarseRows | None = None

    def inserted(self, X: NDArray[np.floating[Any]], v: int) -> None:
        """Row ``v`` of ``X`` is new."""
        if self.every is not None:
            self.every.append(X[v])

    def entering(
        self,
        a: int,
        X: NDArray[np.floating[Any]],
        others: NDArray[np.int64],
        coarse_min_work: int,
    ) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
        """The vertices whose lists the new answer ``a`` enters, ascending, with their
        exact distances to ``a``; ``others`` are the answers already in the lists."""
        n, dim = X.shape
        if n * dim >= coarse_min_work and dim >= 64:
            if self.every is None:
                self.every = CoarseRows.of(X, range(n), bits=8)
            lower, _ = self.every.bounds(X[a])
            candidates = np.flatnonzero(lower <= self.lists.dist[:n, -1]).astype(np.int64)
        else:
            candidates = self.reach(a, X, others)
        return self._measure(a, X, candidates)

    def reach(
        self, a: int, X: NDArray[np.floating[Any]], others: NDArray[np.int64]
    ) -> NDArray[np.int64]:
        """Vertices whose lists a new answer ``a`` may enter (a superset).

        For u with nearest answer p at D₁ and k-th at D_k: d(a, u) ≥ d(a, p) − D₁
        (triangle inequality), so ``a`` can enter only if d(a, p) − D₁ < D_k.
        """
        n = X.shape[0]
        nn, nd = self.lists.idx[:n], self.lists.dist[:n]
        reach = nd[:, -1] == np.inf  # fewer than k answers: always reachable
        if others.size:
            to_answer = np.full(n + 1, np.inf)  # index −1 (no answer) reads the last: inf
            to_answer[others] = self.metric.l1(X[a], X, others)
            reach |= to_answer[nn[:, 0]] - nd[:, 0] < nd[:, -1]
        reach[a] = True
        return np.flatnonzero(reach).astype(np.int64)

    def _measure(
        self, a: int, X: NDArray[np.floating[Any]], rows: NDArray[np.int64]
    ) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
        """Of ``rows``, those whose k-th answer ``a`` beats by (distance, vertex)."""
        if rows.size == 0:
            return rows, np.empty(0)
        d = self.metric.l1(X[a], X, rows)
        last_i, last_d = self.lists.idx[rows, -1], self.lists.dist[rows, -1]
        beats = (last_i < 0) | (d < last_d) | ((d == last_d) & (a < last_i))
        return rows[beats], d[beats]

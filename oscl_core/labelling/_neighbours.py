"""Each vertex's k nearest answered vertices: the default learner's prediction state.

:class:`~oscl_core.labelling.active.ActiveLearner` labels a vertex from its ``k``
nearest human answers. :class:`NeighbourLists` keeps those lists, one row per vertex,
ascending by (L1 distance, vertex), padded with (−1, inf) while fewer than ``k``
answers exist, and remembers which rows changed since a store last read them
(:meth:`NeighbourLists.take_moved`), so that a restart reads the lists back
(:meth:`NeighbourLists.adopt`) instead of measuring every vertex against every
answer again.

Example
-------
>>> lists = NeighbourLists(k=2)
>>> lists.grow(3)
>>> lists.admit(0, np.array([0, 1, 2]), np.array([0.0, 0.5, 2.0]))
>>> lists.admit(2, np.array([1, 2]), np.array([0.25, 0.0]))
>>> lists.idx[1].tolist(), lists.dist[1].tolist()
([2, 0], [0.25, 0.5])
>>> lists.take_moved(3).tolist()
[0, 1, 2]
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..exceptions import StateError

__all__ = ["NeighbourLists", "top_k"]


class NeighbourLists:
    """Per vertex, its ``k`` nearest answered vertices (``idx``, −1: none) and their
    L1 distances (``dist``, float64, inf for −1); rows beyond the stream are padding.

    Parameters
    ----------
    k : the length of every list.
    """

    def __init__(self, k: int) -> None:
        self.k = int(k)
        self.idx = np.full((0, self.k), -1, dtype=np.int64)
        self.dist = np.full((0, self.k), np.inf, dtype=np.float64)
        # Rows whose lists moved since take_moved last read them (None: none yet), and
        # how many vertices it has accounted for: rows from there on are new.
        self._moved: set[int] | None = None
        self._seen = 0

    def grow(self, n: int) -> None:
        """Room for ``n`` vertices (by doubling: amortised O(k) per vertex)."""
        m = self.idx.shape[0]
        if m >= n:
            return
        size = max(n, 2 * m, 64)
        idx = np.full((size, self.k), -1, dtype=np.int64)
        dist = np.full((size, self.k), np.inf, dtype=np.float64)
        idx[:m], dist[:m] = self.idx, self.dist
        self.idx, self.dist = idx, dist

    def holding(self, vertices: NDArray[np.int64], n: int) -> NDArray[np.int64]:
        """The vertices below ``n`` whose lists hold any of ``vertices``, ascending."""
        return np.flatnonzero(np.isin(self.idx[:n], vertices).any(axis=1)).astype(np.int64)

    def admit(self, a: int, rows: NDArray[np.int64], dist: NDArray[np.float64]) -> None:
        """Enter the new answer ``a`` at distances ``dist`` into the lists of ``rows``
        (each of which it beats the k-th of: the caller has checked)."""
        self.note_moved(rows.tolist())
        for u, du in zip(rows.tolist(), dist.tolist(), strict=True):
            row_i, row_d = self.idx[u], self.dist[u]
            # Insert at the place of (du, a) in the (distance, vertex) order.
            pos = 0
            while pos < self.k and row_i[pos] >= 0 and (row_d[pos], row_i[pos]) < (du, a):
                pos += 1
            row_i[pos + 1 :] = row_i[pos:-1].copy()
            row_d[pos + 1 :] = row_d[pos:-1].copy()
            row_i[pos], row_d[pos] = a, du

    def put(self, u: int, idx: NDArray[np.int64], dist: NDArray[np.float64]) -> None:
        """Replace the list of ``u`` (a new vertex's, or one recomputed)."""
        self.idx[u], self.dist[u] = idx, dist

    # ------------------------------------------------------------ what moved
    def note_moved(self, rows: Iterable[int]) -> None:
        if self._moved is None:
            self._moved = set()
        self._moved.update(rows)

    def take_moved(self, n: int) -> NDArray[np.int64]:
        """The rows changed since the last call (and every row new since then, up to
        ``n``), ascending; and forget them."""
        moved = self._moved if self._moved is not None else set()
        moved.update(range(self._seen, n))
        self._moved, self._seen = None, n
        return np.array(sorted(moved), dtype=np.int64)

    def settle(self, n: int, *, keep_noted: bool = False) -> None:
        """The first ``n`` rows are as a store has them: none is due, or (``keep_noted``)
        only the rows noted as moved so far."""
        if not keep_noted:
            self._moved = None
        self._seen = n

    # ---------------------------------------------------------- stored lists
    def adopt(
        self,
        given: tuple[NDArray[Any], NDArray[Any], NDArray[Any]],
        n: int,
        answered: NDArray[np.bool_],
    ) -> NDArray[np.int64]:
        """Take the lists ``given`` as ``(vertices, distances, known)`` for the rows
        marked known; return the rows to recompute. ``answered[v]``: whether vertex
        ``v`` has a human answer now.

        A row is taken only if it can be the current list: min(k, answers) answered
        vertices, then (−1, inf) padding, ascending by (distance, vertex) with finite
        non-negative distances. That is O(n · k); checking the distances themselves
        would be the O(n · answers · d) work the lists are kept to avoid, so a list
        that passes is trusted (the store writes it with the answers it follows).
        """
        idx = np.asarray(given[0], dtype=np.int64)
        dist = np.asarray(given[1], dtype=np.float64)
        known = np.asarray(given[2], dtype=np.bool_)
        k = self.k
        if idx.shape != (n, k) or dist.shape != (n, k) or known.shape != (n,):
            raise StateError(
                f"neighbour lists of shape {idx.shape}, {dist.shape}, {known.shape} "
                f"for {n} vertices and k = {k}"
            )
        filled = idx >= 0
        m = min(k, int(answered[:n].sum()))
        ok = known & (filled == (np.arange(k) < m)).all(axis=1)
        safe = np.where(filled & (idx < n), idx, 0)
        ok &= (~filled | ((idx < n) & answered[safe])).all(axis=1)
        good_d = np.where(filled, np.isfinite(dist) & (dist >= 0), dist == np.inf)
        ok &= good_d.all(axis=1)
        d0, d1, i0, i1 = dist[:, :-1], dist[:, 1:], idx[:, :-1], idx[:, 1:]
        ascending = ~filled[:, 1:] | (d0 < d1) | ((d0 == d1) & (i0 < i1))
        ok &= ascending.all(axis=1)
        self.idx[:n][ok] = idx[ok]
        self.dist[:n][ok] = dist[ok]
        return np.flatnonzero(~ok).astype(np.int64)


def top_k(
    rows: NDArray[np.int64], d: NDArray[np.float64], k: int
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """The k nearest of ``rows`` by (distance, vertex), padded with (−1, inf)."""
    order = np.lexsort((rows, d))[:k]
    idx = np.full(k, -1, dtype=np.int64)
    dist = np.full(k, np.inf, dtype=np.float64)
    idx[: order.size], dist[: order.size] = rows[order], d[order]
    return idx, dist

"""Online Star Clustering (Aslam, Pelekhov, Rus), the paper's baseline (Sec. IV-A).

The "fast" dominant-center version as the authors ran it
(``Galaxy::normal_osc_insert`` with ``oscInsert``/``oscUpdate``; REFERENCE.md §2):

* the thresholded graph G_ϑ has an edge u–v iff s(u, v) > ϑ (strict, as Galaxy);
  the neighbours of a new vertex are found by one vectorised kernel pass over
  every stored vertex (the C++ looped in O(t·d) per insertion too, one pair at a time);
* insertion and update process vertices in order of degree through a max-heap
  whose priority is the degree *at push time* (the C++ pushed copies);
  equal priorities leave the heap in the order libstdc++'s ``std::priority_queue``
  gives them, which we reproduce exactly (:class:`_StdPriorityQueue`), so ties
  break as in the compiled C++;
* a popped satellite with a higher degree than every adjacent center becomes a
  center and "breaks" those centers: they become its satellites, and the
  satellites they dominated are re-queued;
* a satellite may be adjacent to several centers but belongs to its *dominant*
  one (maximal degree, lowest id on ties), which defines the partition;
* deletion follows Aslam's fast delete (only ``clustering/`` in the C++ had it).

Label queries (paper Sec. IV-C, REFERENCE.md §2.4): every vertex that becomes a
center for the first time is queried; a center that is later broken stays counted.

Example
-------
>>> import numpy as np
>>> X = np.array([[0.0], [0.1], [0.2], [5.0]])
>>> osc = OnlineStarClustering(theta=2.0, dtype="float64", xi=0.0)
>>> [e.queries for e in map(osc.insert, X)]
[(0,), (), (), (3,)]
>>> osc.partition().tolist()
[0, 0, 0, 3]
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from .._validation import Flag, Options, Param
from ..exceptions import StateError
from ._graph import StreamGraph, to_similarity
from .events import Dissolved, InsertEvent, Move, Promoted, Role

__all__ = ["OnlineStarClustering"]


class _StdPriorityQueue:
    """Max-heap with the exact sift order of libstdc++'s ``push_heap``/``pop_heap``.

    Written by hand because Python's ``heapq`` orders equal keys differently, and
    the order of equal degrees decides OSC's ties. Items are (priority, vertex);
    only the priority is compared, like the C++ ``operator<`` on degree.
    """

    __slots__ = ("_h",)

    def __init__(self) -> None:
        self._h: list[tuple[int, int]] = []

    def __bool__(self) -> bool:
        return bool(self._h)

    def __len__(self) -> int:
        return len(self._h)

    def _sift_up(self, hole: int, top: int, value: tuple[int, int]) -> None:
        h = self._h
        parent = (hole - 1) // 2
        while hole > top and h[parent][0] < value[0]:
            h[hole] = h[parent]
            hole = parent
            parent = (hole - 1) // 2
        h[hole] = value

    def push(self, priority: int, vertex: int) -> None:
        self._h.append((priority, vertex))
        self._sift_up(len(self._h) - 1, 0, (priority, vertex))

    def pop(self) -> int:
        h = self._h
        top = h[0]
        value = h[-1]
        h[-1] = top
        n = len(h) - 1  # __adjust_heap over [0, n)
        hole = child = 0
        while child < (n - 1) // 2:
            child = 2 * (child + 1)
            if h[child][0] < h[child - 1][0]:
                child -= 1
            h[hole] = h[child]
            hole = child
        if n % 2 == 0 and n >= 2 and child == (n - 2) // 2:
            child = 2 * (child + 1)
            h[hole] = h[child - 1]
            hole = child - 1
        if n:
            self._sift_up(hole, 0, value)
        h.pop()
        return top[1]


class OnlineStarClustering(StreamGraph):
    """Online Star Clustering on the thresholded similarity graph.

    Parameters
    ----------
    theta : ϑ, the similarity threshold of G_ϑ (paper: 0.009 for ICB on RGB-D HMP features).
    kernel, xi, sigma, dtype, capacity, backend : as for
        :class:`~oscl_core.cluster.exemplar.ExemplarClusterer`.
    """

    _allows_detached = True

    # ϑ > 0: an edge's similarity is stored as δ = 1/s, and s ≤ 0 is "not similar at all"
    _parameter_table: ClassVar[dict[str, Param | Options | Flag]] = {
        "theta": Param(float, 0.0, low_open=True)
    }

    def __init__(
        self,
        theta: float = 0.009,
        *,
        kernel: str = "icb",
        xi: float = 1e-6,
        sigma: float = 1.0,
        dtype: str = "float32",
        capacity: int = 0,
        backend: str = "numba",
    ) -> None:
        self.theta = theta
        super().__init__(  # checks every parameter, theta and the base's
            kernel=kernel, xi=xi, sigma=sigma, dtype=dtype, capacity=capacity, backend=backend
        )
        self._adj: list[dict[int, float]] = []  # neighbour -> similarity
        self._adjc: list[set[int]] = []  # adjacent centers (satellites only)
        self._deleted = np.zeros(0, dtype=np.bool_)
        self._heap = _StdPriorityQueue()
        self._in_q: set[int] = set()
        self._before: dict[int, int] = {}

    # ---------------------------------------------------------------- reading
    def degree(self, vertex: int) -> int:
        return len(self._adj[self.check_vertex(vertex)])

    def neighbours(self, vertex: int) -> dict[int, float]:
        """Neighbours of ``vertex`` in G_ϑ with their similarities."""
        return dict(sorted(self._adj[self.check_vertex(vertex)].items()))

    def edges(self) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]]:
        """Every edge of G_ϑ once (u < v) as arrays ``(u, v, similarity)``."""
        us, vs, ws = [], [], []
        for u, nb in enumerate(self._adj):
            for v, w in nb.items():
                if u < v:
                    us.append(u)
                    vs.append(v)
                    ws.append(w)
        return (np.asarray(us, np.int64), np.asarray(vs, np.int64), np.asarray(ws, np.float64))

    def _is_deleted(self, vertex: int) -> bool:
        return bool(self._deleted[vertex])

    def predict(self, x: Any) -> int:
        """The center a vector would belong to now: its dominant adjacent center in G_ϑ
        (maximal degree, lowest id on ties), −1 if no center is adjacent (inserted, it
        would be promoted or wait for one); reads only.

        Inserting it adds one edge to every adjacent center, so their order by degree,
        and with it the dominant one, is the order they have now.
        """
        xv = self._accept(x)
        if len(self) == 0:
            return -1
        assert self._store is not None
        alive = np.flatnonzero(~self._deleted)
        s = self.kernel.similarity(xv, self._store.view(), alive)
        near = alive[s > self.theta]
        best, best_deg = -1, -1
        for c in near[self._center.a[near] == near].tolist():  # ascending ids
            if len(self._adj[c]) > best_deg:
                best, best_deg = c, len(self._adj[c])
        return best

    # --------------------------------------------------------------- mutation
    def _touch(self, v: int) -> None:
        self._before.setdefault(v, int(self._center.a[v]))

    def _push(self, v: int) -> None:
        if v not in self._in_q:
            self._in_q.add(v)
            self._heap.push(len(self._adj[v]), v)

    def _dominant(self, v: int) -> int:
        """The adjacent center of maximal degree; lowest id among equals (std::set order)."""
        best, best_deg = -1, -1
        for c in sorted(self._adjc[v]):
            if len(self._adj[c]) > best_deg:
                best, best_deg = c, len(self._adj[c])
        return best

    def _set_dom(self, v: int, center: int) -> None:
        self._touch(v)
        self._detach(v)
        if center < 0:
            self._center.a[v] = -1
        else:
            self._attach(v, center, 1.0 / self._adj[v][center])

    def _promote(self, v: int) -> None:
        self._touch(v)
        self._detach(v)
        self._make_center(v)
        self._queried.a[v] = True
        for n in self._adj[v]:
            self._adjc[n].add(v)

    def insert(self, x: Any) -> InsertEvent:
        """Insert one vector: link it in G_ϑ, then restore the star cover (fastInsert)."""
        xv = self._accept(x)
        queried_before = self._queried.a.copy()
        a = self._append(xv)
        assert self._store is not None
        self._center.a[a] = -1
        self._adj.append({})
        self._adjc.append(set())
        self._deleted = np.append(self._deleted, False)
        self._before = {a: -1}

        if a > 0:
            X = self._store.view()
            alive = np.flatnonzero(~self._deleted[:a])
            s = self.kernel.similarity(xv, X, alive)
            for b, sb in zip(
                alive[s > self.theta].tolist(), s[s > self.theta].tolist(), strict=True
            ):
                self._adj[a][b] = sb
                self._adj[b][a] = sb
                if self._center.a[b] == b:
                    self._adjc[a].add(b)
                else:
                    dom = int(self._center.a[b])
                    if dom < 0 or len(self._adj[b]) > len(self._adj[dom]):
                        self._push(b)
        if not self._adjc[a]:
            self._push(a)
        else:
            lam = self._dominant(a)
            self._set_dom(a, lam)
            if len(self._adj[a]) > len(self._adj[lam]):
                self._push(a)
        dissolved = self._update()
        return self._event(a, np.append(queried_before, False), dissolved)

    def _update(self) -> list[int]:
        """fastUpdate: settle queued vertices in order of (stale) degree."""
        broken: list[int] = []
        while self._heap:
            phi = self._heap.pop()
            self._in_q.discard(phi)
            if self._center.a[phi] == phi:
                continue  # already a center (cannot happen with the C++ push rules)
            if not self._adjc[phi]:
                self._promote(phi)
                continue
            lam = self._dominant(phi)
            if len(self._adj[lam]) >= len(self._adj[phi]):
                if self._center.a[phi] != lam:
                    self._set_dom(phi, lam)
                continue
            self._promote(phi)
            for d in sorted(self._adjc[phi]):  # break every adjacent star
                self._touch(d)
                self._unmake_center(d)
                for n in self._adj[d]:
                    self._adjc[n].discard(d)
                for s in sorted(self._sats.pop(d)):
                    self._touch(s)
                    self._center.a[s] = -1
                    self._push(s)
                self._attach(d, phi, 1.0 / self._adj[d][phi])
                broken.append(d)
            self._adjc[phi].clear()
        return broken

    def _event(self, a: int, queried_before: NDArray[np.bool_], broken: list[int]) -> InsertEvent:
        center = self._center.a
        moved, promoted = [], []
        for v, old in sorted(self._before.items()):
            new = int(center[v])
            if new == v and old != v and v != a:
                promoted.append(Promoted(v, old))
            elif new != v and new != old and v != a and old != v:
                moved.append(Move(v, old, new, to_similarity(float(self._stored.a[v]))))
        dissolved = tuple(
            Dissolved(d, int(center[d]), to_similarity(float(self._stored.a[d])))
            for d in sorted(set(broken))
            if center[d] != d
        )
        queries = tuple(int(v) for v in np.flatnonzero(self._queried.a & ~queried_before))
        self._before = {}
        role = Role.CENTER if center[a] == a else Role.SATELLITE
        return InsertEvent(
            a, role, int(center[a]), tuple(moved), dissolved, tuple(promoted), queries, selected=0
        )

    def delete(self, vertex: int) -> InsertEvent:
        """Remove a vertex (Aslam's fast delete) and restore the star cover.

        The vertex keeps its id (ids are stream indices) but leaves the graph:
        it has no role, no edges, and later insertions ignore it.
        """
        a = self.check_vertex(vertex)
        queried_before = self._queried.a.copy()
        self._before = {}
        was_center = self._center.a[a] == a
        nbrs = sorted(self._adj[a])
        for b in nbrs:
            del self._adj[b][a]
            self._adjc[b].discard(a)
        if was_center:
            self._unmake_center(a)
            for s in sorted(self._sats.pop(a)):
                self._touch(s)
                self._center.a[s] = -1
                self._push(s)
        else:
            self._detach(a)
        self._adj[a] = {}
        self._adjc[a] = set()
        self._center.a[a] = -1
        self._deleted[a] = True
        for b in nbrs:  # a center that lost an edge may now be outranked by a satellite
            if self._center.a[b] == b:
                for s in sorted(self._sats[b]):
                    if len(self._adj[s]) > len(self._adj[b]):
                        self._push(s)
            elif self._center.a[b] < 0:
                self._push(b)
        broken = self._update()
        event = self._event(a, queried_before, broken)
        return InsertEvent(
            a, Role.SATELLITE, -1, event.moved, event.dissolved, event.promoted, event.queries
        )

    # ------------------------------------------------------------------ state
    def _extra_state(self) -> dict[str, NDArray[Any]]:
        u, v, w = self.edges()
        adjc_ptr = np.cumsum([0] + [len(s) for s in self._adjc]).astype(np.int64)
        adjc_idx = np.asarray([c for s in self._adjc for c in sorted(s)], dtype=np.int64)
        return {
            "edge_u": u,
            "edge_v": v,
            "edge_w": w,
            "adjc_ptr": adjc_ptr,
            "adjc_idx": adjc_idx,
            "deleted": self._deleted.copy(),
        }

    def _load_extra_state(self, state: Any) -> None:
        n = len(self)
        try:
            u = np.asarray(state["edge_u"], np.int64)
            v = np.asarray(state["edge_v"], np.int64)
            w = np.asarray(state["edge_w"], np.float64)
            ptr = np.asarray(state["adjc_ptr"], np.int64)
            idx = np.asarray(state["adjc_idx"], np.int64)
            deleted = np.asarray(state["deleted"], np.bool_)
        except KeyError as exc:
            raise StateError(f"OSC state lacks {exc}") from exc
        if ptr.shape != (n + 1,) or deleted.shape != (n,):
            raise StateError("OSC state arrays disagree on the number of vertices")
        self._adj = [{} for _ in range(n)]
        for a, b, s in zip(u.tolist(), v.tolist(), w.tolist(), strict=True):
            self._adj[a][b] = s
            self._adj[b][a] = s
        self._adjc = [set(idx[ptr[i] : ptr[i + 1]].tolist()) for i in range(n)]
        self._deleted = deleted.copy()
        # deleted vertices and satellites without a center are not cluster members
        for d in np.flatnonzero(deleted).tolist():
            c = int(self._center.a[d])
            if c >= 0 and c != d:
                self._sats[c].discard(d)

"""Online exemplar clustering: the paper's Algorithm 1, as the authors' code runs it.

Tao, Triebel, Cremers, "Semi-supervised Online Learning for Efficient
Classification of Objects in 3D Data Streams", IROS 2015, Sec. V; the
reference behaviour is ``Galaxy::nearest_neighbors_insert`` ("Variant A",
REFERENCE.md §1.3), which reproduces every conformance partition of the C++.

Where the paper and the code differ, the default follows the code:

===================================  =============================  ==========================
point                                paper                          default here (= C++ A)
===================================  =============================  ==========================
ω_t (Eq. 9)                          ω(1 − e^{−τt})                 ceil(ω(1 − e^{−τ_ω i} + 1e−52)),
                                                                    i = 0-based index, so ω_t ≥ 1
q (Eq. 10, line 4)                   the ⌊q_t·C_t⌋ most similar     every center with
                                     centers                        s(v,c) > q_t·s(v,c_max), q_t =
                                                                    q(1 − e^{−τ_q i} + 1e−52);
                                                                    ``selection="fraction"`` gives
                                                                    the paper's reading
z̄ (line 5)                           t / C_t                        t (with v) / C (before v)
Eq. 8 right-hand side                s(u, ĉ)                        s(u, ĉ) as *stored* on u when
                                                                    it was last attached
Recluster (lines 12–13)              inside the loop, whenever      only once the new cluster
                                     z̄ > ω_t                        exists; for every selected
                                                                    center except an untouched
                                                                    c_max, ascending id, target =
                                                                    closest current center (v
                                                                    included), cascading
Recluster bound                      ω_min                          ω_t
start-up                             silent                         vertex 0 is a center; a new
                                                                    center needs ≥ ω_t marked
                                                                    satellites and z̄ > ω_t
===================================  =============================  ==========================

Two deliberate departures from the C++, both invisible on its conformance streams:

* ties: the C++ keys centers by distance in an ordered map, so of two centers at
  exactly the same distance the later one survives and the other vanishes from
  that insertion; here centers are sorted stably (ties keep id order, none is
  dropped, and c_max is the lowest id among the closest);
* the Recluster target search starts from +inf, not from the C++'s 1e5 cap.

Similarities enter only through the kernel's dissimilarity δ = 1/s (for the
inverse city block, δ = L1 + ξ); every test of Algorithm 1 is a ratio test and
reads the same in δ (see :mod:`oscl_core.cluster.kernels`).

Example
-------
>>> import numpy as np
>>> X = np.array([[0.0], [0.1], [5.0], [5.1], [0.05]])
>>> oc = ExemplarClusterer(omega=1, dtype="float64", xi=0.0)
>>> [(e.vertex, str(e.role), e.center) for e in map(oc.insert, X)]
[(0, 'center', 0), (1, 'satellite', 0), (2, 'satellite', 0), (3, 'center', 3), (4, 'center', 4)]
>>> oc.satellites(3), oc.satellites(4)
([2], [1])
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numba
import numpy as np
from numpy.typing import NDArray

from .._validation import Flag, Options, Param
from ._graph import StreamGraph, to_similarity
from .events import Dissolved, InsertEvent, Move, Role
from .kernels import _FASTMATH, _PARALLEL_MIN_WORK, InverseCityBlock, _l1, all_rows

__all__ = ["ExemplarClusterer"]

# Slack on the triangle-inequality bound so that float rounding can never prune
# a satellite that the exact Eq. (8) test would mark. Distances are summed in
# float64 from exact float32/float64 differences: relative error ≲ 1e-11.
_PRUNE_SLACK = 1e-9


@numba.njit(fastmath=_FASTMATH, inline="always", cache=True)
def _mark_one(
    X: Any, x: Any, u: int, r: float, stored: float, d_min: float, xi: float, prune: bool
) -> tuple[bool, float]:  # pragma: no cover - compiled
    """Eq. (8) for one satellite u: mark iff δ(v,u)·r < δ(u,ĉ) (stored).

    With ``prune``, L1's triangle inequality δ(v,u) − ξ ≥ |δ(v,ĉ) − δ(u,ĉ)| first
    bounds the left side from below; if even the bound fails Eq. (8) (with slack
    for rounding), u cannot be marked and its distance is not computed.
    """
    if not r > 0.0:  # NaN: δ_min = δ(v,ĉ) = 0, nothing is marked (C++ behaviour)
        return False, np.nan
    if prune:
        bound = (abs(r * d_min - stored) + xi) * r
        if bound > stored * (1.0 + _PRUNE_SLACK):
            return False, np.nan
    d = _l1(x, X[u]) + xi
    return d * r < stored, d


@numba.njit(fastmath=_FASTMATH, cache=True, nogil=True)
def _mark_l1_serial(X, x, cand, r, stored, d_min, xi, prune, hit, d_out):  # type: ignore[no-untyped-def]  # pragma: no cover
    for k in range(cand.shape[0]):
        hit[k], d_out[k] = _mark_one(X, x, cand[k], r[k], stored[k], d_min, xi, prune)


@numba.njit(fastmath=_FASTMATH, parallel=True, cache=True, nogil=True)
def _mark_l1_parallel(X, x, cand, r, stored, d_min, xi, prune, hit, d_out):  # type: ignore[no-untyped-def]  # pragma: no cover
    for k in numba.prange(cand.shape[0]):
        hit[k], d_out[k] = _mark_one(X, x, cand[k], r[k], stored[k], d_min, xi, prune)


class ExemplarClusterer(StreamGraph):
    """The paper's online exemplar clustering (Algorithm 1, Variant A of the C++).

    Parameters
    ----------
    omega : ω_min, the lower bound on the average cluster size (paper: 25).
    q : the nearest-center ratio q of Eq. (10) (paper: 0.9).
    tau_omega, tau_q : the damping τ of Eqs. (9) and (10) (paper and code: 0.0002).
    selection : ``"ratio"`` (code: s(v,c) > q_t·s(v,c_max)) or ``"fraction"``
        (paper's text: the ⌊q_t·C⌋ most similar centers, at least one).
    kernel, xi, sigma : similarity kernel (``icb``, ``gaussian``, ``cosine``) and its parameter.
    dtype : storage precision of the vectors (``float32`` or ``float64``).
    capacity : expected number of vectors (only a hint; the store grows without copies).
    prune : skip the distance computations that L1's triangle inequality proves
        cannot pass Eq. (8) (exact: the same graph with or without; ICB kernel only).
    backend : ``numba`` (fused, multi-core) or ``numpy`` (plain reference).
    """

    _parameter_table: ClassVar[dict[str, Param | Options | Flag]] = {
        "omega": Param(int, 1),
        "q": Param(float, 0.0, 1.0, low_open=True),
        "tau_omega": Param(float, 0.0),
        "tau_q": Param(float, 0.0),
        "selection": Options(("ratio", "fraction")),
        "prune": Flag(),
    }

    def __init__(
        self,
        omega: int = 25,
        q: float = 0.9,
        tau_omega: float = 2e-4,
        tau_q: float = 2e-4,
        *,
        selection: str = "ratio",
        kernel: str = "icb",
        xi: float = 1e-6,
        sigma: float = 1.0,
        dtype: str = "float32",
        capacity: int = 0,
        prune: bool = True,
        backend: str = "numba",
    ) -> None:
        self.omega = omega
        self.q = q
        self.tau_omega = tau_omega
        self.tau_q = tau_q
        self.selection = selection
        self.prune = prune
        super().__init__(  # checks every parameter, these and the base's
            kernel=kernel, xi=xi, sigma=sigma, dtype=dtype, capacity=capacity, backend=backend
        )
        self._l1_prunable = isinstance(self.kernel, InverseCityBlock)
        self._fused = self._l1_prunable and backend == "numba"
        self._ratio = np.zeros(1024)

    # ------------------------------------------------------------- schedules
    def omega_t(self, i: int) -> int:
        """Eq. (9) with the code's ceiling: ω_t = ⌈ω(1 − e^{−τ_ω i} + 1e−52)⌉ ≥ 1 for i ≥ 1."""
        return math.ceil(self.omega * (1.0 - math.exp(-self.tau_omega * i) + 1e-52))

    def q_t(self, i: int) -> float:
        """Eq. (10): q_t = q(1 − e^{−τ_q i} + 1e−52); ≈ 0 early (all centers examined)."""
        return self.q * (1.0 - math.exp(-self.tau_q * i) + 1e-52)

    # ------------------------------------------------------------- selection
    def _n_selected(self, d_sorted: NDArray[np.float64], qf: float) -> int:
        """How many of the centers, sorted by ascending δ, MostSimilarExemplars keeps.

        The one hook where the paper's and the code's reading of q differ.
        """
        if self.selection == "fraction":
            return max(1, math.floor(qf * int(d_sorted.shape[0])))
        # s(v,c) > q_t·s(v,c_max)  ⇔  δ(v,c) < δ_min / q_t (strict), c_max always kept.
        threshold = d_sorted[0] / qf
        return max(1, int(np.searchsorted(d_sorted, threshold, side="left")))

    # ------------------------------------------------------------- insertion
    def predict(self, x: Any) -> int:
        """The most similar center (the c_max of Algorithm 1; lowest id on ties), −1 while
        the graph is empty; reads only. Inserted, the vector joins it or becomes a center.
        """
        xv = self._accept(x)
        if len(self) == 0:
            return -1
        assert self._store is not None
        dc = self.kernel.dissimilarity(xv, self._store.view(), self._centers)
        return int(self._centers[int(np.argmin(dc))])  # first minimum: the lowest id

    def insert(self, x: Any) -> InsertEvent:
        """Insert one vector (Algorithm 1) and return what changed.

        Raises :class:`~oscl_core.exceptions.InvalidInputError` (wrong length,
        NaN/inf, not a vector) before anything is stored.
        """
        xv = self._accept(x)
        v = self._append(xv)
        if v == 0:
            self._make_center(0)
            self._queried.a[0] = True
            return InsertEvent(vertex=0, role=Role.CENTER, center=0, queries=(0,), selected=0)

        assert self._store is not None
        X = self._store.view()
        i, t = v, v + 1
        omega_t = self.omega_t(i)
        centers = self._centers
        attr_flag = omega_t * centers.shape[0] < t  # z̄ = t / C > ω_t  (line 5)

        qf = self.q_t(i)
        dc = self.kernel.dissimilarity(xv, X, centers)
        order = np.argsort(dc, kind="stable")
        d_sorted = dc[order]
        d_min = float(d_sorted[0])
        c_max = int(centers[order[0]])
        m = self._n_selected(d_sorted, qf)
        sel_pos = order[:m]

        # Lines 7–11, Eqs. (7)/(8): mark u iff δ(v,u)·δ(v,ĉ)/δ_min < δ(u,ĉ) (stored).
        marked, d_marked, losers = self._mark(xv, X, centers, dc, sel_pos, d_min)

        if attr_flag and marked.shape[0] + 1 > omega_t:  # line 14
            return self._new_cluster(
                v, X, marked, d_marked, losers, centers[sel_pos], c_max, omega_t, m
            )
        # Lines 20–21: nothing marked is changed; v joins c_max.
        self._attach(v, c_max, d_min)
        return InsertEvent(vertex=v, role=Role.SATELLITE, center=c_max, selected=m)

    def _mark(
        self,
        xv: NDArray[Any],
        X: NDArray[Any],
        centers: NDArray[np.int64],
        dc: NDArray[np.float64],
        sel_pos: NDArray[np.intp],
        d_min: float,
    ) -> tuple[NDArray[np.int64], NDArray[np.float64], set[int]]:
        """Marked satellites (ascending id), their δ to v, and the centers that lose some.

        The satellites of the selected centers are found with one vectorised pass
        over the center array instead of a Python walk over per-center sets: early
        in a stream q_t ≈ 0 selects every center, i.e. every stored vertex.
        """
        v = X.shape[0] - 1
        sel = centers[sel_pos]
        with np.errstate(invalid="ignore", divide="ignore"):
            # r = δ(v,ĉ)/δ_min ≥ 1; NaN when δ_min = δ(v,ĉ) = 0 (then nothing is marked)
            r_sel = dc[sel_pos] / d_min
        center = self._center.a[:v]
        sizes = [len(self._sats[c]) for c in sel.tolist()]
        total = sum(sizes)
        if total == 0:
            return np.empty(0, np.int64), np.empty(0, np.float64), set()
        if 16 * total < v:
            # few satellites to look at: walk the selected centers' sets
            cand = np.fromiter(
                (u for c in sel.tolist() for u in self._sats[c]), dtype=np.int64, count=total
            )
            ratio = self._scratch(v)
            ratio[sel] = r_sel
            r = ratio[center[cand]]
            ratio[sel] = 0.0
        else:
            ratio = self._scratch(v)
            ratio[sel] = r_sel
            r_all = ratio[center]
            ratio[sel] = 0.0  # leave the scratch clean for the next insertion
            cand = np.flatnonzero((r_all > 0.0) & (center != all_rows(v)))
            r = r_all[cand]
        stored = self._stored.a[cand]
        xi = float(self.kernel.params().get("xi", 0.0))
        if self._fused:
            hit = np.empty(cand.shape[0], dtype=np.bool_)
            d_vu = np.empty(cand.shape[0], dtype=np.float64)
            big = cand.shape[0] * X.shape[1] >= _PARALLEL_MIN_WORK
            (_mark_l1_parallel if big else _mark_l1_serial)(
                X, xv, cand, r, stored, d_min, xi, self.prune, hit, d_vu
            )
        else:  # the same test, one numpy step at a time (other kernels, numpy backend)
            d_vu = np.full(cand.shape[0], np.nan)
            with np.errstate(invalid="ignore"):
                todo = r > 0.0
                if self.prune and self._l1_prunable:
                    bound = (np.abs(r * d_min - stored) + xi) * r
                    todo &= ~(bound > stored * (1.0 + _PRUNE_SLACK))
                d_vu[todo] = self.kernel.dissimilarity(xv, X, cand[todo])
                hit = d_vu * r < stored  # Eq. (8) in δ form
        order = np.argsort(cand[hit], kind="stable")  # ascending ids
        chosen = cand[hit][order]
        return chosen.astype(np.int64), d_vu[hit][order], set(center[chosen].tolist())

    def _scratch(self, n: int) -> NDArray[np.float64]:
        """A zeroed per-vertex float array reused across insertions."""
        if self._ratio.shape[0] < n:
            self._ratio = np.zeros(max(n, 2 * self._ratio.shape[0]))
        return self._ratio

    def _new_cluster(
        self,
        v: int,
        X: NDArray[Any],
        marked: NDArray[np.int64],
        d_marked: NDArray[np.float64],
        losers: set[int],
        selected: NDArray[np.int64],
        c_max: int,
        omega_t: int,
        n_selected: int,
    ) -> InsertEvent:
        """Lines 15–17 (DisconnectAllMarked, MakeNewCluster), then Recluster (12–13)."""
        self._make_center(v)
        self._queried.a[v] = True
        moves: list[Move] = []
        for u, d in zip(marked.tolist(), d_marked.tolist(), strict=True):
            old = self._detach(u)
            self._attach(u, v, d)
            moves.append(Move(u, old, v, to_similarity(d)))

        # Every selected center but c_max has a marked-list entry; c_max only if it lost one.
        candidates = sorted({int(c) for c in selected if c != c_max} | ({c_max} & losers))
        gone: list[int] = []
        for c in candidates:
            if len(self._sats[c]) + 1 < omega_t:
                self._dissolve(c, X, moves)
                gone.append(c)
        return InsertEvent(
            vertex=v,
            role=Role.CENTER,
            center=v,
            moved=self._net_moves(moves, set(gone)),
            dissolved=tuple(
                Dissolved(c, int(self._center.a[c]), to_similarity(float(self._stored.a[c])))
                for c in gone
            ),
            queries=(v,),
            selected=n_selected,
        )

    def _net_moves(self, moves: list[Move], gone: set[int]) -> tuple[Move, ...]:
        """One record per satellite: its center before the insertion → its center now.

        A cascade can move a vertex twice (to a center that is dissolved later in the
        same Recluster pass); a dissolved center is reported in ``dissolved``, not here.
        """
        first: dict[int, int] = {}
        for m in moves:
            first.setdefault(m.vertex, m.source)
        out = []
        for u, source in first.items():
            target = int(self._center.a[u])
            if u not in gone and target != source:
                out.append(Move(u, source, target, to_similarity(float(self._stored.a[u]))))
        return tuple(out)

    def _dissolve(self, c: int, X: NDArray[Any], moves: list[Move]) -> None:
        """Recluster: c and all its satellites join the closest remaining center."""
        self._unmake_center(c)
        centers = self._centers
        d = self.kernel.dissimilarity(X[c], X, centers)
        j = int(np.argmin(d))  # first minimum: lowest id among the closest
        target, d_ct = int(centers[j]), float(d[j])
        members = sorted(self._sats.pop(c))
        self._attach(c, target, d_ct)
        if members:
            d_s = self.kernel.dissimilarity(X[target], X, np.asarray(members, dtype=np.int64))
            for u, du in zip(members, d_s.tolist(), strict=True):
                self._attach(u, target, du)
                moves.append(Move(u, c, target, to_similarity(du)))


def warm_up() -> None:
    """Compile the marking kernels for float32 and float64 (see :func:`kernels.warm_up`)."""
    for dt in (np.float32, np.float64):
        X = np.zeros((2, 4), dtype=dt)
        cand = np.arange(2, dtype=np.int64)
        r = np.ones(2)
        hit = np.empty(2, dtype=np.bool_)
        d = np.empty(2)
        for fn in (_mark_l1_serial, _mark_l1_parallel):
            fn(X, X[0], cand, r, r, 1.0, 0.0, True, hit, d)

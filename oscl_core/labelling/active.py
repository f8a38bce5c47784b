"""The default learner: ask by novelty under a label budget, label from every human answer.

The paper's method asks about every new center and labels each satellite with
its center's answer. Measured at equal numbers of answers, that loses to asking
at random and predicting each object by its nearest human-labelled object:
answered centers are dissolved later and their answers then label only
themselves, and a satellite never follows a closer human label that arrives
later. :class:`ActiveLearner` keeps the clusterer (centers and satellites are
how a supervisor sees the stream) but decides the two things that matter for
accuracy per answer by itself:

*Whom to ask.* An object is *novel* when its L1 distance to the nearest object
already asked about (answered or still pending) exceeds a threshold θ. θ is
steered online so that the share of objects asked tracks the label ``budget``
b: after each insertion, ``log θ += step · (novel − b)`` (a Robbins–Monro
quantile tracker: on a stationary stream the ask rate converges to b, and a
burst of new objects — a new kind of object in view — is asked about at once,
paid back later; the step starts larger, 1/√t, while θ finds its scale).
Optionally a share of the budget (``uncertainty``) goes to objects whose two
nearest differently-labelled answers are almost equally near, with a second
threshold on that ratio steered the same way, and novelty gets the rest. It is
off by default: on KITTI it raised the accuracy at posting time but now and
then starved the search for a new kind of object (a whole class missed).

*What to predict.* Every object gets the label of its nearest human-labelled
object (L1); the label's ``confidence`` is that label's share of the votes of
the ``k`` nearest answers, weighted by 1/(ξ + d)² (1 when they all agree, lower
as nearby answers disagree); the source is ``predicted``. When an answer
arrives, exactly the objects whose k nearest answers it enters are updated, and
every label that changes is returned.

Cost: an insertion is the clusterer's plus one fused L1 pass over the objects
asked so far (over their 16-bit copies once that pass is long, ``_coarse.py``:
the same decisions, half the bytes; insertions announced together by
:meth:`ActiveLearner.prepare`, as the service's writer does for a batch, share
one pass). An answer has to find the objects it
enters (``_search.py``: the triangle inequality in few dimensions, 8-bit copies of
every object in the dimensions of HMP features; the same lists either way), and is
one pass over the stream.

*Restarts.* The neighbour lists are what a restart would otherwise recompute, each
from every answer (n · answers · d). The learner tells which lists a call moved
(:meth:`~ActiveLearner.take_moved`: a new vertex's, the ones an answer enters, the
ones an undo recomputes; a relabel or a rename moves none) so that a store can
keep them, and :meth:`~ActiveLearner.restore` takes them back, recomputing only
the rows it is not given.

Example
-------
>>> import numpy as np
>>> from oscl_core.cluster.exemplar import ExemplarClusterer
>>> lr = ActiveLearner(ExemplarClusterer(omega=1, dtype="float64"), budget=0.5)
>>> lr.insert(np.array([0.0])).ask     # nothing asked yet: everything is novel
True
>>> lr.insert(np.array([0.1])).ask
False
>>> [(c.vertex, c.new.value, c.new.source) for c in lr.answer(0, "mug")]
[(0, 'mug', 'human'), (1, 'mug', 'predicted')]
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from .._estimator import Estimator
from .._validation import Param
from ..cluster._graph import StreamGraph
from ..cluster.exemplar import ExemplarClusterer
from ..cluster.kernels import InverseCityBlock
from ..exceptions import StateError
from ._ahead import Ahead
from ._coarse import CoarseRows, insertion_open_rows
from ._controller import BudgetController
from ._neighbours import NeighbourLists, top_k
from ._search import AnswerSearch
from .learner import PENDING, Insertion, Label, LabelChange, check_label

__all__ = ["FIRST", "ActiveLearner"]

# Confidences are reported in steps of 1/100: finer changes are noise, and a
# change of the reported label is what the service stores and pushes.
_CONFIDENCE_DIGITS = 2
_XI = 1e-6  # keeps the vote weight of an identical vector finite (as ICB's ξ)
FIRST = 1e6  # the value of a question while nothing is answered (finite: it goes to JSON)
# Rows × dims from which the pass over the covered objects goes through their 16-bit
# copies. Measured on one core of the 2-core machine, quiet (benchmarks/README.md): at
# d = 42,000 the copies cut the pass by 25 % at 200 rows (8.4 M values), 40 % at 1,000
# and 43 % at 3,000, and gain nothing at 60 rows; at d = 2,000 the exact pass, mostly
# in cache, was as fast or faster up to 5,000 rows (10 M).
COARSE_MIN_WORK = 1 << 23


class ActiveLearner(Estimator):
    """Novelty-and-budget queries, k-nearest-answer labels with a confidence.

    Parameters
    ----------
    clusterer : an empty or filled :class:`~oscl_core.cluster.exemplar.ExemplarClusterer`
        (or another :class:`~oscl_core.cluster._graph.StreamGraph`); its clusters are
        kept for the supervisors' views, its own queries are not used.
    budget : target share of the objects to ask about, in (0, 1].
    k : answered neighbours whose vote gives the confidence.
    uncertainty : share of the budget for objects between two labels, in [0, 1).
    rate : step of the threshold controllers (log scale).
    """

    _parameter_table: ClassVar[dict[str, Param]] = {
        "budget": Param(float, 0.0, 1.0, low_open=True),
        "k": Param(int, 1, 50),
        "uncertainty": Param(float, 0.0, 1.0, high_open=True),
        "rate": Param(float, 0.0, 1.0, low_open=True),
    }
    name = "active"
    _components: ClassVar[tuple[str, ...]] = ("clusterer",)
    _fixed: ClassVar[frozenset[str]] = frozenset({"k"})  # the neighbour lists hold k entries

    def __init__(
        self,
        clusterer: StreamGraph,
        budget: float = 0.1,
        k: int = 3,
        uncertainty: float = 0.0,
        rate: float = 0.05,
    ) -> None:
        self.budget = budget
        self.k = k
        self.uncertainty = uncertainty
        self.rate = rate
        self._validate()
        self.budget, self.k = float(budget), int(k)
        self.uncertainty, self.rate = float(uncertainty), float(rate)
        self.clusterer = clusterer
        # Rows × dims of a pass from which it goes through coarse copies (``_coarse.py``):
        # an insertion's over the covered objects (16-bit), an answer's over all (8-bit).
        # The results are the same either way: a speed setting only (measured:
        # benchmarks/README.md); a huge value turns both off.
        self.coarse_min_work = COARSE_MIN_WORK
        self._metric = InverseCityBlock(xi=0.0, backend=getattr(clusterer, "backend", "numba"))
        self._human: dict[int, str] = {}
        self._codes: dict[str, int] = {}  # label → small integer, for vectorised votes
        self._code = np.full(0, -1, dtype=np.int64)  # per vertex: its human label's code, −1
        self._queried = np.zeros(0, dtype=np.bool_)  # per vertex: asked about at insertion
        # Per vertex, the covered vertex nearest to it when it was inserted (−1: it was
        # asked about itself, or came before anything was); and per covered vertex how
        # many it so stands for: the weight of its question in the queue (value()).
        self._rep = np.full(0, -1, dtype=np.int64)
        self._mass = np.zeros(0, dtype=np.int64)
        self._covered: list[int] = []  # asked about or labelled: what novelty is measured to
        self._covered_set: set[int] = set()
        self._covered_a: NDArray[np.int64] | None = None  # array cache of _covered
        # 16-bit copies of the _covered rows, in the same order (see _coarse.py); built
        # when the pass over them is long enough to pay for it (coarse_min_work).
        self._coarse: CoarseRows | None = None
        self._ahead = Ahead()  # bounds of the insertions prepare() announced
        self._control = BudgetController()  # θ and the uncertainty margin
        self._lists = NeighbourLists(self.k)  # per vertex, its k nearest answers
        self._search = AnswerSearch(self._lists, self._metric)  # whose lists an answer enters

    # ----------------------------------------------------------- parameters
    # get_params / set_params / clone: Estimator. A new budget steers from the current
    # thresholds on; nothing already asked is taken back. k is fixed (``_fixed``).

    def __len__(self) -> int:
        return len(self.clusterer)

    # ----------------------------------------------------------------- read
    def label(self, vertex: int) -> Label:
        """The current label of ``vertex``: human, predicted (with confidence) or pending."""
        return self._label(self.clusterer.check_vertex(vertex))

    def labels(self) -> list[Label]:
        return [self._label(v) for v in range(len(self.clusterer))]

    def human_labels(self) -> dict[int, str]:
        return dict(self._human)

    def unanswered(self) -> list[int]:
        """Vertices asked about that no human has labelled yet, ascending."""
        n = len(self.clusterer)
        return [v for v in np.flatnonzero(self._queried[:n]).tolist() if v not in self._human]

    def queried(self) -> NDArray[np.bool_]:
        """``queried()[v]`` is True if this learner asked about vertex ``v``."""
        return self._queried[: len(self.clusterer)].copy()

    @property
    def n_queries(self) -> int:
        return int(self._queried.sum())

    @property
    def threshold(self) -> float:
        """The novelty threshold θ (an L1 distance; NaN before the second object)."""
        return self._control.threshold

    def predict(self, x: Any) -> Label:
        """The label a vector would get now, without inserting it."""
        xv = self.clusterer._accept(x)  # validated exactly as insert would
        answered = np.fromiter(self._human, dtype=np.int64, count=len(self._human))
        if answered.size == 0:
            return PENDING
        d = self._metric.l1(xv, self.clusterer.features(), answered)
        return self._vote(*top_k(answered, d, self.k))

    def value(self, vertex: int) -> float:
        """What an answer about ``vertex`` is worth, for the order of the queue:
        √(1 + m) times its distance to the nearest answer in units of the novelty
        threshold θ (:data:`FIRST` in place of the distance while nothing is answered),
        and 0 once it is answered. ``m`` is how many later objects had ``vertex`` as
        their nearest asked object when they came (:meth:`represented_by`): how much of
        the stream its answer stands for.

        A supervisor who falls behind then covers the stream widely and its dense parts
        first. Measured with nobody answering during the stream and the queue answered
        afterwards (``benchmarks/label_efficiency.py``, anytime, accuracy after 10 % of
        the queue): the distance alone gave 0.865, 0.802, 0.804, 0.818, 0.787, 0.820 on
        KITTI in file order and 5 shuffles, √(1 + m) times it 0.844, 0.848, 0.858,
        0.860, 0.927, 0.883; 0.792 and 0.761 against 0.852 and 0.956 on the synthetic
        and conformance streams. Weighting by m itself, or by the size of the vertex's cluster,
        measured worse (the big clusters are mostly of one big kind).
        """
        v = self.clusterer.check_vertex(vertex)
        if v in self._human:
            return 0.0
        weight = math.sqrt(1.0 + float(self._mass[v]))
        d1, theta = float(self._lists.dist[v, 0]), self.threshold
        if not (math.isfinite(d1) and theta > 0):  # (NaN θ: too early to have a scale)
            return FIRST * weight
        return min(d1 / theta, FIRST) * weight

    def represented_by(self, vertex: int) -> int:
        """The asked-about (or labelled) vertex nearest to ``vertex`` when it was
        inserted, whose question it adds weight to (:meth:`value`); −1 if ``vertex``
        was asked about itself, or came first."""
        return int(self._rep[self.clusterer.check_vertex(vertex)])

    # --------------------------------------------------------------- mutate
    def insert(self, x: Any) -> Insertion:
        """Insert one vector; the event's ``queries`` is this learner's decision to ask."""
        event = self.clusterer.insert(x)  # validates before it mutates
        v = event.vertex
        self._grow(v + 1)
        self._search.inserted(self.clusterer.features(), v)
        ask = True  # nothing asked yet: everything is novel
        covered = self._covered_array()
        if covered.size:
            X = self.clusterer.features()
            if self._coarse_ready(covered.size, X.shape[1]):
                ask = self._measure_coarse(v, X, covered)
            else:
                d = self._metric.l1(X[v], X, covered)
                codes = self._code[covered]
                labelled = codes >= 0
                if labelled.any():
                    self._lists.put(v, *top_k(covered[labelled], d[labelled], self.k))
                self._rep[v] = _nearest(covered, d)
                ask = self._steer(float(d.min()), d[labelled], codes[labelled])
        if ask:
            self._rep[v] = -1  # it stands for itself
            self._queried[v] = True
            self._cover(v)
        elif self._rep[v] >= 0:
            self._mass[self._rep[v]] += 1
        event = dataclasses.replace(event, queries=(v,) if ask else ())
        return Insertion(event, self._label(v), ())

    def prepare(self, xs: Sequence[Any]) -> None:
        """A hint: the next insertions will be of ``xs``, in this order; they share one
        pass over the 16-bit copies (``_ahead.py``). Nothing else changes; below two
        vectors, or while the insertions take the exact pass, it does nothing."""
        self._ahead.clear()
        covered, dim = self._covered_array(), self.clusterer.dim
        if len(xs) < 2 or dim is None or not self._coarse_ready(covered.size, dim):
            return
        assert self._coarse is not None
        self._ahead.measure(self._coarse, xs, self.clusterer.features().dtype)

    def _bounds(self, x: NDArray[Any]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        assert self._coarse is not None
        return self._ahead.bounds(self._coarse, x)

    def answer(self, vertex: int, label: str) -> tuple[LabelChange, ...]:
        """Record a human label for ``vertex``; returns every label that changed."""
        v = self.clusterer.check_vertex(vertex)
        value = check_label(label)
        if self._human.get(v) == value:
            return ()
        if v in self._human:  # a relabel: the neighbour lists stay, their votes change
            touched = self._lists.holding(np.array([v]), len(self.clusterer))
            old = {u: self._label(u) for u in [v, *touched.tolist()]}
            self._set_human(v, value)
            return self._diff(old)
        others = np.array([u for u in self._human if u != v], dtype=np.int64)
        entering, dist = self._search.entering(
            v, self.clusterer.features(), others, self.coarse_min_work
        )
        old = {u: self._label(u) for u in [v, *entering.tolist()]}
        self._set_human(v, value)
        self._lists.admit(v, entering, dist)
        return self._diff(old)

    def forget(self, vertex: int) -> tuple[LabelChange, ...]:
        """Withdraw the human label of ``vertex`` (undo); the labels it gave follow."""
        v = self.clusterer.check_vertex(vertex)
        if v not in self._human:
            return ()
        touched = self._lists.holding(np.array([v]), len(self.clusterer))
        old = {u: self._label(u) for u in [v, *touched.tolist()]}
        self._set_human(v, None)
        if not self._queried[v]:  # a correction withdrawn: v covers nothing any more
            self._uncover(v)
        self._rebuild(touched)
        return self._diff(old)

    def rename(self, mapping: Mapping[str, str]) -> tuple[LabelChange, ...]:
        """Give every human label ``old`` in ``mapping`` the label ``mapping[old]`` (a
        rename, or a merge when two olds map to one); returns every label that changed.

        The neighbour lists stay (no answer moved); the votes of the objects whose
        nearest answers were renamed are recounted, so a merge also raises the
        confidence of labels that two spellings shared.
        """
        new = {old: check_label(label) for old, label in mapping.items() if old != label}
        moved = np.array(sorted(v for v, lab in self._human.items() if lab in new), dtype=np.int64)
        if moved.size == 0:
            return ()
        touched = self._lists.holding(moved, len(self.clusterer))
        old = {u: self._label(u) for u in {*moved.tolist(), *touched.tolist()}}
        for v in moved.tolist():
            self._set_human(v, new[self._human[v]])
        return self._diff(old)

    def refresh(self) -> tuple[LabelChange, ...]:
        """Labels here are always current (no lazy global view): nothing to report."""
        return ()

    # ------------------------------------------------------------- querying
    def _steer(
        self,
        novelty: float,
        d: NDArray[np.float64] | None = None,
        codes: NDArray[np.int64] | None = None,
    ) -> bool:
        """Decide whether to ask; move the thresholds (``_controller.py``)."""
        return self._control.steer(
            novelty,
            d,
            codes,
            t=len(self.clusterer),
            budget=self.budget,
            uncertainty=self.uncertainty,
            rate=self.rate,
        )

    def _coarse_ready(self, rows: int, dim: int) -> bool:
        """Whether to take the 16-bit pass (building its copies on first use)."""
        if self.uncertainty > 0 or not math.isfinite(self._control.log_theta):
            return False  # the boundary share needs every distance; the first θ, the exact one
        if rows * dim < self.coarse_min_work or dim < 64:
            return False
        if self._coarse is None:
            self._coarse = CoarseRows.of(self.clusterer.features(), self._covered)
        return True

    def _measure_coarse(
        self, v: int, X: NDArray[np.floating[Any]], covered: NDArray[np.int64]
    ) -> bool:
        """The insertion's measurements, exactly as the full L1 pass would give them,
        from the 16-bit bounds and an exact pass over the rows they leave open
        (:func:`~oscl_core.labelling._coarse.insertion_open_rows` says which)."""
        assert self._coarse is not None
        assert len(self._coarse) == covered.size
        labelled = np.flatnonzero(self._code[covered] >= 0)
        open_rows, settled = insertion_open_rows(
            *self._bounds(X[v]), self._control.threshold, labelled, self.k
        )
        d = self._metric.l1(X[v], X, covered[open_rows])
        if labelled.size:
            answered = self._code[covered[open_rows]] >= 0
            self._lists.put(v, *top_k(covered[open_rows][answered], d[answered], self.k))
        self._rep[v] = _nearest(covered[open_rows], d)
        return self._steer(settled if settled is not None else float(d.min()))

    def _cover(self, v: int) -> None:
        if v not in self._covered_set:
            self._covered.append(v)
            self._covered_set.add(v)
            self._covered_a = None
            if self._coarse is not None:
                self._coarse.append(self.clusterer.features()[v])

    def _uncover(self, v: int) -> None:
        self._covered.remove(v)
        self._covered_set.discard(v)
        self._covered_a = None
        self._coarse = None  # rebuilt from _covered when next needed (an undo: rare)
        self._ahead.clear()  # (measured against rows that moved)

    def _covered_array(self) -> NDArray[np.int64]:
        if self._covered_a is None:
            self._covered_a = np.asarray(self._covered, dtype=np.int64)
        return self._covered_a

    def _set_human(self, v: int, value: str | None) -> None:
        if value is None:
            del self._human[v]
            self._code[v] = -1
            return
        self._human[v] = value
        self._code[v] = self._codes.setdefault(value, len(self._codes))
        self._cover(v)

    # ------------------------------------------------------------ prediction
    def _label(self, v: int) -> Label:
        value = self._human.get(v)
        if value is not None:
            return Label(value, "human", 1.0)
        return self._vote(self._lists.idx[v], self._lists.dist[v])

    def _vote(self, idx: NDArray[np.int64], dist: NDArray[np.float64]) -> Label:
        """The nearest answer's label; confidence: its share of the k nearest answers'
        votes, weighted 1/(ξ + d)². (A weighted majority as the label itself measured
        worse at posting time on KITTI, where the first answers of a new object are few.)"""
        scores: dict[str, float] = {}
        for u, du in zip(idx.tolist(), dist.tolist(), strict=True):
            if u < 0:
                break
            lab = self._human[u]
            scores[lab] = scores.get(lab, 0.0) + 1.0 / (_XI + du) ** 2
        if not scores:
            return PENDING
        nearest = next(iter(scores))  # dicts keep the order of the neighbours
        share = scores[nearest] / sum(scores.values())
        return Label(nearest, "predicted", round(share, _CONFIDENCE_DIGITS))

    # ---------------------------------------------------------- neighbours
    def _grow(self, n: int) -> None:
        self._lists.grow(n)
        m = self._code.shape[0]
        if m >= n:
            return
        size = max(n, 2 * m, 64)
        code = np.full(size, -1, dtype=np.int64)
        queried = np.zeros(size, dtype=np.bool_)
        rep = np.full(size, -1, dtype=np.int64)
        mass = np.zeros(size, dtype=np.int64)
        code[:m], queried[:m], rep[:m], mass[:m] = self._code, self._queried, self._rep, self._mass
        self._code, self._queried, self._rep, self._mass = code, queried, rep, mass

    def _rebuild(self, rows: Iterable[int]) -> None:
        """Recompute the neighbour lists of ``rows`` from every answer (after an undo)."""
        rows = list(rows)
        self._lists.note_moved(rows)
        X = self.clusterer.features()
        answered = np.array(sorted(self._human), dtype=np.int64)
        for u in rows:
            d = self._metric.l1(X[u], X, answered) if answered.size else np.empty(0)
            self._lists.put(u, *top_k(answered, d, self.k))

    def _diff(self, old: Mapping[int, Label]) -> tuple[LabelChange, ...]:
        out = []
        for u in sorted(old):
            new = self._label(u)
            if new != old[u]:
                out.append(LabelChange(u, old[u], new))
        return tuple(out)

    # -------------------------------------------------------- stored lists
    def take_moved(self) -> NDArray[np.int64]:
        """The vertices whose neighbour lists changed since the last call, ascending,
        and forget them: the rows a store that keeps the lists writes with the change
        that moved them (:meth:`restore` reads them back instead of recomputing).

        A new vertex's list is new; an answer moves the lists it enters, an undo the
        ones it recomputes; a relabel or a rename moves none (no answer came or went,
        only votes changed). Tracked as they happen, not found by comparing: a diff of
        every list would be an O(n · k) pass per call.
        """
        return self._lists.take_moved(len(self.clusterer))

    def neighbour_lists(
        self, vertices: Iterable[int]
    ) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
        """The k nearest answers of ``vertices`` (vertex ids, nearest first by (distance,
        vertex), −1 where fewer than k are answered) and their L1 distances (float64,
        inf for −1); two copies of shape (len(vertices), k)."""
        rows = np.fromiter((self.clusterer.check_vertex(v) for v in vertices), dtype=np.int64)
        return self._lists.idx[rows], self._lists.dist[rows]

    # ------------------------------------------------------------------ state
    def get_state(self) -> dict[str, NDArray[Any]]:
        """Everything as plain arrays: the clusterer's, the answers, the controller."""
        state = {f"clusterer.{k}": v for k, v in self.clusterer.get_state().items()}
        verts = np.array(sorted(self._human), dtype=np.int64)
        state["learner.kind"] = np.array(self.name)
        state["learner.params"] = np.array(json.dumps(self.get_params(), sort_keys=True))
        state["learner.human_vertex"] = verts
        state["learner.human_label"] = np.array([self._human[int(v)] for v in verts], dtype=str)
        state["learner.queried"] = self.queried()
        state["learner.controller"] = np.array(self.controller_state())
        n = len(self.clusterer)
        state["learner.neighbour_vertex"] = self._lists.idx[:n].copy()
        state["learner.neighbour_distance"] = self._lists.dist[:n].copy()
        state["learner.represented_by"] = self._rep[:n].copy()
        return state

    def controller_state(self) -> str:
        """The query controller as JSON: what a store keeps besides graph, labels, queries."""
        return self._control.state()

    @classmethod
    def from_state(cls, state: Mapping[str, Any]) -> ActiveLearner:
        """Rebuild from :meth:`get_state`; the neighbour lists are read back (a state
        saved without them has them recomputed exactly)."""
        sub = {k[len("clusterer.") :]: v for k, v in state.items() if k.startswith("clusterer.")}
        try:
            params = json.loads(str(state["learner.params"]))
            verts = np.asarray(state["learner.human_vertex"], dtype=np.int64)
            labs = np.asarray(state["learner.human_label"]).astype(str)
            queried = np.asarray(state["learner.queried"], dtype=np.bool_)
            controller = str(state["learner.controller"])
        except KeyError as exc:
            raise StateError(f"learner state lacks {exc}") from exc
        if verts.shape != labs.shape:
            raise StateError("human label arrays differ in length")
        human = dict(zip(verts.tolist(), labs.tolist(), strict=True))
        clusterer = ExemplarClusterer.from_state(sub)
        neighbours = None
        if "learner.neighbour_vertex" in state and "learner.neighbour_distance" in state:
            nn = np.asarray(state["learner.neighbour_vertex"], dtype=np.int64)
            neighbours = (nn, state["learner.neighbour_distance"], np.ones(len(nn), np.bool_))
        rep = state.get("learner.represented_by")
        lr = cls.restore(
            clusterer,
            human,
            queried,
            controller,
            neighbours=neighbours,
            represented_by=None if rep is None else np.asarray(rep, dtype=np.int64),
            **params,
        )
        lr._lists.settle(len(clusterer))  # (nothing here keeps lists: none is due)
        return lr

    @classmethod
    def restore(
        cls,
        clusterer: StreamGraph,
        human: Mapping[int, str],
        queried: NDArray[np.bool_],
        controller: str | None,
        *,
        neighbours: tuple[NDArray[Any], NDArray[Any], NDArray[Any]] | None = None,
        represented_by: NDArray[np.int64] | None = None,
        **params: Any,
    ) -> ActiveLearner:
        """A learner over a restored clusterer from what a store keeps: the human labels,
        which vertices were asked about, :meth:`controller_state` (None: start afresh),
        and the neighbour lists ``(vertices, distances, known)`` as
        :meth:`neighbour_lists` gives them, shapes (n, k), (n, k), (n,).

        Only the rows not ``known`` (and any that cannot be current, see
        :meth:`NeighbourLists.adopt <oscl_core.labelling._neighbours.NeighbourLists.adopt>`)
        are recomputed, each from every answer: a restart costs
        O(n · k) reads instead of O(n · answers · d). Those rows are then due
        (:meth:`take_moved`), so that a store missing them — one written before it kept
        lists — has them from its next change on. ``neighbours`` None: the caller keeps
        no lists; every list is recomputed and none is due. ``represented_by`` as
        :meth:`represented_by` gives it per vertex (None: unknown, every question
        weighs as if it stood for itself alone).
        """
        lr = cls(clusterer, **params)
        n = len(clusterer)
        if queried.shape != (n,):
            raise StateError(f"queried flags for {queried.shape[0]} vertices, the graph has {n}")
        if any(not 0 <= v < n for v in human):
            raise StateError("a human label refers to a vertex out of range")
        lr._grow(n)
        lr._queried[:n] = queried
        if represented_by is not None:
            rep = np.asarray(represented_by, dtype=np.int64)
            if rep.shape != (n,) or (rep >= n).any() or (rep < -1).any():
                raise StateError(f"represented_by of shape {rep.shape} for {n} vertices")
            lr._rep[:n] = rep
            lr._mass[:n] = np.bincount(rep[rep >= 0], minlength=n)
        for v in np.flatnonzero(queried).tolist():
            lr._cover(v)
        for v in sorted(human):
            lr._set_human(v, check_label(human[v]))
        if controller:
            lr._control.load(controller)
        if neighbours is None:
            lr._rebuild(range(n))
            lr._lists.settle(n)
        else:
            lr._rebuild(lr._lists.adopt(neighbours, n, lr._code[:n] >= 0).tolist())
            lr._lists.settle(n, keep_noted=True)  # the recomputed rows are due
        return lr


def _nearest(rows: NDArray[np.int64], d: NDArray[np.float64]) -> int:
    """The row at the smallest distance, the smallest vertex among equals."""
    return int(rows[d == d.min()].min())

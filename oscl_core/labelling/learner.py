"""The labelling loop: a clusterer, a human who answers late, and derived labels.

:class:`Learner` joins a clusterer with the questions a service must answer:

* ``insert(x)`` adds a vector and says whether to ask a human about it (or about
  other vertices, for OSC) — it never asks by itself;
* ``answer(vertex, label)`` records a human label whenever it arrives, in any
  order, long after the insertion;
* ``label(vertex)`` is the current label with its source: ``human`` (a person
  said so), ``propagated`` (derived from the graph) or ``pending`` (nobody knows yet).

A human label is never overwritten by propagation. Derived labels follow the
graph at once: when satellites move or a cluster dissolves, every affected
label changes in the same call, and the call returns those changes.

Two propagation rules (:mod:`oscl_core.labelling.propagation`), chosen by the ``propagation``
hook object:

* :class:`CenterCopy` (the paper's method, Sec. V-C): a satellite's label is its
  center's human label;
* :class:`GraphPropagation` (the OSC+LP baseline, Eqs. 5–6): Jacobi label
  propagation over the OSC graph from every human-labelled vertex, recomputed
  lazily when a label is read after the graph or the answers changed.

Example
-------
>>> import numpy as np
>>> from oscl_core.cluster.exemplar import ExemplarClusterer
>>> lr = Learner(ExemplarClusterer(omega=1, dtype="float64"))
>>> lr.insert(np.array([0.0])).ask, lr.insert(np.array([0.1])).ask
(True, False)
>>> lr.label(1)
Label(value=None, source='pending', confidence=None)
>>> [(c.vertex, c.new.value, c.new.source) for c in lr.answer(0, "mug")]
[(0, 'mug', 'human'), (1, 'mug', 'propagated')]
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import numpy as np
from numpy.typing import NDArray

from .._estimator import Estimator
from ..cluster._graph import StreamGraph
from ..cluster.events import InsertEvent
from ..cluster.exemplar import ExemplarClusterer
from ..cluster.star import OnlineStarClustering
from ..exceptions import InvalidInputError, StateError, UnknownVertexError
from .propagation import CenterCopy, GraphPropagation, Propagation

__all__ = [
    "PENDING",
    "CenterCopy",
    "GraphPropagation",
    "Insertion",
    "Label",
    "LabelChange",
    "Learner",
    "Propagation",
    "check_label",
]

Source = Literal["human", "propagated", "predicted", "pending"]
MAX_LABEL_LENGTH = 200
_CLUSTERERS: dict[str, type[StreamGraph]] = {
    "ExemplarClusterer": ExemplarClusterer,
    "OnlineStarClustering": OnlineStarClustering,
}


@dataclass(frozen=True, slots=True)
class Label:
    """A vertex's current label; ``value`` is None exactly when ``source == "pending"``.

    ``confidence`` (0–1) is the learner's estimate that the label is right, where it
    has one (:class:`~oscl_core.labelling.active.ActiveLearner`); the paper's center copy and
    label propagation make no such claim and leave it None.
    """

    value: str | None
    source: Source
    confidence: float | None = None


PENDING = Label(None, "pending")


@dataclass(frozen=True, slots=True)
class LabelChange:
    vertex: int
    old: Label
    new: Label


@dataclass(frozen=True, slots=True)
class Insertion:
    """The result of :meth:`Learner.insert`."""

    event: InsertEvent
    label: Label
    changes: tuple[LabelChange, ...]

    @property
    def vertex(self) -> int:
        return self.event.vertex

    @property
    def ask(self) -> bool:
        return self.event.ask

    @property
    def queries(self) -> tuple[int, ...]:
        return self.event.queries


def check_label(label: Any) -> str:
    """``label`` if it is a usable label, else :class:`InvalidInputError`."""
    if not isinstance(label, str) or not label.strip():
        raise InvalidInputError(f"a label must be a non-empty string, got {label!r}")
    if len(label) > MAX_LABEL_LENGTH:
        raise InvalidInputError(f"a label may have at most {MAX_LABEL_LENGTH} characters")
    return label


class Learner(Estimator):
    """A clusterer plus human answers plus propagated labels (the online labelling loop).

    Parameters
    ----------
    clusterer : an :class:`~oscl_core.cluster.exemplar.ExemplarClusterer` or
        :class:`~oscl_core.cluster.star.OnlineStarClustering` (empty or already filled).
    propagation : :class:`CenterCopy` (default) or :class:`GraphPropagation`.

    Both are components with parameters of their own: :meth:`get_params` is empty,
    :meth:`clone` clones them.
    """

    _components: ClassVar[tuple[str, ...]] = ("clusterer", "propagation")

    def __init__(self, clusterer: StreamGraph, propagation: Propagation | None = None) -> None:
        self.clusterer = clusterer
        self.propagation: Propagation = propagation if propagation is not None else CenterCopy()
        self._human: dict[int, str] = {}
        self._published: list[Label] = []  # labels as of the last refresh (graph propagation)

    def __len__(self) -> int:
        return len(self.clusterer)

    # ------------------------------------------------------------------ read
    def label(self, vertex: int) -> Label:
        """The current label of ``vertex`` and where it comes from."""
        v = self.clusterer.check_vertex(vertex)
        if v in self._human:
            return Label(self._human[v], "human")
        value = self.propagation.derived(self.clusterer, self._human, v)
        return PENDING if value is None else Label(value, "propagated")

    def labels(self) -> list[Label]:
        """``label(v)`` for every vertex, in id order (deleted OSC vertices are pending)."""
        part = self.clusterer.partition().tolist()
        derived = self.propagation.derived_all(self.clusterer, self._human)
        out = []
        for v, (c, d) in enumerate(zip(part, derived, strict=True)):
            if c < 0:
                out.append(PENDING)
            elif v in self._human:
                out.append(Label(self._human[v], "human"))
            else:
                out.append(PENDING if d is None else Label(d, "propagated"))
        return out

    def human_labels(self) -> dict[int, str]:
        return dict(self._human)

    def predict(self, x: Any) -> Label:
        """The label a vector would get now, without inserting it: center copy gives the
        human label of the center it would join, graph propagation one Eq. (6) step from
        the vertices it would be linked to. Reads only (a lazy propagation may run).

        Raises :class:`~oscl_core.exceptions.InvalidInputError` as :meth:`insert` would.
        """
        value = self.propagation.predict(self.clusterer, self._human, x)
        return PENDING if value is None else Label(value, "propagated")

    def queried(self) -> NDArray[np.bool_]:
        """``queried()[v]`` is True if a label query was ever raised for vertex ``v``."""
        return self.clusterer.queried()

    @property
    def n_queries(self) -> int:
        return self.clusterer.n_queries

    def unanswered(self) -> list[int]:
        """Vertices a label was asked for that no human has labelled yet, ascending."""
        asked = np.flatnonzero(self.clusterer.queried()).tolist()
        return [v for v in asked if v not in self._human]

    # ---------------------------------------------------------------- mutate
    def insert(self, x: Any) -> Insertion:
        """Insert one vector; returns the event, the new vertex's label and every label change.

        With center copy the changes are exact and complete. With graph
        propagation (global) they are not tracked per insertion: call
        :meth:`refresh` to re-run it and get every change since the last refresh.
        """
        event = self.clusterer.insert(x)
        self.propagation.invalidate(answers=False)
        changes = self._changes(event) if self.propagation.incremental else ()
        return Insertion(event, self.label(event.vertex), changes)

    def refresh(self) -> tuple[LabelChange, ...]:
        """Re-derive every label now; the changes since the last refresh (graph propagation)."""
        if self.propagation.incremental:
            return ()
        before = self._published
        self.propagation.invalidate(answers=True)
        now = self.labels()
        self._published = now
        return tuple(
            LabelChange(v, before[v] if v < len(before) else PENDING, lab)
            for v, lab in enumerate(now)
            if lab != (before[v] if v < len(before) else PENDING)
        )

    def answer(self, vertex: int, label: str) -> tuple[LabelChange, ...]:
        """Record a human label for ``vertex`` (a center, or a correction of any vertex).

        Returns every label change with center copy; with graph propagation nothing
        (call :meth:`refresh` for the changes, it re-runs the propagation once).
        """
        v = self.clusterer.check_vertex(vertex)
        value = check_label(label)
        return self._set_human(v, value)

    def forget(self, vertex: int) -> tuple[LabelChange, ...]:
        """Withdraw the human label of ``vertex`` (undo); derived labels follow."""
        v = self.clusterer.check_vertex(vertex)
        if v not in self._human:
            return ()
        return self._set_human(v, None)

    def rename(self, mapping: Mapping[str, str]) -> tuple[LabelChange, ...]:
        """Give every human label ``old`` in ``mapping`` the label ``mapping[old]`` (a
        rename, or a merge when two olds map to one); derived labels follow.

        Returns every label change with center copy; with graph propagation nothing
        (call :meth:`refresh`, as after :meth:`answer`).
        """
        new = {old: check_label(label) for old, label in mapping.items() if old != label}
        moved = sorted(v for v, lab in self._human.items() if lab in new)
        if not moved:
            return ()
        if not self.propagation.incremental:
            for v in moved:
                self._human[v] = new[self._human[v]]
            self.propagation.invalidate(answers=True)
            return ()
        affected = set(moved)
        for v in moved:
            if self.clusterer.center_of(v) == v:
                affected.update(self.clusterer.satellites(v))
        old = {u: self.label(u) for u in affected}
        for v in moved:
            self._human[v] = new[self._human[v]]
        return self._diff(old)

    def _set_human(self, v: int, value: str | None) -> tuple[LabelChange, ...]:
        if not self.propagation.incremental:
            # Global propagation is lazy (STYLE 2): an answer only invalidates it; the
            # next read re-runs it, and refresh() reports what changed since the last one.
            if value is None:
                del self._human[v]
            else:
                self._human[v] = value
            self.propagation.invalidate(answers=True)
            return ()
        affected = [v]
        if self.clusterer.center_of(v) == v:
            affected += self.clusterer.satellites(v)
        old = {u: self.label(u) for u in affected}
        if value is None:
            del self._human[v]
        else:
            self._human[v] = value
        return self._diff(old)

    # ------------------------------------------------------- change tracking
    def _label_under(self, u: int, center: int) -> Label:
        """What center-copy gave u when its center was ``center`` (−1: none)."""
        if u in self._human:
            return Label(self._human[u], "human")
        value = self._human.get(center) if center >= 0 else None
        return PENDING if value is None else Label(value, "propagated")

    def _changes(self, event: InsertEvent) -> tuple[LabelChange, ...]:
        old: dict[int, Label] = {event.vertex: PENDING}
        for m in event.moved:
            old.setdefault(m.vertex, self._label_under(m.vertex, m.source))
        for d in event.dissolved:
            old.setdefault(d.center, self._label_under(d.center, d.center))
        for p in event.promoted:
            old.setdefault(p.vertex, self._label_under(p.vertex, p.source))
        return self._diff(old)

    def _diff(self, old: Mapping[int, Label]) -> tuple[LabelChange, ...]:
        out = []
        for u in sorted(old):
            try:
                new = self.label(u)
            except UnknownVertexError:
                new = PENDING
            if new != old[u]:
                out.append(LabelChange(u, old[u], new))
        return tuple(out)

    # ------------------------------------------------------------------ state
    def get_state(self) -> dict[str, NDArray[Any]]:
        """Everything as plain arrays: the clusterer's (prefixed ``clusterer.``) and the answers."""
        state = {f"clusterer.{k}": v for k, v in self.clusterer.get_state().items()}
        verts = np.array(sorted(self._human), dtype=np.int64)
        state["learner.human_vertex"] = verts
        state["learner.human_label"] = np.array([self._human[int(v)] for v in verts], dtype=str)
        state["learner.propagation"] = np.array(json.dumps(self.propagation.params()))
        return state

    @classmethod
    def from_state(cls, state: Mapping[str, Any]) -> Learner:
        """Rebuild a learner from :meth:`get_state` (``np.load(..., allow_pickle=False)`` works).

        The graph and the answers come back exactly. Graph propagation's scores are
        a cache and are not saved: a reloaded learner re-runs propagation on its
        first read, and its first :meth:`refresh` reports every label.
        """
        sub = {k[len("clusterer.") :]: v for k, v in state.items() if k.startswith("clusterer.")}
        try:
            kind = _CLUSTERERS[str(sub["class"])]
            verts = np.asarray(state["learner.human_vertex"], dtype=np.int64)
            labs = np.asarray(state["learner.human_label"]).astype(str)
            prop = json.loads(str(state["learner.propagation"]))
        except KeyError as exc:
            raise StateError(f"learner state lacks {exc}") from exc
        clusterer = kind.from_state(sub)
        name = prop.pop("propagation")
        propagation: Propagation = (
            CenterCopy() if name == CenterCopy.name else GraphPropagation(**prop)
        )
        learner = cls(clusterer, propagation)
        if verts.shape != labs.shape:
            raise StateError("human label arrays differ in length")
        if verts.size and (verts.min() < 0 or verts.max() >= len(clusterer)):
            raise StateError("a human label refers to a vertex out of range")
        learner._human = dict(zip(verts.tolist(), labs.tolist(), strict=True))
        return learner

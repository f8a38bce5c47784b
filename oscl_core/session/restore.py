"""A session back from what a store keeps: per-vertex arrays, queries, guesses.

A store persists a stream row by row — each object's center, stored δ and
``queried`` flag, its vector, its human label — and each query with its guess and
lease. :func:`restore_learner` rebuilds the learner from those arrays without
re-running a single insertion (the graph comes back exactly: the same partition,
the same stored dissimilarities, the same labels), and :func:`restore_session`
the whole session around it.

The default learner's k-nearest-answer lists are stored too (:class:`StoredNeighbours`,
written with every step that moves one, :class:`~oscl_core.session.changes.NeighboursMoved`):
recomputing them costs n · answers · d (an hour at the paper's scale), reading them
n · k. A row the store lacks (a stream stored before it kept lists) or holds in a form
that cannot be current is recomputed exactly, that row alone, and is due to be written
with the next step.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from datetime import datetime
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from ..cluster._graph import STATE_VERSION
from ..cluster._store import RowStore
from ..cluster.exemplar import ExemplarClusterer
from ..exceptions import StateError
from ..labelling.active import ActiveLearner
from ..labelling.learner import CenterCopy, Learner
from .changes import LabelVocabulary
from .params import learner_from_params, split_params
from .queue import Query, Status, Suggestion
from .session import StreamSession
from .state import IdSource

__all__ = [
    "StoredGraph",
    "StoredNeighbours",
    "StoredQuery",
    "restore_learner",
    "restore_session",
]


class StoredGraph(Protocol):
    """One stream's persisted graph, in vertex order (object ids, not vertices)."""

    @property
    def ids(self) -> NDArray[np.int64]: ...  # vertex → object id

    @property
    def center_ids(self) -> NDArray[np.int64]: ...  # vertex → its center's object id

    @property
    def stored(self) -> NDArray[np.float64]: ...  # stored δ (NaN for a center)

    @property
    def queried(self) -> NDArray[np.bool_]: ...

    @property
    def X(self) -> RowStore | NDArray[Any]: ...  # a RowStore is adopted without a copy

    @property
    def human(self) -> Mapping[int, str]: ...  # object id → human label

    @property
    def represented_by(self) -> NDArray[np.int64]: ...  # object id of the asked one it

    # stands with (the default learner's queue weight), −1: none or not known


@dataclass(frozen=True)
class StoredQuery:
    """One stored query; ``suggested_from`` is an object id, ``suggested_similarity``
    None where it was not finite (a pre-annotation's)."""

    id: int
    object_id: int
    status: Status
    cluster_size: int
    priority: float | None = None
    suggested_label: str | None = None
    suggested_similarity: float | None = None
    suggested_from: int | None = None
    leased_by: int | None = None
    lease_expires: datetime | None = None


@dataclass(frozen=True)
class StoredNeighbours:
    """A stream's stored neighbour lists, in vertex order, as object ids.

    ``answer_ids[v]`` are the object ids of the k answers nearest to vertex ``v``
    (−1 where there are fewer), ``distances[v]`` their L1 distances (float64, bit for
    bit as the learner computed them), ``known[v]`` whether the store holds a list for
    ``v`` at all (False: recompute it).
    """

    answer_ids: NDArray[np.int64]  # (n, k)
    distances: NDArray[np.float64]  # (n, k)
    known: NDArray[np.bool_]  # (n,)

    def as_vertices(
        self, oids: NDArray[np.int64]
    ) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.bool_]]:
        """The lists with vertices for object ids (``oids``: vertex → object id); a row
        naming an object that is not the stream's is unknown."""
        idx = np.asarray(self.answer_ids, dtype=np.int64)
        dist = np.asarray(self.distances, dtype=np.float64)
        known = np.asarray(self.known, dtype=np.bool_).copy()
        n = oids.shape[0]
        if idx.ndim != 2 or idx.shape[0] != n or dist.shape != idx.shape or known.shape != (n,):
            raise StateError(f"neighbour lists of shape {idx.shape}, the stream has {n} objects")
        if n == 0:
            return idx.copy(), dist, known
        order = np.argsort(oids, kind="stable")
        pos = np.searchsorted(oids[order], idx).clip(0, n - 1)
        found = oids[order][pos] == idx  # (−1 never is: object ids are positive)
        known &= (found | (idx == -1)).all(axis=1)
        return np.where(found, order[pos], -1).astype(np.int64), dist, known


def restore_learner(
    params: Mapping[str, Any],
    *,
    X: RowStore | NDArray[Any],
    center: NDArray[np.int64],
    stored: NDArray[np.float64],
    queried: NDArray[np.bool_],
    human: Mapping[int, str],
    controller: str | None = None,
    neighbours: tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.bool_]] | None = None,
    represented_by: NDArray[np.int64] | None = None,
) -> Learner | ActiveLearner:
    """A learner from per-vertex arrays: ``center[v]`` is the center vertex of ``v``,
    ``stored[v]`` its stored δ, ``queried[v]`` whether it was asked about, ``human``
    ``vertex → label``; ``params`` as :func:`~oscl_core.session.stored_params` gives
    them, ``controller`` the default learner's thresholds (None: start afresh),
    ``neighbours`` its stored lists ``(vertices, distances, known rows)`` (None: the
    caller keeps none, every list is recomputed; see
    :meth:`~oscl_core.labelling.active.ActiveLearner.restore`), ``represented_by`` the
    vertex each one stands with in the queue (−1: none).

    Raises :class:`~oscl_core.exceptions.StateError` if the arrays disagree.
    """
    clusterer_params, active = split_params(params)
    state = {
        "class": np.array(ExemplarClusterer.__name__),
        "version": np.array(STATE_VERSION),
        "params": np.array(json.dumps(clusterer_params, sort_keys=True)),
        "X": X,
        "center": center,
        "stored": stored,
        "queried": queried,
    }
    if active is not None:
        clusterer = ExemplarClusterer.from_state(state)
        return ActiveLearner.restore(
            clusterer,
            human,
            queried,
            controller,
            neighbours=neighbours,
            represented_by=represented_by,
            **active,
        )
    verts = sorted(human)
    return Learner.from_state(
        {
            **{f"clusterer.{k}": v for k, v in state.items()},
            "learner.human_vertex": np.array(verts, dtype=np.int64),
            "learner.human_label": np.array([human[v] for v in verts], dtype=str),
            "learner.propagation": np.array(json.dumps(CenterCopy().params())),
        }
    )


def restore_session(
    stream_id: int,
    name: str,
    params: Mapping[str, Any],
    ids: IdSource,
    *,
    graph: StoredGraph | None,
    queries: Iterable[StoredQuery] = (),
    given: Mapping[int, str] | None = None,
    controller: str | None = None,
    labels: LabelVocabulary | None = None,
    archived: bool = False,
    neighbours: StoredNeighbours | None = None,
) -> StreamSession:
    """A stream's session as stored (``graph`` None: a stream set up empty, with these
    settings); ``given`` maps object ids to imported pre-annotations, ``neighbours``
    holds the default learner's stored lists (None: the store keeps none)."""
    if graph is None:
        learner = learner_from_params(params)
        return StreamSession(stream_id, name, learner, ids, labels, archived)
    oids = graph.ids.tolist()
    vertex = {int(oid): v for v, oid in enumerate(oids)}
    try:
        center = np.array([vertex[int(c)] for c in graph.center_ids.tolist()], dtype=np.int64)
    except KeyError as exc:
        raise StateError(f"a center is not an object of stream {name!r}: {exc}") from None
    human = {vertex[oid]: label for oid, label in graph.human.items()}
    lists = None if neighbours is None else neighbours.as_vertices(graph.ids)
    # (an id the stream does not hold, which no writer stores, counts as unknown)
    rep = np.array([vertex.get(int(o), -1) for o in graph.represented_by.tolist()], np.int64)
    learner = restore_learner(
        params,
        X=graph.X,
        center=center,
        stored=graph.stored,
        queried=graph.queried,
        human=human,
        controller=controller,
        neighbours=lists,
        represented_by=rep,
    )
    st = StreamSession(stream_id, name, learner, ids, labels, archived)
    st.ids = [int(oid) for oid in oids]
    st.vertex = vertex
    st.given = {vertex[o]: lab for o, lab in (given or {}).items()}
    for q in queries:
        query = Query(q.id, vertex[q.object_id], q.status, q.cluster_size)
        query.priority = q.priority
        if q.suggested_label is not None and q.suggested_from in vertex:
            sim = q.suggested_similarity  # None: not finite (a pre-annotation's)
            query.suggestion = Suggestion(
                q.suggested_label,
                float("nan") if sim is None else sim,
                vertex[q.suggested_from],
            )
        query.leased_by, query.lease_expires = q.leased_by, q.lease_expires
        st.queries[query.id] = query
        if query.status == "pending":
            st.open_query[query.center] = query.id
        elif query.status == "answered":
            st.answered_query[query.center] = query.id
    return st

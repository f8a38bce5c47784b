"""What a session holds: a learner, its queries, guesses and label set, and lookups.

:class:`SessionState` is the data of a :class:`~oscl_core.session.StreamSession`
(the rules live there, in :mod:`.leases` and in :mod:`.records`), with the ports it
is given: an :class:`IdSource` and a label set. A mutating call returns a
:class:`Step`: its result and the changes to persist.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from datetime import datetime
from typing import Any, Generic, Literal, Protocol, TypeVar

from ..cluster.exemplar import ExemplarClusterer
from ..labelling.active import ActiveLearner
from ..labelling.learner import Learner
from . import changes as ch
from .changes import Change, LabelVocabulary
from .errors import UnknownItemError
from .labels import PlainLabels
from .queue import Query, Suggested, Suggestion, finite_or_none
from .suggest import answered_centers

__all__ = ["IdSource", "SessionState", "Step"]

T = TypeVar("T")


class IdSource(Protocol):
    """Hands out the next object or query id (ids are global to a store, not a stream)."""

    def __call__(self, kind: Literal["objects", "queries"], /) -> int: ...


@dataclass
class Step(Generic[T]):
    """What one call did: its result, and the changes to persist, in order."""

    result: T
    changes: list[Change] = field(default_factory=list)


class SessionState:
    """One stream's session data (see :class:`~oscl_core.session.StreamSession`)."""

    def __init__(
        self,
        id: int,
        name: str,
        learner: Learner | ActiveLearner,
        ids: IdSource,
        labels: LabelVocabulary | None = None,
        archived: bool = False,
    ) -> None:
        self.id = id
        self.name = name
        self.learner = learner
        self.labels: LabelVocabulary = labels if labels is not None else PlainLabels()
        self.archived = archived  # takes no new objects
        self.ids: list[int] = []  # vertex → object id
        self.vertex: dict[int, int] = {}  # object id → vertex
        self.queries: dict[int, Query] = {}  # query id → query
        self.open_query: dict[int, int] = {}  # vertex → its pending query
        self.answered_query: dict[int, int] = {}  # vertex → its answered query
        # vertex → an imported pre-annotation: the guess its query shows before any
        # answered neighbour's.
        self.given: dict[int, str] = {}
        self._ids = ids

    @property
    def clusterer(self) -> ExemplarClusterer:
        c = self.learner.clusterer
        assert isinstance(c, ExemplarClusterer)
        return c

    @property
    def active(self) -> ActiveLearner | None:
        """The default learner's extra rules apply (queries about any object, kept
        when clusters change, ordered by expected gain), or None for the paper's."""
        return self.learner if isinstance(self.learner, ActiveLearner) else None

    def vertex_of(self, object_id: int) -> int:
        try:
            return self.vertex[object_id]
        except KeyError:
            raise UnknownItemError(f"no object {object_id}") from None

    def query(self, query_id: int) -> Query:
        try:
            return self.queries[query_id]
        except KeyError:
            raise UnknownItemError(f"no query {query_id}") from None

    def _event(self, out: list[Change], type_: str, data: dict[str, Any], now: datetime) -> None:
        out.append(ch.EventRaised(self.id, self.name, type_, data, now))

    def unlabelled(self, vertex: int, human: Mapping[int, str] | None = None) -> int:
        """Members of a vertex's cluster without a human label: what answering a
        center labels (for the default learner, an estimate of what an answer reaches).
        ``human``: the learner's human labels, when the caller already has them."""
        if human is None:
            human = self.learner.human_labels()
        center = self.clusterer.center_of(vertex)
        members = [*self.clusterer.satellites(center), center]
        return sum(1 for u in members if u not in human)

    def suggested(self, s: Suggestion | None) -> Suggested | None:
        """A suggestion as stored and shown (object ids, finite similarity or None)."""
        if s is None:
            return None
        return Suggested(s.label, finite_or_none(s.similarity), self.ids[s.center])

    def answered_centers(self) -> list[int]:
        return answered_centers(self.learner)

    def public_query(self, q: Query) -> dict[str, Any]:
        s = self.suggested(q.suggestion)
        return {
            "id": q.id,
            "stream": self.name,
            "object_id": self.ids[q.center],
            "status": q.status,
            "cluster_size": q.cluster_size,
            "priority": q.priority if q.priority is not None else float(q.cluster_size),
            "suggested": None if s is None else s.public(),
            "lease_expires_at": None if q.lease_expires is None else q.lease_expires.isoformat(),
        }

"""What a session changed, as typed records a store persists and a notifier pushes.

Every mutating call of :class:`~oscl_core.session.StreamSession` returns these, in
order; the session itself writes nothing. Ids are object and query ids (what a store
keys rows by), never vertices. Records that a store numbers itself (the answer log,
events) carry no id: their order is their numbering.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import datetime
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from ..cluster.events import Role
from ..labelling.learner import Label
from .queue import Suggested

__all__ = [
    "AnswerChanged",
    "AnswerLogged",
    "ArchivedChanged",
    "Change",
    "ControllerChanged",
    "DimensionFixed",
    "EventRaised",
    "LabelSetChanged",
    "LabelVocabulary",
    "LeaseChanged",
    "NeighboursMoved",
    "ObjectInserted",
    "ObjectLabelled",
    "ObjectMoved",
    "ObjectQueried",
    "ParamsChanged",
    "PriorityChanged",
    "QueryAnswered",
    "QueryOpened",
    "QueryReopened",
    "QueryResized",
    "QuerySuggested",
    "QueryWithdrawn",
    "StreamCreated",
    "SuggestionRenamed",
]


class LabelVocabulary(Protocol):
    """The little a session needs of a stream's label set (a value: edits return a new one)."""

    @property
    def closed(self) -> bool: ...

    def grown(self, text: str) -> LabelVocabulary:
        """This set, or a new one with ``text`` added (a closed set refuses it)."""
        ...

    def canonical(self, text: str) -> str:
        """The name of the label ``text`` resolves to."""
        ...

    def find(self, text: str) -> object | None:
        """The label ``text`` resolves to, or None."""
        ...

    def mapping(self, used: Any) -> dict[str, str]:
        """``label → its name`` for the labels in ``used`` that are spelt otherwise."""
        ...

    def public(self) -> dict[str, Any]: ...

    def to_json(self) -> str: ...


# ------------------------------------------------------------------ streams
@dataclass(frozen=True)
class StreamCreated:
    stream_id: int
    name: str
    params: dict[str, Any]  # the learner's, as :func:`~oscl_core.session.stored_params`
    dim: int | None
    at: datetime


@dataclass(frozen=True)
class ParamsChanged:
    stream_id: int
    params: dict[str, Any]


@dataclass(frozen=True)
class DimensionFixed:
    """A stream created empty learned its dimension from its first object."""

    stream_id: int
    dim: int


@dataclass(frozen=True)
class ControllerChanged:
    """The default learner's query controller (its thresholds) moved."""

    stream_id: int
    state: str  # :meth:`~oscl_core.labelling.active.ActiveLearner.controller_state`


@dataclass(frozen=True)
class LabelSetChanged:
    stream_id: int
    labels: LabelVocabulary


@dataclass(frozen=True)
class ArchivedChanged:
    stream_id: int
    at: datetime | None  # None: un-archived


# ------------------------------------------------------------------ objects
@dataclass(frozen=True)
class ObjectInserted:
    stream_id: int
    object_id: int
    vertex: int
    kind: str
    role: Role
    center_id: int
    stored_delta: float | None  # None for a center
    queried: bool
    label: Label
    source_ref: str | None
    ground_truth: str | None
    at: datetime
    vector: NDArray[np.floating[Any]]
    dtype: str
    media: Sequence[tuple[str, str, bytes]] = field(default=())  # (name, content type, bytes)
    # The default learner's: the object id of the asked object it stands with (None: none).
    represented_by: int | None = None


@dataclass(frozen=True)
class ObjectMoved:
    """A satellite changed center, or (``dissolved``) a center became a satellite."""

    stream_id: int
    object_id: int
    center_id: int
    stored_delta: float
    dissolved: bool = False


@dataclass(frozen=True)
class ObjectQueried:
    stream_id: int
    object_id: int


@dataclass(frozen=True)
class ObjectLabelled:
    """An object's current label changed; ``by``: who gave it (a human label), unless
    ``keep_by`` (a rename keeps who gave the label)."""

    stream_id: int
    object_id: int
    label: Label
    by: int | None = None
    keep_by: bool = False


@dataclass(frozen=True)
class NeighboursMoved:
    """The default learner's list of an object's k nearest answers changed.

    An answer entered it, an undo recomputed it, or the object is new. A store keeps
    the lists so that a restart reads them (O(n·k)) instead of recomputing each from
    every answer (O(n · answers · d),
    :meth:`~oscl_core.labelling.active.ActiveLearner.restore`); it must write each
    with the step that moved it, or a restart would read a list that is out of date.
    A relabel or a rename moves no list: no answer came or went.
    """

    stream_id: int
    object_id: int
    answer_ids: tuple[int, ...]  # object ids, nearest first; −1 where fewer than k answers
    distances: tuple[float, ...]  # their L1 distances, float64 as computed (inf: none)


# ------------------------------------------------------------------ queries
@dataclass(frozen=True)
class QueryOpened:
    stream_id: int
    query_id: int
    object_id: int
    cluster_size: int
    priority: float | None
    suggested: Suggested | None
    at: datetime


@dataclass(frozen=True)
class QueryWithdrawn:
    """Its center joined another cluster (the paper's method): nothing to ask any more."""

    stream_id: int
    query_id: int


@dataclass(frozen=True)
class QueryAnswered:
    stream_id: int
    query_id: int
    answer: str
    by: int | None
    at: datetime


@dataclass(frozen=True)
class QueryReopened:
    """An answer was withdrawn (undo): the question is back in the queue."""

    stream_id: int
    query_id: int
    cluster_size: int
    priority: float | None
    suggested: Suggested | None


@dataclass(frozen=True)
class QueryResized:
    stream_id: int
    query_id: int
    cluster_size: int


@dataclass(frozen=True)
class QuerySuggested:
    stream_id: int
    query_id: int
    suggested: Suggested | None


@dataclass(frozen=True)
class SuggestionRenamed:
    stream_id: int
    query_id: int
    label: str


@dataclass(frozen=True)
class AnswerChanged:
    """The stored answer of an answered query follows a relabel or a rename."""

    stream_id: int
    query_id: int
    answer: str


@dataclass(frozen=True)
class PriorityChanged:
    stream_id: int
    query_id: int
    priority: float


@dataclass(frozen=True)
class LeaseChanged:
    stream_id: int
    query_id: int
    user_id: int | None  # None: released
    until: datetime | None


# ------------------------------------------------------------------ the log
@dataclass(frozen=True)
class AnswerLogged:
    """One line of the answer log (answer, relabel, undo, suggest)."""

    stream_id: int
    object_id: int
    query_id: int | None
    user_id: int | None
    action: str
    label: str | None
    at: datetime


@dataclass(frozen=True)
class EventRaised:
    """An event for the event log and the supervisors' live view."""

    stream_id: int
    stream: str
    type: str
    data: dict[str, Any]
    at: datetime


Change = (
    StreamCreated
    | ParamsChanged
    | DimensionFixed
    | ControllerChanged
    | LabelSetChanged
    | ArchivedChanged
    | ObjectInserted
    | ObjectMoved
    | ObjectQueried
    | ObjectLabelled
    | NeighboursMoved
    | QueryOpened
    | QueryWithdrawn
    | QueryAnswered
    | QueryReopened
    | QueryResized
    | QuerySuggested
    | SuggestionRenamed
    | AnswerChanged
    | PriorityChanged
    | LeaseChanged
    | AnswerLogged
    | EventRaised
)

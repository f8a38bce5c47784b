"""The writer's commands: one frozen record per kind, applied in submission order.

A route calls a :class:`~app.services.writer.Writer` method (declared here, in
:class:`Commands`), which queues one of these; the writer thread applies it
(:mod:`app.services.apply`) and resolves its future once the group commit that
holds it is stored.
"""

from __future__ import annotations

from collections.abc import Sequence
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from .labelset import LabelSet

__all__ = [
    "Answer",
    "Claim",
    "Command",
    "Commands",
    "Configure",
    "ImportLabels",
    "Insert",
    "LabelMany",
    "Lease",
    "NewObject",
    "Queued",
    "Release",
    "RenameLabel",
    "SetLabel",
]


@dataclass
class NewObject:
    """One object to insert; ``vector`` may still be computing in a worker process."""

    stream: str
    vector: NDArray[Any] | Future[NDArray[np.float32]]
    kind: str = "features"
    source_ref: str | None = None
    ground_truth: str | None = None
    media: Sequence[tuple[str, str, bytes]] = ()  # (name, content type, bytes)


@dataclass(frozen=True)
class _Base:
    # What a refusal by the database names ("the database refused the objects: …").
    what: ClassVar[str] = "the request"

    def streams(self) -> set[str]:
        """The streams this command names (besides those its changes touch)."""
        stream = getattr(self, "stream", None)
        return set() if stream is None else {stream}


@dataclass(frozen=True)
class Insert(_Base):
    """Insert objects in order, all or none."""

    objects: tuple[NewObject, ...]
    what: ClassVar[str] = "the objects"

    def streams(self) -> set[str]:
        return {o.stream for o in self.objects}


@dataclass(frozen=True)
class Answer(_Base):
    query_id: int
    label: str
    user_id: int | None
    what: ClassVar[str] = "the answer"


@dataclass(frozen=True)
class SetLabel(_Base):
    """A human label for any object, or None to withdraw it (undo)."""

    object_id: int
    label: str | None
    user_id: int | None
    what: ClassVar[str] = "the label"


@dataclass(frozen=True)
class LabelMany(_Base):
    """Human labels for several objects, all or none (split a cluster)."""

    labels: tuple[tuple[int, str], ...]
    user_id: int | None


@dataclass(frozen=True)
class ImportLabels(_Base):
    """``(object id, label, "human" | "suggestion")`` rows, all checked before any is
    applied; applied in order for the writer's ``import_slice_s`` (its result's
    ``applied`` says how many: the caller sends the rest again)."""

    items: tuple[tuple[int, str, str], ...]
    user_id: int | None


@dataclass(frozen=True)
class Claim(_Base):
    """Lease the best free query (of one stream, or of any not archived) to a supervisor."""

    stream: str | None
    user_id: int
    skip: frozenset[int] = frozenset()
    what: ClassVar[str] = "the lease"


@dataclass(frozen=True)
class Lease(_Base):
    query_id: int
    user_id: int
    what: ClassVar[str] = "the lease"


@dataclass(frozen=True)
class Release(_Base):
    query_id: int
    user_id: int
    what: ClassVar[str] = "the lease"


@dataclass(frozen=True)
class Configure(_Base):
    """Create a stream with its learner, budget and label set, or change those of one."""

    stream: str
    learner: str | None = None
    budget: float | None = None
    labels: LabelSet | None = None
    archived: bool | None = None
    what: ClassVar[str] = "the stream's settings"


@dataclass(frozen=True)
class RenameLabel(_Base):
    stream: str
    old: str
    new: str
    merge: bool
    user_id: int | None


Command = (
    Insert
    | Answer
    | SetLabel
    | LabelMany
    | ImportLabels
    | Claim
    | Lease
    | Release
    | Configure
    | RenameLabel
)


class Commands:
    """The writer's public methods: each queues one command and returns its future."""

    def submit(self, command: Command) -> Future[Any]:
        raise NotImplementedError

    def insert(self, objects: Sequence[NewObject]) -> Future[list[dict[str, Any]]]:
        """Insert objects in order, all or none; resolves to their public records."""
        return self.submit(Insert(tuple(objects)))

    def answer(self, query_id: int, label: str, user_id: int | None) -> Future[dict[str, Any]]:
        return self.submit(Answer(query_id, label, user_id))

    def set_label(
        self, object_id: int, label: str | None, user_id: int | None
    ) -> Future[dict[str, Any]]:
        """A human label for any object (relabel), or ``None`` to withdraw it (undo)."""
        return self.submit(SetLabel(object_id, label, user_id))

    def label_many(
        self, labels: Sequence[tuple[int, str]], user_id: int | None
    ) -> Future[dict[str, Any]]:
        """Human labels for several objects in one command, all or none (split a cluster)."""
        return self.submit(LabelMany(tuple(labels), user_id))

    def claim(self, stream: str | None, user_id: int, skip: Sequence[int] = ()) -> Future[Any]:
        return self.submit(Claim(stream, user_id, frozenset(skip)))

    def release(self, query_id: int, user_id: int) -> Future[Any]:
        return self.submit(Release(query_id, user_id))

    def configure(
        self,
        stream: str,
        learner: str | None = None,
        budget: float | None = None,
        labels: LabelSet | None = None,
        archived: bool | None = None,
    ) -> Future[dict[str, Any]]:
        """Create a stream with its own learner, budget and label set, or change a
        stream's budget, label set or archived state."""
        return self.submit(Configure(stream, learner, budget, labels, archived))

    def rename_label(
        self, stream: str, old: str, new: str, merge: bool, user_id: int | None
    ) -> Future[dict[str, Any]]:
        """Rename a label of a stream's set (``merge``: fold it into the existing label
        ``new``); every object that carries it is relabelled, and the change pushed."""
        return self.submit(RenameLabel(stream, old, new, merge, user_id))

    def import_labels(
        self, items: Sequence[tuple[int, str, str]], user_id: int | None
    ) -> Future[dict[str, Any]]:
        """``(object id, label, "human" | "suggestion")`` rows, checked all or none and
        applied from the first for up to ``import_slice_s`` (``applied`` in the result)."""
        return self.submit(ImportLabels(tuple(items), user_id))

    def lease(self, query_id: int, user_id: int) -> Future[Any]:
        """Lease one given query to ``user_id`` (409 if it is not pending or held by another)."""
        return self.submit(Lease(query_id, user_id))


@dataclass
class Queued:
    """A command on the writer's queue, with the future its caller waits on."""

    command: Command
    future: Future[Any] = field(default_factory=Future)

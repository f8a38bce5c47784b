"""The query queue as values: a question about one vertex, its guess, its lease.

A lease is data — who holds it and until when — and is checked by pure functions
against a ``now`` the caller passes in: nothing here reads a clock, so a lease
expires exactly at the time a test (or a replica of the store) says it is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from datetime import datetime
from typing import Literal

from .errors import SessionConflict

__all__ = [
    "Query",
    "Status",
    "Suggested",
    "Suggestion",
    "check_lease",
    "finite_or_none",
    "held_by_other",
]

Status = Literal["pending", "answered", "withdrawn"]


@dataclass
class Suggestion:
    """A guess shown with a query: the label of the answered vertex ``center`` most
    similar to the query's, or a pre-annotation (``similarity`` NaN: none measured)."""

    label: str
    similarity: float
    center: int  # the vertex it comes from


@dataclass(frozen=True)
class Suggested:
    """A suggestion as it is stored and shown: object ids, a finite similarity or None."""

    label: str
    similarity: float | None
    from_object: int

    def public(self) -> dict[str, str | float | int | None]:
        return {"label": self.label, "similarity": self.similarity, "from_object": self.from_object}


@dataclass
class Query:
    """A question to a supervisor about vertex ``center`` (for the default learner, any
    vertex it asked about), with what answering it labels and who holds it."""

    id: int
    center: int  # vertex
    status: Status
    cluster_size: int = 0
    suggestion: Suggestion | None = None
    leased_by: int | None = None
    lease_expires: datetime | None = None
    priority: float | None = None  # the queue order (active streams); None: cluster_size

    def grant(self, user_id: int, until: datetime) -> None:
        self.leased_by, self.lease_expires = user_id, until

    def free(self) -> None:
        self.leased_by, self.lease_expires = None, None


def held_by_other(q: Query, user_id: int | None, now: datetime) -> bool:
    """Whether someone other than ``user_id`` holds a lease on ``q`` that runs past ``now``."""
    return (
        q.leased_by not in (None, user_id) and q.lease_expires is not None and q.lease_expires > now
    )


def check_lease(q: Query, user_id: int | None, now: datetime) -> None:
    """Refuse to act on a query that another supervisor holds an unexpired lease on."""
    if held_by_other(q, user_id, now):
        assert q.lease_expires is not None
        raise SessionConflict(
            f"query {q.id} is leased by another supervisor until {q.lease_expires.isoformat()}"
        )


def finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None

"""Label queries and their answers."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field

from ._common import LabelText, Strict
from .objects import Suggestion

__all__ = ["AnswerCreate", "AnswerPublic", "QueriesPublic", "QueryPublic"]


class QueryPublic(BaseModel):
    id: int
    stream: str
    object_id: int = Field(description="the object this query asks about")
    status: Literal["pending", "answered", "withdrawn"]
    cluster_size: int = Field(description="members of its cluster without a human label")
    priority: float | None = Field(
        None,
        description="the queue's order, highest first (default learner: the object's "
        "distance to the nearest answer in units of its novelty threshold; else cluster_size)",
    )
    suggested: Suggestion | None = None
    leased_by: str | None = None
    lease_expires_at: str | None = None
    answer: str | None = None
    answered_by: str | None = None
    answered_at: str | None = None
    created_at: str | None = None


class QueriesPublic(BaseModel):
    data: list[QueryPublic]
    count: int = Field(description="queries in this page")
    total: int = Field(description="queries matching the filter, over all pages")


class AnswerCreate(Strict):
    label: LabelText


class AnswerPublic(BaseModel):
    query: QueryPublic
    changed: int = Field(description="how many objects' labels changed")

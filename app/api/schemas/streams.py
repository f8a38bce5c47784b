"""Streams, their label sets, and the counts of ``/stats``."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field, model_validator

from ._common import LabelText, StreamName, Strict

__all__ = [
    "LabelDefIn",
    "LabelRename",
    "LabelRenamed",
    "LabelSetPublic",
    "LabelSetUpdate",
    "StatsPublic",
    "StreamCreate",
    "StreamLabelPublic",
    "StreamPublic",
    "StreamUpdate",
    "StreamsPublic",
]


class LabelDefIn(Strict):
    """One label of a stream's set."""

    name: LabelText = Field(description="the canonical name: what objects are labelled with")
    aliases: list[LabelText] = Field(
        default_factory=list,
        max_length=50,
        description="other spellings that mean this label (matched case-insensitively)",
    )
    key: int | None = Field(None, ge=1, le=9, description="its fixed hotkey on the label page")
    colour: str | None = Field(None, pattern=r"^#[0-9a-fA-F]{6}$", description="#rrggbb")


class LabelSetUpdate(Strict):
    """A stream's whole label set. Names and aliases match case-insensitively; objects
    labelled with a text that the new set names otherwise (an added alias) are relabelled."""

    labels: list[LabelDefIn] = Field(max_length=500)
    closed: bool = Field(
        False,
        description="refuse answers no label names (false: a new answer adds a label to the set)",
    )


class LabelRename(Strict):
    label: LabelText = Field(description="the label to rename or merge (its name or an alias)")
    to: LabelText = Field(description="rename: the new name; merge: the label it joins")


class StreamLabelPublic(BaseModel):
    name: str
    aliases: list[str]
    key: int | None
    colour: str | None
    objects: int | None = Field(None, description="objects with this label (any source)")
    human: int | None = Field(None, description="objects a person gave this label")


class LabelSetPublic(BaseModel):
    closed: bool
    labels: list[StreamLabelPublic]


class LabelRenamed(BaseModel):
    changed: int = Field(description="how many objects' labels changed")
    label_set: LabelSetPublic


class StreamCreate(Strict):
    """A stream set up before its robots post (it is created by their first post otherwise)."""

    name: StreamName
    learner: Literal["active", "exemplar"] | None = Field(
        None,
        description="active: the default learner (novelty queries within a budget, labels "
        "from the nearest answers); exemplar: the paper's method. Default: OSCL_LEARNER",
    )
    budget: float | None = Field(
        None, gt=0, le=1, description="active: the share of objects to ask about (OSCL_BUDGET)"
    )
    label_set: LabelSetUpdate | None = Field(None, description="default: empty and open")


class StreamUpdate(Strict):
    budget: float | None = Field(
        None, gt=0, le=1, description="the new share of objects to ask about"
    )
    archived: bool | None = Field(
        None, description="true: the stream takes no new objects and is hidden from lists"
    )
    label_set: LabelSetUpdate | None = None

    @model_validator(mode="after")
    def _something(self) -> StreamUpdate:
        if self.budget is None and self.archived is None and self.label_set is None:
            raise ValueError("give at least one of budget, archived, label_set")
        return self


class StreamPublic(BaseModel):
    name: str
    learner: Literal["active", "exemplar"]
    budget: float | None = Field(description="active: the share of objects asked about")
    objects: int
    human: int = Field(0, description="objects a person labelled")
    pending_queries: int = 0
    created_at: str | None = None
    archived: bool = False
    archived_at: str | None = None
    label_set: LabelSetPublic = Field(
        default_factory=lambda: LabelSetPublic(closed=False, labels=[])
    )


class StreamsPublic(BaseModel):
    data: list[StreamPublic]
    count: int


class StatsPublic(BaseModel):
    objects: int
    clusters: int
    streams: int
    queries: dict[str, int]
    labels: dict[str, int]
    last_event_id: int
    writer_backlog: int
    websocket_clients: int

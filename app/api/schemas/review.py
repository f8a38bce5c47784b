"""The review queue: the label to look at next, a verdict on it, and the agreement rates."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, Field, model_validator

from ._common import LabelText, Strict
from .streams import LabelSetPublic
from .views import CenterCard, View

__all__ = [
    "ReviewCluster",
    "ReviewCreate",
    "ReviewItem",
    "ReviewNext",
    "ReviewPublic",
    "ReviewRate",
    "ReviewStatsPublic",
    "ReviewStreamStats",
]

Reason = Literal["uncertain", "sampled"]


class ReviewCreate(Strict):
    """A verdict on the label shown: ``agree`` (it becomes a human label), ``correct``
    (with ``label``: a relabel, which propagates and is pushed) or ``skip``."""

    verdict: Literal["agree", "correct", "skip"]
    shown_label: LabelText = Field(
        description="the label the reviewer saw; if the object carries another now, a 409"
    )
    reason: Reason = Field("uncertain", description="as GET /review/next gave it")
    label: LabelText | None = Field(None, description="the right label (corrections only)")

    @model_validator(mode="after")
    def _label_for_corrections(self) -> ReviewCreate:
        if self.verdict == "correct" and self.label is None:
            raise ValueError("a correction needs 'label', the right label")
        if self.verdict != "correct" and self.label is not None:
            raise ValueError(f"'label' is for a correction only, not for {self.verdict!r}")
        return self


class ReviewCluster(BaseModel):
    """The cluster of the object under review, for comparison."""

    center: int = Field(description="object id of its center (the object itself if a center)")
    size: int = Field(description="objects in the cluster, its center included")
    label: str | None = Field(description="the center's label")
    label_source: str
    similarity: float | None = Field(None, description="of the object to its center")
    typical_similarity: float | None = Field(
        None, description="the median similarity of the cluster's satellites to the center"
    )
    views: list[View] = Field(default_factory=list, description="the center's pictures")


class ReviewItem(BaseModel):
    object: CenterCard
    reason: Reason = Field(
        description="uncertain: the least sure label of the queue; sampled: drawn at random "
        "among the others, so that the agreement rate covers confident labels too"
    )
    cluster: ReviewCluster


class ReviewNext(BaseModel):
    stream: str
    item: ReviewItem | None = Field(description="null when nothing is left to review")
    waiting: int = Field(description="labels of the stream this reviewer may still review")
    labels: LabelSetPublic = Field(description="the stream's label set (for a correction)")


class ReviewPublic(BaseModel):
    id: int
    object_id: int
    stream: str
    verdict: Literal["agree", "correct", "skip"]
    reason: Reason
    shown_label: str | None
    shown_source: str
    shown_confidence: float | None
    label: str | None = Field(description="the correction, as the stream's label set names it")
    by: str | None
    created_at: str
    changed: int = Field(0, description="objects whose label changed (a center's satellites)")
    object: dict[str, Any] | None = Field(None, description="the object after the verdict")


class ReviewRate(BaseModel):
    reviews: int = Field(description="agreements and corrections (skips are not verdicts)")
    agreed: int
    corrected: int
    rate: float | None = Field(description="agreed / reviews; null before any review")
    low: float | None = Field(description="95 % Wilson interval, lower end")
    high: float | None = Field(description="95 % Wilson interval, upper end")


class ReviewStreamStats(BaseModel):
    stream: str
    overall: ReviewRate
    by_source: dict[str, ReviewRate] = Field(description="by the label source shown")
    by_reason: dict[str, ReviewRate] = Field(
        description="uncertain (the queue's head) and sampled (drawn at random)"
    )
    skipped: int
    waiting: int = Field(description="labels of the stream no human gave")


class ReviewStatsPublic(BaseModel):
    data: list[ReviewStreamStats]
    count: int

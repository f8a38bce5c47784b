"""What the pages read beyond the resources: pictures, the label card,
clusters and a supervisor's own answers."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field

from ...db.tables import SOURCES
from .objects import ObjectPublic
from .queries import QueryPublic

__all__ = [
    "FAR_RATIO",
    "CenterCard",
    "ClusterPublic",
    "ClustersPublic",
    "Exemplar",
    "LabelCount",
    "Member",
    "MembersSummary",
    "MyAnswer",
    "MyAnswersPublic",
    "QueryCard",
    "View",
]

# A satellite less similar than FAR_RATIO x its cluster's median is flagged "far"
# (on the label card and on the cluster page).
FAR_RATIO = 0.5


class View(BaseModel):
    """One picture of an object, with the text a screen reader says for it."""

    name: str
    url: str
    alt: str


class CenterCard(ObjectPublic):
    views: list[View]
    preview: str
    extent: tuple[float, float, float] | None = Field(
        None, description="bounding box size (x, y, z) of a point cloud"
    )
    points: int | None = Field(None, description="points in its cloud (LiDAR)")
    cloud: str | None = Field(None, description="the point cloud the 3D viewer shows (.npy)")


class Member(BaseModel):
    id: int
    kind: str
    label: str | None
    label_source: str
    label_confidence: float | None = Field(None, description="as on the object")
    similarity: float | None = Field(None, description="to the center, as the clusterer stored it")
    far: bool = Field(
        False,
        description=f"less than {FAR_RATIO} x the cluster's median similarity to the center",
    )
    preview: str


class Exemplar(Member):
    """The member that shows the cluster best: the largest of its nearer half."""

    views: list[View]
    points: int | None = Field(None, description="points in its cloud (LiDAR)")
    why: str = Field(description="why this member was picked, in words")


class LabelCount(BaseModel):
    label: str
    count: int


class MembersSummary(BaseModel):
    total: int = Field(description="objects in the cluster, its center included")
    satellites: int
    by_source: dict[str, int]
    sample: list[Member] = Field(description="satellites, from the most to the least similar")
    far: int = Field(0, description="satellites flagged far (of all, not only the sample)")
    labels: list[LabelCount] = Field(
        default_factory=list, description="labels the satellites carry now, most frequent first"
    )
    typical_similarity: float | None = Field(
        None,
        description="the median similarity of the cluster's satellites to their center "
        "(of the stream's satellites when the cluster has none): the scale a suggestion's "
        "similarity is read against",
    )
    best: Exemplar | None = None


class QueryCard(BaseModel):
    query: QueryPublic
    center: CenterCard
    members: MembersSummary


class ClusterPublic(BaseModel):
    id: int = Field(description="object id of the center")
    stream: str
    kind: str
    label: str | None
    label_source: str
    label_confidence: float | None = Field(None, description="of the center's label")
    size: int
    by_source: dict[str, int] = Field(description=f"members per label source: {', '.join(SOURCES)}")
    query_id: int | None = Field(None, description="the pending query about its center")
    created_at: str
    preview: str


class ClustersPublic(BaseModel):
    data: list[ClusterPublic]
    count: int


class MyAnswer(BaseModel):
    id: int = Field(description="the answer's id")
    object_id: int
    query_id: int | None
    stream: str
    kind: str
    action: Literal["answer", "relabel"]
    label: str
    created_at: str
    state: Literal["holds", "undone", "changed"] = Field(
        description="holds: the object still carries this label from it; undone or "
        "changed: a later undo or relabel (by anyone) replaced it"
    )
    label_now: str | None
    label_source_now: str
    preview: str


class MyAnswersPublic(BaseModel):
    data: list[MyAnswer]
    count: int

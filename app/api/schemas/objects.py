"""Objects: what a robot posts, what is read back, and relabels."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field, model_validator

from ._common import Base64, FiniteFloat, LabelText, NonNegative, Ref, StreamName, Strict

__all__ = [
    "LabelCreate",
    "LabelPublic",
    "LabelsCreate",
    "LabelsPublic",
    "ObjectBatchCreate",
    "ObjectCreate",
    "ObjectLabel",
    "ObjectPublic",
    "ObjectsPublic",
    "Suggestion",
]


class ObjectCreate(Strict):
    """One segmented object: exactly one of ``features`` (or ``features_f32``), ``rgb`` +
    ``depth``, ``points`` (or ``points_f32``)."""

    features: list[FiniteFloat] | None = Field(None, min_length=1)
    features_f32: Base64 | None = Field(
        None,
        description=(
            "the feature vector as base64 of little-endian float32 values (4 bytes each): "
            "exact, a third of the JSON size, no number parsing (42,000-dim HMP vectors)"
        ),
    )
    rgb: Base64 | None = Field(None, description="base64 8-bit RGB PNG crop")
    depth: Base64 | None = Field(None, description="base64 16-bit PNG crop, millimetres")
    mask: Base64 | None = Field(None, description="base64 PNG, non-zero on the object")
    loc: tuple[NonNegative, NonNegative] | None = Field(
        None, description="0-based (row, column) of the crop's top-left pixel in the frame"
    )
    points: list[list[FiniteFloat]] | None = Field(
        None, min_length=1, description="n × 3 (x, y, z) or n × 4 (x, y, z, intensity)"
    )
    points_f32: Base64 | None = Field(
        None,
        description=(
            "the point cloud as base64 of little-endian float32 values, row by row "
            "(x, y, z[, intensity]): exact, a third of the JSON size, no number parsing"
        ),
    )
    point_fields: Literal[3, 4] | None = Field(
        None,
        description="values per point in 'points_f32' (required with it): 3 (x, y, z) or 4 "
        "(+ intensity)",
    )
    stream: StreamName = "default"
    source_ref: Ref | None = Field(None, description="the robot's own id for the object")
    ground_truth: Ref | None = Field(None, description="kept for evaluation, never learned from")

    @model_validator(mode="after")
    def _one_payload(self) -> ObjectCreate:
        kinds = [
            k
            for k, given in (
                ("features", self.features is not None),
                ("features_f32", self.features_f32 is not None),
                ("rgb/depth", self.rgb is not None or self.depth is not None),
                ("points", self.points is not None),
                ("points_f32", self.points_f32 is not None),
            )
            if given
        ]
        if len(kinds) != 1:
            raise ValueError(
                "send exactly one payload: 'features', 'features_f32', 'rgb' + 'depth', "
                "'points' or 'points_f32' "
                f"(got {', '.join(kinds) if kinds else 'none'})"
            )
        # No default width: 4-column data read as 3 columns would be accepted as garbage.
        if (self.point_fields is None) != (kinds[0] != "points_f32"):
            raise ValueError(
                "'points_f32' needs 'point_fields' (3 or 4 values per point)"
                if self.point_fields is None
                else "'point_fields' belongs to 'points_f32'"
            )
        if kinds[0] == "rgb/depth" and (self.rgb is None or self.depth is None):
            raise ValueError("an RGB-D crop needs both 'rgb' and 'depth'")
        if (self.mask is not None or self.loc is not None) and kinds[0] != "rgb/depth":
            raise ValueError("'mask' and 'loc' belong to an RGB-D crop")
        if self.points is not None:
            widths = {len(p) for p in self.points}
            if not widths <= {3, 4} or len(widths) != 1:
                raise ValueError("'points' must be n × 3 or n × 4 (every row the same length)")
        return self

    @property
    def kind(self) -> Literal["features", "rgbd", "points"]:
        if self.features is not None or self.features_f32 is not None:
            return "features"
        if self.points is not None or self.points_f32 is not None:
            return "points"
        return "rgbd"


class ObjectBatchCreate(Strict):
    objects: list[ObjectCreate] = Field(min_length=1)


class Suggestion(BaseModel):
    """A guess (the label of the most similar answered center), never counted as a label."""

    label: str
    similarity: float | None
    from_object: int


class ObjectPublic(BaseModel):
    id: int
    stream: str
    vertex: int
    kind: str
    role: Literal["center", "satellite"]
    cluster: int = Field(description="object id of its center")
    label: str | None
    label_source: Literal["human", "propagated", "predicted", "pending"] = Field(
        description="human: a person said so; propagated: its center's answer (the paper's "
        "method); predicted: the default learner's vote of the nearest answers; pending"
    )
    label_confidence: float | None = Field(
        None,
        description="how sure the learner is of the label, 0–1 (1 for a human label); "
        "null where the learner makes no such estimate (the paper's methods)",
    )
    suggested: Suggestion | None = None
    query_id: int | None = Field(None, description="the label query this object raised")
    source_ref: str | None = None
    ground_truth: str | None = None
    media: list[str] = Field(default_factory=list, description="names under /media/{name}")
    created_at: str


class ObjectsPublic(BaseModel):
    data: list[ObjectPublic]
    count: int = Field(description="objects in this page")


class LabelCreate(Strict):
    label: LabelText


class LabelPublic(BaseModel):
    object: dict[str, object]
    changed: int


class ObjectLabel(Strict):
    object_id: int = Field(ge=-(2**63), le=2**63 - 1)
    label: LabelText


class LabelsCreate(Strict):
    """Human labels for several objects at once (split a mixed cluster): all or none."""

    labels: list[ObjectLabel] = Field(min_length=1, max_length=500)


class LabelsPublic(BaseModel):
    objects: list[dict[str, object]] = Field(description="each object as it is now, in order")
    changed: int = Field(description="how many objects' labels changed, in all")

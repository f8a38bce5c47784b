"""API schemas (pydantic), separate from the tables: ``XCreate`` in, ``XPublic`` out."""

from __future__ import annotations

import re
from typing import Annotated, Literal

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    StringConstraints,
    ValidationInfo,
    field_validator,
    model_validator,
)

from ..security import MAX_PASSWORD, password_problem

__all__ = [
    "NAME_PATTERN",
    "STREAM_PATTERN",
    "AnswerCreate",
    "AnswerPublic",
    "KeyCreate",
    "KeyCreated",
    "KeyPublic",
    "LabelCreate",
    "LabelDefIn",
    "LabelRename",
    "LabelRenamed",
    "LabelSetPublic",
    "LabelSetUpdate",
    "LabelsCreate",
    "LabelsPublic",
    "ObjectBatchCreate",
    "ObjectCreate",
    "ObjectLabel",
    "ObjectPublic",
    "ObjectsPublic",
    "QueriesPublic",
    "QueryPublic",
    "StatsPublic",
    "StreamLabelPublic",
    "Suggestion",
    "TokenPublic",
    "UserCreate",
    "UserPublic",
]

STREAM_PATTERN = r"^[A-Za-z0-9_.:-]{1,100}$"
NAME_PATTERN = r"^[A-Za-z0-9_.@-]{1,100}$"
# Control characters (C0, DEL, C1): a NUL cannot even be stored by PostgreSQL (its
# refusal failed a whole group commit), and none belongs in a label or a name. The
# JSON Schema carries the pattern; the check itself says which rule was broken.
_CONTROL = r"\x00-\x1f\x7f-\x9f"
_PRINTABLE_PATTERN = f"^[^{_CONTROL}]*$"
_CONTROL_RE = re.compile(f"[{_CONTROL}]")


def _printable(text: object) -> object:
    # Before any stripping: "mug\n" is refused as the schema's pattern says, not trimmed.
    if not isinstance(text, str):
        return text
    bad = _CONTROL_RE.search(text)
    if bad is not None:
        raise ValueError(
            f"control characters are not allowed (found U+{ord(bad.group()):04X} at {bad.start()})"
        )
    return text


Printable = BeforeValidator(_printable)
_PRINTABLE_SCHEMA = Field(json_schema_extra={"pattern": _PRINTABLE_PATTERN})

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
NonNegative = Annotated[int, Field(ge=0, le=100_000)]
LabelText = Annotated[
    str,
    StringConstraints(strip_whitespace=True, min_length=1, max_length=200),
    Printable,
    _PRINTABLE_SCHEMA,
]
StreamName = Annotated[str, StringConstraints(pattern=STREAM_PATTERN)]
Ref = Annotated[str, StringConstraints(max_length=200), Printable, _PRINTABLE_SCHEMA]
Base64 = Annotated[str, StringConstraints(min_length=1)]
AccountName = Annotated[str, StringConstraints(pattern=NAME_PATTERN)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class ObjectCreate(_Strict):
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


class ObjectBatchCreate(_Strict):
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


class AnswerCreate(_Strict):
    label: LabelText


class LabelCreate(_Strict):
    label: LabelText


class AnswerPublic(BaseModel):
    query: QueryPublic
    changed: int = Field(description="how many objects' labels changed")


class LabelPublic(BaseModel):
    object: dict[str, object]
    changed: int


class LabelDefIn(_Strict):
    """One label of a stream's set."""

    name: LabelText = Field(description="the canonical name: what objects are labelled with")
    aliases: list[LabelText] = Field(
        default_factory=list,
        max_length=50,
        description="other spellings that mean this label (matched case-insensitively)",
    )
    key: int | None = Field(None, ge=1, le=9, description="its fixed hotkey on the label page")
    colour: str | None = Field(None, pattern=r"^#[0-9a-fA-F]{6}$", description="#rrggbb")


class LabelSetUpdate(_Strict):
    """A stream's whole label set. Names and aliases match case-insensitively; objects
    labelled with a text that the new set names otherwise (an added alias) are relabelled."""

    labels: list[LabelDefIn] = Field(max_length=500)
    closed: bool = Field(
        False,
        description="refuse answers no label names (false: a new answer adds a label to the set)",
    )


class LabelRename(_Strict):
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


class StreamCreate(_Strict):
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


class StreamUpdate(_Strict):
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


class TokenPublic(BaseModel):
    access_token: str
    token_type: Literal["bearer"] = "bearer"
    expires_at: str


class UserCreate(_Strict):
    name: AccountName
    role: Literal["admin", "supervisor"]
    password: Annotated[
        str,
        StringConstraints(min_length=12, max_length=MAX_PASSWORD),
        Printable,
        _PRINTABLE_SCHEMA,
    ] = Field(
        description="at least 12 characters, not only whitespace, not one character "
        "repeated, not the account's name"
    )

    @field_validator("password")
    @classmethod
    def _policy(cls, password: str, info: ValidationInfo) -> str:
        problem = password_problem(password, info.data.get("name"))
        if problem is not None:
            raise ValueError(problem)
        return password


class UserPublic(BaseModel):
    id: int
    name: str
    role: str
    disabled: bool
    created_at: str


class KeyCreate(_Strict):
    name: AccountName


class KeyPublic(BaseModel):
    id: int
    name: str
    prefix: str
    created_at: str
    revoked_at: str | None


class KeyCreated(KeyPublic):
    key: str = Field(description="shown once; only its hash is stored")


class ObjectLabel(_Strict):
    object_id: int = Field(ge=-(2**63), le=2**63 - 1)
    label: LabelText


class LabelsCreate(_Strict):
    """Human labels for several objects at once (split a mixed cluster): all or none."""

    labels: list[ObjectLabel] = Field(min_length=1, max_length=500)


class LabelsPublic(BaseModel):
    objects: list[dict[str, object]] = Field(description="each object as it is now, in order")
    changed: int = Field(description="how many objects' labels changed, in all")

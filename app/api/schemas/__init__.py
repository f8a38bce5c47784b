"""API schemas (pydantic), separate from the tables: ``XCreate`` in, ``XPublic`` out.

One module per resource (``objects``, ``queries``, ``streams``, ``accounts``) and the
pages' views (``views``: pictures, the label card, clusters, one's own answers), over
the shared patterns and field types of ``_common``. Import them from here.
"""

from __future__ import annotations

from ._common import NAME_PATTERN, STREAM_PATTERN, LabelText
from .accounts import KeyCreate, KeyCreated, KeyPublic, TokenPublic, UserCreate, UserPublic
from .objects import (
    LabelCreate,
    LabelPublic,
    LabelsCreate,
    LabelsPublic,
    ObjectBatchCreate,
    ObjectCreate,
    ObjectLabel,
    ObjectPublic,
    ObjectsPublic,
    Suggestion,
)
from .queries import AnswerCreate, AnswerPublic, QueriesPublic, QueryPublic
from .streams import (
    LabelDefIn,
    LabelRename,
    LabelRenamed,
    LabelSetPublic,
    LabelSetUpdate,
    StatsPublic,
    StreamCreate,
    StreamLabelPublic,
    StreamPublic,
    StreamsPublic,
    StreamUpdate,
)
from .views import (
    FAR_RATIO,
    CenterCard,
    ClusterPublic,
    ClustersPublic,
    Exemplar,
    LabelCount,
    Member,
    MembersSummary,
    MyAnswer,
    MyAnswersPublic,
    QueryCard,
    View,
)

__all__ = [
    "FAR_RATIO",
    "NAME_PATTERN",
    "STREAM_PATTERN",
    "AnswerCreate",
    "AnswerPublic",
    "CenterCard",
    "ClusterPublic",
    "ClustersPublic",
    "Exemplar",
    "KeyCreate",
    "KeyCreated",
    "KeyPublic",
    "LabelCount",
    "LabelCreate",
    "LabelDefIn",
    "LabelPublic",
    "LabelRename",
    "LabelRenamed",
    "LabelSetPublic",
    "LabelSetUpdate",
    "LabelText",
    "LabelsCreate",
    "LabelsPublic",
    "Member",
    "MembersSummary",
    "MyAnswer",
    "MyAnswersPublic",
    "ObjectBatchCreate",
    "ObjectCreate",
    "ObjectLabel",
    "ObjectPublic",
    "ObjectsPublic",
    "QueriesPublic",
    "QueryCard",
    "QueryPublic",
    "StatsPublic",
    "StreamCreate",
    "StreamLabelPublic",
    "StreamPublic",
    "StreamUpdate",
    "StreamsPublic",
    "Suggestion",
    "TokenPublic",
    "UserCreate",
    "UserPublic",
    "View",
]

"""The serialisers: what the API says of a resource, built in one place each.

A row comes from :mod:`app.db.reads` (stored columns), a record from the writer
(already in public names): :func:`object_public` takes either. The pages use the
same functions for the same things (a pending guess, an object's pictures).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any

from ..clock import aware, iso, utcnow
from ..db.tables import SOURCES
from ..services.labelset import LabelSet
from ..web import render
from .schemas import (
    ClusterPublic,
    KeyPublic,
    LabelSetPublic,
    MyAnswer,
    ObjectPublic,
    QueryPublic,
    StreamLabelPublic,
    StreamPublic,
    Suggestion,
    UserPublic,
    View,
)

__all__ = [
    "cloud_url",
    "cluster_public",
    "key_public",
    "label_set_public",
    "my_answer",
    "object_public",
    "object_views",
    "picture_url",
    "query_public",
    "stream_public",
    "suggested",
    "user_public",
]


def suggested(row: Mapping[str, Any]) -> Suggestion | None:
    """The guess a stored row carries (``suggested_label``, ``_similarity``, ``_from``),
    shown only while its label (an object) or its status (a query) is pending."""
    pending = row.get("label_source", row.get("status")) == "pending"
    if not pending or row.get("suggested_label") is None:
        return None
    return Suggestion(
        label=row["suggested_label"],
        similarity=row["suggested_similarity"],
        from_object=row["suggested_from"],
    )


def object_public(
    row: Mapping[str, Any], media: list[str] | None = None, **given: Any
) -> ObjectPublic:
    """An object from a stored row, or from the writer's record of its insertion
    (``given``: what the robot sent that the record does not repeat, ``ground_truth``)."""
    if "center_id" not in row:  # the writer's record: public names already
        return ObjectPublic(**{**row, **given}, media=media or [])
    return ObjectPublic(
        id=row["id"],
        stream=row["stream"],
        vertex=row["vertex"],
        kind=row["kind"],
        role="center" if row["role"] == 1 else "satellite",
        cluster=row["center_id"],
        label=row["label"],
        label_source=row["label_source"],
        label_confidence=row.get("label_confidence"),
        suggested=suggested(row),
        query_id=row.get("query_id"),
        source_ref=row["source_ref"],
        ground_truth=row["ground_truth"],
        media=media or [],
        created_at=iso(row["created_at"]) or "",
    )


def query_public(row: Mapping[str, Any]) -> QueryPublic:
    expires = aware(row["lease_expires_at"])
    leased = expires is not None and expires > utcnow()
    return QueryPublic(
        id=row["id"],
        stream=row["stream"],
        object_id=row["object_id"],
        status=row["status"],
        cluster_size=row["cluster_size"],
        priority=row["priority"] if row.get("priority") is not None else row["cluster_size"],
        suggested=suggested(row),
        leased_by=row["leased_by_name"] if leased else None,
        lease_expires_at=iso(expires) if leased else None,
        answer=row["answer"],
        answered_by=row["answered_by_name"],
        answered_at=iso(row["answered_at"]),
        created_at=iso(row["created_at"]),
    )


def cluster_public(row: Mapping[str, Any]) -> ClusterPublic:
    """A cluster from its center's row with its members' counts by label source."""
    return ClusterPublic(
        id=row["id"],
        stream=row["stream"],
        kind=row["kind"],
        label=row["label"],
        label_source=row["label_source"],
        label_confidence=row.get("label_confidence"),
        size=int(row["size"]),
        by_source={k: int(row[k] or 0) for k in SOURCES},
        query_id=row["query_id"],
        created_at=iso(row["created_at"]) or "",
        preview=picture_url(row["id"], "preview"),
    )


def my_answer(row: Mapping[str, Any]) -> MyAnswer:
    """One of a supervisor's answers (``ObjectReads.answers_by_user``), and whether it holds."""
    if row["latest_id"] == row["id"]:
        state = "holds"
    else:
        state = "undone" if row["latest_action"] == "undo" else "changed"
    return MyAnswer(
        id=row["id"],
        object_id=row["object_id"],
        query_id=row["query_id"],
        stream=row["stream"],
        kind=row["kind"],
        action=row["action"],
        label=row["label"],
        created_at=iso(row["created_at"]) or "",
        state=state,
        label_now=row["current_label"],
        label_source_now=row["current_source"],
        preview=picture_url(row["object_id"], "preview"),
    )


def label_set_public(
    labels: LabelSet, counts: dict[str, dict[str, int]] | None = None
) -> LabelSetPublic:
    """The set as the API shows it; with ``counts`` (``StreamReads.label_counts``), each
    label's objects and human-labelled objects."""
    out = []
    for d in labels.labels:
        n = None if counts is None else counts.get(d.name, {})
        out.append(
            StreamLabelPublic(
                **d.public(),
                objects=None if n is None else sum(n.values()),
                human=None if n is None else n.get("human", 0),
            )
        )
    return LabelSetPublic(closed=labels.closed, labels=out)


def stream_public(
    row: Mapping[str, Any], counts: dict[str, dict[str, int]] | None = None
) -> StreamPublic:
    """A stream from its summary (``StreamReads.stream_summaries``)."""
    learner = json.loads(row["params"]).get("learner")
    return StreamPublic(
        name=row["name"],
        learner="exemplar" if learner is None else learner["kind"],
        budget=None if learner is None else learner["budget"],
        objects=row["objects"],
        human=row["human"],
        pending_queries=row["pending_queries"],
        created_at=iso(row["created_at"]),
        archived=row["archived_at"] is not None,
        archived_at=iso(row["archived_at"]),
        label_set=label_set_public(LabelSet.from_json(row["label_set"]), counts),
    )


def user_public(row: Mapping[str, Any]) -> UserPublic:
    return UserPublic(
        id=row["id"],
        name=row["name"],
        role=row["role"],
        disabled=row["disabled"],
        created_at=iso(row["created_at"]) or "",
    )


def key_public(row: Mapping[str, Any]) -> KeyPublic:
    return KeyPublic(
        id=row["id"],
        name=row["name"],
        prefix=row["prefix"],
        created_at=iso(row["created_at"]) or "",
        revoked_at=iso(row["revoked_at"]),
        streams=None if row.get("streams") is None else list(row["streams"]),
    )


# ------------------------------------------------------------------ pictures
def picture_url(object_id: int, name: str) -> str:
    """Where a picture of an object rendered on the server is (``routes.pictures``)."""
    return f"/api/v1/objects/{object_id}/views/{name}.png"


def object_views(object_id: int, kind: str, media: list[str]) -> list[View]:
    """The pictures that show an object the way a person recognises it."""
    base = f"/api/v1/objects/{object_id}"
    views: list[View] = []
    if "rgb" in media:
        views.append(
            View(name="rgb", url=f"{base}/media/rgb", alt=f"RGB crop of object {object_id}")
        )
    if "depth" in media:
        views.append(
            View(
                name="depth",
                url=picture_url(object_id, "depth"),
                alt=f"Depth crop of object {object_id}, near bright, far dark",
            )
        )
    if "points" in media:
        for v in render.VIEWS:
            views.append(
                View(
                    name=v,
                    url=picture_url(object_id, v),
                    alt=f"{v.capitalize()} view of object {object_id}",
                )
            )
    if not views:
        views.append(
            View(
                name="features",
                url=picture_url(object_id, "features"),
                alt=f"Feature vector of object {object_id} as a heat map",
            )
        )
    return views


def cloud_url(object_id: int, media: list[str]) -> str | None:
    """Where the 3D viewer gets an object's cloud: the robot's points, or the depth crop's."""
    if "points" in media:
        return f"/api/v1/objects/{object_id}/media/points"
    if "depth" in media:
        return f"/api/v1/objects/{object_id}/cloud.npy"
    return None

"""What the browser pages need beyond the resource routes: pictures, cards, clusters, history.

- ``GET /api/v1/objects/{id}/views/{top,side,front}.png`` — a point cloud seen from
  three sides; ``depth.png`` — the depth crop in a perceptual colour map;
  ``features.png`` — the feature vector as a heat map; ``preview.png`` — the one small
  picture that stands for the object in a strip (RGB, else top view, else features).
- ``GET /api/v1/queries/{id}/card`` — everything the labelling page shows for one
  query in one round trip: the query, its center, its pictures, and a sample of the
  satellites the answer will label.
- ``GET /api/v1/clusters`` and ``/clusters/{id}`` — centers with member counts by
  label source, by size or recency, filtered by the cluster's label source.
- ``GET /api/v1/metrics/timeline`` — per time bucket: objects, queries asked and
  answered, labels by source, clusters and, with ground truth, accuracy and V-measure;
  and the accuracy against the human answers given.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, Path, Query, Request, Response
from pydantic import BaseModel, Field
from starlette.datastructures import State

from ...db.repository import SOURCES, aware
from ...errors import NotFound
from ...web import render
from ...web.timeline import Timeline
from ..deps import (
    INT64_MAX,
    PathId,
    Services,
    ServiceState,
    SignedIn,
    StreamFilter,
    Supervisor,
)
from ..schemas import ObjectPublic, QueryPublic
from .objects import object_public
from .queries import query_public

__all__ = ["object_views", "router"]

router = APIRouter(prefix="/api/v1", tags=["views"])

ViewName = Literal["top", "side", "front", "depth", "features", "preview"]
# Rendered pictures never change (an object's media and vector are immutable).
_IMMUTABLE = {"Cache-Control": "private, max-age=86400, immutable"}
_CACHE_BYTES = 64 * 2**20
_state_lock = threading.Lock()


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


class Member(BaseModel):
    id: int
    kind: str
    label: str | None
    label_source: str
    label_confidence: float | None = Field(None, description="as on the object")
    similarity: float | None = Field(None, description="to the center, as the clusterer stored it")
    preview: str


class MembersSummary(BaseModel):
    total: int = Field(description="objects in the cluster, its center included")
    satellites: int
    by_source: dict[str, int]
    sample: list[Member] = Field(description="satellites, from the most to the least similar")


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


# ------------------------------------------------------------------ helpers
class _Pictures:
    """A small LRU of rendered PNGs per app (rendering a big cloud takes tens of ms)."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.size = 0
        self.items: OrderedDict[tuple[int, str], bytes] = OrderedDict()
        self.lock = threading.Lock()

    def get(self, key: tuple[int, str]) -> bytes | None:
        with self.lock:
            hit = self.items.get(key)
            if hit is not None:
                self.items.move_to_end(key)
            return hit

    def put(self, key: tuple[int, str], png: bytes) -> None:
        with self.lock:
            if key in self.items:
                return
            self.items[key] = png
            self.size += len(png)
            while self.size > self.limit and self.items:
                _, old = self.items.popitem(last=False)
                self.size -= len(old)


def _app_state(request: Request, name: str, make: Any) -> Any:
    state: State = request.app.state
    with _state_lock:
        found = getattr(state, name, None)
        if found is None:
            found = make()
            setattr(state, name, found)
    return found


def _url(object_id: int, name: str) -> str:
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
                url=_url(object_id, "depth"),
                alt=f"Depth crop of object {object_id}, near bright, far dark",
            )
        )
    if "points" in media:
        for v in render.VIEWS:
            views.append(
                View(
                    name=v,
                    url=_url(object_id, v),
                    alt=f"{v.capitalize()} view of object {object_id}",
                )
            )
    if not views:
        views.append(
            View(
                name="features",
                url=_url(object_id, "features"),
                alt=f"Feature vector of object {object_id} as a heat map",
            )
        )
    return views


def _render(svc: ServiceState, object_id: int, name: ViewName) -> bytes:
    repo = svc.repo
    row = repo.get_object(object_id)
    if row is None:
        raise NotFound(f"no object {object_id}")
    if name in render.VIEWS or (name == "preview" and row["kind"] == "points"):
        found = repo.get_media(object_id, "points")
        if found is None:
            raise NotFound(f"object {object_id} has no point cloud")
        pts = render.load_points(found[1])
        if name == "preview":
            return render.point_view(pts, "top", size=96)
        return render.point_view(pts, name)
    if name == "depth":
        found = repo.get_media(object_id, "depth")
        if found is None:
            raise NotFound(f"object {object_id} has no depth crop")
        return render.depth_colour(found[1])
    if name == "preview":
        rgb = repo.get_media(object_id, "rgb")
        if rgb is not None:
            return render.thumbnail(rgb[1], 96)
    x = repo.feature_vector(object_id)
    if x is None:
        raise NotFound(f"object {object_id} has no feature vector")
    if name == "preview":
        return render.thumbnail(render.feature_map(x, min_size=96), 96)
    return render.feature_map(x)


def _similarity(delta: float | None) -> float | None:
    # The clusterer stores δ = 1/s (see app.db.models.Object.stored_delta).
    if delta is None or delta <= 0 or not np.isfinite(delta):
        return None
    return 1.0 / delta


def _cluster_public(row: dict[str, Any]) -> ClusterPublic:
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
        created_at=aware(row["created_at"]).isoformat(),  # type: ignore[union-attr]
        preview=_url(row["id"], "preview"),
    )


# ------------------------------------------------------------------- routes
@router.get(
    "/objects/{object_id}/views/{name}.png",
    response_class=Response,
    responses={200: {"content": {"image/png": {}}}},
)
def object_view(
    object_id: PathId, name: ViewName, request: Request, svc: Services, who: SignedIn
) -> Response:
    """A picture of an object rendered on the server (PNG)."""
    cache: _Pictures = _app_state(request, "oscl_pictures", lambda: _Pictures(_CACHE_BYTES))
    png = cache.get((object_id, name))
    if png is None:
        png = _render(svc, object_id, name)
        cache.put((object_id, name), png)
    return Response(png, media_type="image/png", headers=_IMMUTABLE)


@router.get("/queries/{query_id}/card")
def query_card(
    query_id: PathId,
    svc: Services,
    who: Supervisor,
    sample: Annotated[int, Query(ge=0, le=60, description="satellites to include")] = 12,
) -> QueryCard:
    """A query with its center, the center's pictures and a sample of its satellites."""
    q = svc.repo.get_query(query_id)
    if q is None:
        raise NotFound(f"no query {query_id}")
    center_id = int(q["object_id"])
    row = svc.repo.get_object(center_id)
    if row is None:  # pragma: no cover - a query's center always exists
        raise NotFound(f"no object {center_id}")
    media = svc.repo.media_names(center_id)
    extent = None
    if "points" in media:
        found = svc.repo.get_media(center_id, "points")
        if found is not None:
            extent = render.extent(render.load_points(found[1]))
    # The cluster as it is now (the center may have been dissolved into another).
    cluster = int(row["center_id"])
    sats = svc.repo.satellites_by_similarity(cluster)
    picks: list[int] = []
    if sats and sample:
        # Evenly along the similarity ranking: the closest, the farthest and between.
        idx = np.unique(np.rint(np.linspace(0, len(sats) - 1, min(sample, len(sats)))))
        picks = [int(i) for i in idx]
    chosen = [sats[i] for i in picks]
    rows = {r["id"]: r for r in svc.repo.objects_by_id([oid for oid, _ in chosen])}
    members = [
        Member(
            id=oid,
            kind=rows[oid]["kind"],
            label=rows[oid]["label"],
            label_source=rows[oid]["label_source"],
            label_confidence=rows[oid].get("label_confidence"),
            similarity=_similarity(delta),
            preview=_url(oid, "preview"),
        )
        for oid, delta in chosen
        if oid in rows
    ]
    center = CenterCard(
        **object_public(row, media).model_dump(),
        views=object_views(center_id, row["kind"], media),
        preview=_url(center_id, "preview"),
        extent=extent,
    )
    return QueryCard(
        query=query_public(q),
        center=center,
        members=MembersSummary(
            total=len(sats) + 1,
            satellites=len(sats),
            by_source=svc.repo.cluster_counts(cluster),
            sample=members,
        ),
    )


@router.get("/clusters")
def list_clusters(
    svc: Services,
    who: SignedIn,
    sort: Literal["size", "pending", "recent"] = "size",
    label_source: Annotated[
        str | None, Query(pattern=f"^({'|'.join(SOURCES)})$", description="the center's")
    ] = None,
    stream: StreamFilter = None,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    offset: Annotated[int, Query(ge=0, le=INT64_MAX)] = 0,
) -> ClustersPublic:
    """Clusters (their centers) with member counts by label source; ``count`` is the total."""
    rows, total = svc.repo.list_clusters(
        stream=stream, label_source=label_source, sort=sort, limit=limit, offset=offset
    )
    return ClustersPublic(data=[_cluster_public(r) for r in rows], count=total)


@router.get("/clusters/{center_id}")
def get_cluster(
    center_id: Annotated[
        int, Path(description="object id of the center", ge=-INT64_MAX - 1, le=INT64_MAX)
    ],
    svc: Services,
    who: SignedIn,
) -> ClusterPublic:
    """One cluster by its center's object id (404 if that object is not a center)."""
    row = svc.repo.get_object(center_id)
    if row is None:
        raise NotFound(f"no object {center_id}")
    if row["role"] != 1:
        raise NotFound(f"object {center_id} is not a center; its cluster is {row['center_id']}")
    counts = svc.repo.cluster_counts(center_id)
    return _cluster_public(
        {
            **row,
            **counts,
            "size": sum(counts.values()),
            "query_id": row.get("query_id") if row["label_source"] == "pending" else None,
        }
    )


@router.get("/metrics/timeline")
def timeline(
    request: Request, svc: Services, who: SignedIn, stream: StreamFilter = None
) -> dict[str, Any]:
    """The history per time bucket, replayed from the event log (cached by last event id).

    Each bucket has the objects posted (and per minute), queries asked, answered,
    withdrawn and reopened in it, and at its end: labels by source, pending queries,
    clusters, and over objects with a ground truth ``accuracy`` (label equals the
    truth; pending counts as wrong), ``accuracy_labelled`` (among labelled ones) and
    ``v_measure`` (clusters against truths). Beside the buckets: ``answers`` (human
    answers given so far) and ``by_answers``, the accuracy against them
    (``[{answers, accuracy}]``, one point per answer count, at most 300).
    ``?stream=`` replays that stream's events only (each stream's timeline is kept).
    """
    if stream is not None and stream not in svc.writer.stream_names():
        raise NotFound(f"no stream {stream!r}")
    timelines: dict[str | None, Timeline] = _app_state(request, "oscl_timelines", dict)
    with _state_lock:
        tl = timelines.setdefault(stream, Timeline())
    with tl.lock:
        tl.advance(
            lambda after, limit: svc.repo.events_after(after, limit, stream),
            svc.repo.ground_truths_between,
        )
        return tl.series()

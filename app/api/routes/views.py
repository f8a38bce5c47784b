"""What the browser pages need beyond the resource routes: pictures, cards, clusters, history.

- ``GET /api/v1/objects/{id}/views/{top,side,front}.png`` — a point cloud seen from
  three sides; ``depth.png`` — the depth crop in a perceptual colour map;
  ``features.png`` — the feature vector as a heat map; ``preview.png`` — the one small
  picture that stands for the object in a strip (RGB, else top view, else features).
- ``GET /api/v1/queries/{id}/card`` — everything the labelling page shows for one
  query in one round trip: the query, its center, its pictures, the cluster's most
  informative member, and a sample of the satellites the answer will label, nearest
  first, the far ones flagged, with the typical similarity that puts a suggestion's
  similarity in words.
- ``GET /api/v1/objects/{id}/cloud.npy`` — an RGB-D crop back-projected to a coloured
  point cloud (n × 6 float32: x, y, z in metres, r, g, b in 0–1) for the 3D viewer.
- ``GET /api/v1/me/answers`` — the signed-in supervisor's recent answers and
  corrections, each with whether it still holds (undone or changed since).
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
from ...web import cloud, render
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
# A satellite less similar than FAR_RATIO x its cluster's median is flagged "far".
FAR_RATIO = 0.5
# The most informative member is looked for among this many nearest satellites.
EXEMPLAR_POOL = 400
COUNTED = 2000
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


def cloud_url(object_id: int, media: list[str]) -> str | None:
    """Where the 3D viewer gets an object's cloud: the robot's points, or the depth crop's."""
    if "points" in media:
        return f"/api/v1/objects/{object_id}/media/points"
    if "depth" in media:
        return f"/api/v1/objects/{object_id}/cloud.npy"
    return None


def _points_in(svc: ServiceState, object_id: int) -> tuple[int, tuple[float, float, float]] | None:
    found = svc.repo.get_media(object_id, "points")
    if found is None:
        return None
    pts = render.load_points(found[1])
    return len(pts), render.extent(pts)


def _exemplar(
    svc: ServiceState, sats: list[tuple[int, float | None]], kind: str
) -> tuple[int, str] | None:
    """The member that shows the cluster best, and why: the largest of the nearer half
    (most points, or the largest RGB crop), the nearest on a tie; the nearest for a
    cluster of feature vectors. A 6-point center says little; its best member may."""
    if not sats:
        return None
    pool = sats[: max(1, min(EXEMPLAR_POOL, (len(sats) + 1) // 2))]
    name = {"points": "points", "rgbd": "rgb"}.get(kind)
    sizes = svc.repo.media_sizes([oid for oid, _ in pool], name) if name else {}
    if not sizes:
        return pool[0][0], "the nearest member"
    rank = {oid: i for i, (oid, _) in enumerate(pool)}
    best = max(sizes, key=lambda oid: (sizes[oid], -rank[oid]))
    what = "most points" if kind == "points" else "largest crop"
    return best, f"the {what} among the nearer half of the cluster"


@router.get("/queries/{query_id}/card")
def query_card(
    query_id: PathId,
    svc: Services,
    who: Supervisor,
    sample: Annotated[int, Query(ge=0, le=60, description="satellites to include")] = 12,
) -> QueryCard:
    """A query with its center, the center's pictures, the cluster's most informative
    member and a sample of its satellites (nearest first, far ones flagged)."""
    q = svc.repo.get_query(query_id)
    if q is None:
        raise NotFound(f"no query {query_id}")
    center_id = int(q["object_id"])
    row = svc.repo.get_object(center_id)
    if row is None:  # pragma: no cover - a query's center always exists
        raise NotFound(f"no object {center_id}")
    media = svc.repo.media_names(center_id)
    counted = _points_in(svc, center_id) if "points" in media else None
    # The cluster as it is now (the center may have been dissolved into another).
    cluster = int(row["center_id"])
    sats = svc.repo.satellites_by_similarity(cluster)
    sims = [_similarity(d) for _, d in sats]
    known = sorted(x for x in sims if x is not None)
    median = known[len(known) // 2] if known else None
    if median is None:
        typical = svc.repo.typical_delta(row["stream"])
        median_stream = _similarity(typical)
    else:
        median_stream = median

    def far(sim: float | None) -> bool:
        return sim is not None and median is not None and sim < FAR_RATIO * median

    picks: list[int] = []
    if sats and sample:
        # Evenly along the similarity ranking: the closest, the farthest and between.
        idx = np.unique(np.rint(np.linspace(0, len(sats) - 1, min(sample, len(sats)))))
        picks = [int(i) for i in idx]
    chosen = [sats[i] for i in picks]
    pick = _exemplar(svc, sats, row["kind"])
    wanted = {oid for oid, _ in chosen} | ({pick[0]} if pick else set())
    # The label mix is counted over the nearest COUNTED members (a huge cluster is sampled).
    counted_ids = {oid for oid, _ in sats[:COUNTED]}
    everyone = svc.repo.objects_by_id(sorted(counted_ids | wanted))
    rows = {r["id"]: r for r in everyone if r["id"] in wanted}
    counts: dict[str, int] = {}
    for r in everyone:
        if r["id"] in counted_ids and r["label_source"] != "pending" and r["label"] is not None:
            counts[r["label"]] = counts.get(r["label"], 0) + 1
    sim_of = {oid: sim for (oid, _), sim in zip(sats, sims, strict=True)}

    def member(oid: int) -> dict[str, Any]:
        r = rows[oid]
        return {
            "id": oid,
            "kind": r["kind"],
            "label": r["label"],
            "label_source": r["label_source"],
            "label_confidence": r.get("label_confidence"),
            "similarity": sim_of[oid],
            "far": far(sim_of[oid]),
            "preview": _url(oid, "preview"),
        }

    members = [Member(**member(oid)) for oid, _ in chosen if oid in rows]
    best = None
    if pick is not None and pick[0] in rows:
        bid = pick[0]
        bmedia = svc.repo.media_names(bid)
        bcount = _points_in(svc, bid) if "points" in bmedia else None
        best = Exemplar(
            **member(bid),
            views=object_views(bid, rows[bid]["kind"], bmedia),
            points=None if bcount is None else bcount[0],
            why=pick[1],
        )
    center = CenterCard(
        **object_public(row, media).model_dump(),
        views=object_views(center_id, row["kind"], media),
        preview=_url(center_id, "preview"),
        extent=None if counted is None else counted[1],
        points=None if counted is None else counted[0],
        cloud=cloud_url(center_id, media),
    )
    return QueryCard(
        query=query_public(q),
        center=center,
        members=MembersSummary(
            total=len(sats) + 1,
            satellites=len(sats),
            by_source=svc.repo.cluster_counts(cluster),
            sample=members,
            far=sum(1 for x in sims if far(x)),
            labels=[
                LabelCount(label=k, count=n)
                for k, n in sorted(counts.items(), key=lambda kv: (-kv[1], kv[0]))[:8]
            ],
            typical_similarity=median_stream,
            best=best,
        ),
    )


@router.get(
    "/objects/{object_id}/cloud.npy",
    response_class=Response,
    responses={200: {"content": {"application/octet-stream": {}}}},
)
def object_cloud(object_id: PathId, svc: Services, who: SignedIn) -> Response:
    """An RGB-D crop as a coloured point cloud (.npy, n × 6 float32: x y z r g b),
    back-projected through a Kinect's pinhole; LiDAR points are at ``/media/points``."""
    row = svc.repo.get_object(object_id)
    if row is None:
        raise NotFound(f"no object {object_id}")
    depth = svc.repo.get_media(object_id, "depth")
    if depth is None:
        raise NotFound(f"object {object_id} has no depth crop to make a point cloud of")
    rgb = svc.repo.get_media(object_id, "rgb")
    npy = cloud.depth_cloud(depth[1], None if rgb is None else rgb[1])
    return Response(npy, media_type="application/octet-stream", headers=_IMMUTABLE)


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


@router.get("/me/answers")
def my_answers(
    svc: Services,
    who: Supervisor,
    stream: StreamFilter = None,
    limit: Annotated[int, Query(ge=1, le=200)] = 20,
) -> MyAnswersPublic:
    """The signed-in supervisor's answers and corrections, newest first, from the stored
    answers: what survives a reload, with what to undo or correct."""
    rows = svc.repo.answers_by_user(who.id, limit, stream)
    data = []
    for r in rows:
        if r["latest_id"] == r["id"]:
            state = "holds"
        else:
            state = "undone" if r["latest_action"] == "undo" else "changed"
        data.append(
            MyAnswer(
                id=r["id"],
                object_id=r["object_id"],
                query_id=r["query_id"],
                stream=r["stream"],
                kind=r["kind"],
                action=r["action"],
                label=r["label"],
                created_at=aware(r["created_at"]).isoformat(),  # type: ignore[union-attr]
                state=state,
                label_now=r["current_label"],
                label_source_now=r["current_source"],
                preview=_url(r["object_id"], "preview"),
            )
        )
    return MyAnswersPublic(data=data, count=len(data))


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

"""Objects: robots post them; anyone signed in reads them; supervisors relabel them."""

from __future__ import annotations

import asyncio
import base64
import binascii
import functools
import io
from collections.abc import Awaitable, Callable
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Depends, Path, Query, Request, Response
from numpy.typing import NDArray
from starlette.concurrency import run_in_threadpool

from oscl_core.exceptions import InvalidInputError, OsclError
from oscl_core.readers import read_rgbd_arrays

from ...db.reads import ObjectReads
from ...errors import NotFound, PayloadTooLarge, ServiceError, Unavailable
from ...security import Principal
from ...services.writer import NewObject
from ..bodies import JsonBounds, json_body, large_body, parse, read_json, request_body
from ..deps import (
    INT64_MAX,
    ObjectsDB,
    PathId,
    Robot,
    Services,
    ServiceState,
    SignedIn,
    StreamFilter,
    Supervisor,
    may_post,
    visible,
    visible_stream,
)
from ..public import object_public
from ..schemas import (
    LabelCreate,
    LabelPublic,
    LabelsCreate,
    LabelsPublic,
    ObjectBatchCreate,
    ObjectCreate,
    ObjectPublic,
    ObjectsPublic,
)

__all__ = ["router"]

router = APIRouter(prefix="/api/v1/objects", tags=["objects"])
MAX_CROP_ASPECT = 10

_ONE = {"content": {"application/json": {"schema": ObjectCreate.model_json_schema()}}}
_MANY = {
    "content": {
        "application/json": {
            "schema": {
                "type": "object",
                "required": ["objects"],
                "additionalProperties": False,
                "properties": {
                    "objects": {
                        "type": "array",
                        "minItems": 1,
                        "items": ObjectCreate.model_json_schema(),
                    }
                },
            }
        }
    },
    "required": True,
}
_ONE["required"] = True  # type: ignore[assignment]


def _b64(name: str, text: str, at: str = "") -> bytes:
    try:
        return base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise InvalidInputError(f"{at}'{name}' is not valid base64: {exc}") from exc


def _f32_values(name: str, text: str, per_row: int, limit: int, what: str, at: str) -> Any:
    """Base64 little-endian float32 → an (n, per_row) float32 array, n ≤ ``limit``."""
    raw = _b64(name, text, at)
    row_bytes = 4 * per_row
    if len(raw) % row_bytes:
        unit = "float32s" if per_row == 1 else f"rows of {per_row} float32s"
        raise InvalidInputError(
            f"{at}'{name}' decodes to {len(raw)} bytes, not a whole number of {unit}"
        )
    n = len(raw) // row_bytes
    if n > limit:
        raise PayloadTooLarge(f"{at}{n} {what}; the limit is {limit}")
    x = np.frombuffer(raw, dtype="<f4")
    bad = np.flatnonzero(~np.isfinite(x))
    if bad.size:
        raise InvalidInputError(
            f"{at}'{name}' holds {bad.size} value(s) that are not finite "
            f"(NaN or ±inf), the first at index {int(bad[0])}"
        )
    return x.astype(np.float32).reshape(n, per_row)  # native byte order, writable


def _f32_vector(text: str, max_dim: int, at: str) -> NDArray[np.float32]:
    out: NDArray[np.float32] = _f32_values("features_f32", text, 1, max_dim, "features", at)
    return out.ravel()


def _point_cloud(body: ObjectCreate, max_points: int, at: str) -> NDArray[np.float32]:
    """The (n, 3) or (n, 4) float32 points of ``points`` or ``points_f32``, checked."""
    if body.points_f32 is not None:
        assert body.point_fields is not None  # the schema requires it with points_f32
        pts: NDArray[np.float32] = _f32_values(
            "points_f32", body.points_f32, body.point_fields, max_points, "points", at
        )
        return pts
    assert body.points is not None
    if len(body.points) > max_points:
        raise PayloadTooLarge(f"{at}{len(body.points)} points; the limit is {max_points}")
    with np.errstate(over="ignore"):  # beyond float32 → inf, refused just below
        pts = np.asarray(body.points, dtype=np.float32)
    if not np.isfinite(pts).all():
        raise InvalidInputError(f"{at}'points' hold a value beyond float32's range (±3.4e38)")
    return pts


@dataclass
class _Decoded:
    """A checked payload; ``job`` starts its feature extraction (None: a given vector)."""

    obj: NewObject
    job: Callable[[], Future[NDArray[np.float32]]] | None = None


def _decode(body: ObjectCreate, svc: ServiceState, index: int | None) -> _Decoded:
    """Decode and check one payload (request thread); nothing is started yet."""
    s = svc.settings
    at = "" if index is None else f"object {index}: "
    meta = functools.partial(
        NewObject, stream=body.stream, source_ref=body.source_ref, ground_truth=body.ground_truth
    )
    if body.features is not None:
        if len(body.features) > s.max_dim:
            raise PayloadTooLarge(f"{at}{len(body.features)} features; the limit is {s.max_dim}")
        return _Decoded(meta(vector=np.asarray(body.features, dtype=np.float64)))
    if body.features_f32 is not None:
        return _Decoded(meta(vector=_f32_vector(body.features_f32, s.max_dim, at)))
    if body.kind == "points":
        pts = _point_cloud(body, s.max_points, at)
        buf = io.BytesIO()
        np.save(buf, pts, allow_pickle=False)
        obj = meta(
            vector=np.empty(0, np.float32),
            kind="points",
            media=[("points", "application/x-npy", buf.getvalue())],
        )
        return _Decoded(obj, functools.partial(svc.features.lidar, pts))
    assert body.rgb is not None
    assert body.depth is not None
    rgb, depth = _b64("rgb", body.rgb, at), _b64("depth", body.depth, at)
    mask = None if body.mask is None else _b64("mask", body.mask, at)
    try:
        crop = read_rgbd_arrays(rgb, depth, mask, max_pixels=s.max_image_pixels, loc=body.loc)
    except InvalidInputError as exc:
        raise InvalidInputError(f"{at}{exc}") from exc
    h, w = crop.depth.shape
    if max(h, w) > MAX_CROP_ASPECT * min(h, w):
        # The HMP size rule scales the short side up to 50 px: a 4000 × 10 crop would
        # become 20,000 × 50 px per channel, seconds of a worker for no real object.
        raise InvalidInputError(
            f"{at}the crop is {w} × {h} px; an aspect ratio above {MAX_CROP_ASPECT}:1 is refused"
        )
    media = [("rgb", "image/png", rgb), ("depth", "image/png", depth)]
    if mask is not None:
        media.append(("mask", "image/png", mask))
    obj = meta(vector=np.empty(0, np.float32), kind="rgbd", media=media)
    return _Decoded(obj, functools.partial(svc.features.rgbd, crop.rgb, crop.depth, crop.loc))


async def _ready(decoded: list[_Decoded]) -> list[NewObject]:
    """Compute the features of every decoded payload (worker processes, in parallel).

    The writer gets an object only once its vector exists, so a slow crop never
    holds up the answers and the other robots queued behind it. Objects are then
    inserted in the order they become ready (one request's objects stay in order).
    """
    jobs = [(d, asyncio.wrap_future(d.job())) for d in decoded if d.job is not None]
    for d, fut in jobs:
        try:
            d.obj.vector = await fut
        except (OsclError, ServiceError):
            raise
        except Exception as exc:  # a crashed worker: the pool is rebuilt on the next call
            svc_error = Unavailable(f"feature extraction failed: {type(exc).__name__}: {exc}")
            raise svc_error from exc
    return [d.obj for d in decoded]


# Members of one object's JSON (its fields, with room for a client's repeats), and the
# values of a point's row (3 or 4; more is refused by the schema, after parsing).
_FIELDS, _ROW = 32, 8


def _bounds(s: Any, batch: bool) -> JsonBounds:
    """What a robot's body may hold, depth by depth, before it is parsed at all."""
    longest = max(s.max_dim, s.max_points)
    one = (_FIELDS, longest, _ROW)
    names = ("fields in an object", "values in one list", "values in one point")
    if not batch:
        return JsonBounds(one, s.max_json_values, names)
    return JsonBounds(
        (_FIELDS, s.max_batch, *one),
        s.max_json_values,
        ("fields in the body", "objects in one batch", *names),
    )


async def _insert(
    svc: ServiceState, items: list[NewObject], turn: Callable[[], Awaitable[None]]
) -> list[dict[str, Any]]:
    """Hand the objects to the writer once the robot's earlier posts were handed over."""
    await turn()
    result: list[dict[str, Any]] = await asyncio.wrap_future(svc.writer.insert(items))
    return result


@router.post("", status_code=201, openapi_extra={"requestBody": _ONE})
@large_body
async def create_object(request: Request, svc: Services, robot: Robot) -> ObjectPublic:
    """Ingest one object; answered once it is durably stored, with its label if known."""
    async with svc.features.in_order(robot.id) as turn:
        raw = await read_json(request, _bounds(svc.settings, batch=False))
        body = await run_in_threadpool(parse, ObjectCreate, raw)
        may_post(robot, body.stream)
        [item] = await _ready([await run_in_threadpool(_decode, body, svc, None)])
        [rec] = await _insert(svc, [item], turn)
    return object_public(rec, [m[0] for m in item.media], ground_truth=body.ground_truth)


@router.post("/batch", status_code=201, openapi_extra={"requestBody": _MANY})
@large_body
async def create_objects(request: Request, svc: Services, robot: Robot) -> ObjectsPublic:
    """Ingest many objects in order, all or none (at most ``OSCL_MAX_BATCH``)."""
    async with svc.features.in_order(robot.id) as turn:
        raw = await read_json(request, _bounds(svc.settings, batch=True))
        body: ObjectBatchCreate = await run_in_threadpool(parse, ObjectBatchCreate, raw)
        if len(body.objects) > svc.settings.max_batch:
            raise PayloadTooLarge(
                f"{len(body.objects)} objects in one batch; the limit is {svc.settings.max_batch}"
            )
        for i, o in enumerate(body.objects):
            may_post(robot, o.stream, f"object {i}: ")
        decoded = await run_in_threadpool(
            lambda: [_decode(o, svc, i) for i, o in enumerate(body.objects)]
        )
        items = await _ready(decoded)
        recs = await _insert(svc, items, turn)
    data = [
        object_public(r, [m[0] for m in it.media], ground_truth=o.ground_truth)
        for r, it, o in zip(recs, items, body.objects, strict=True)
    ]
    return ObjectsPublic(data=data, count=len(data))


@router.post("/labels", openapi_extra=request_body(LabelsCreate))
async def relabel_many(
    svc: Services,
    who: Supervisor,
    body: Annotated[LabelsCreate, Depends(json_body(LabelsCreate))],
) -> LabelsPublic:
    """Human labels for several objects in one action, all or none (one writer command):
    how a supervisor splits a mixed cluster. Each is what ``POST /objects/{id}/label``
    does; 404 names a missing object, 409 a center another supervisor holds."""
    seen: set[int] = set()
    for item in body.labels:
        if item.object_id in seen:
            raise InvalidInputError(f"object {item.object_id} is listed twice")
        seen.add(item.object_id)
    pairs = [(item.object_id, item.label) for item in body.labels]
    result = await asyncio.wrap_future(svc.writer.label_many(pairs, who.id))
    return LabelsPublic(**result)


@router.get("")
def list_objects(
    objects: ObjectsDB,
    who: SignedIn,
    stream: StreamFilter = None,
    after: int = Query(0, ge=0, le=INT64_MAX, description="return objects with a larger id"),
    limit: int = Query(100, ge=1, le=1000),
    label_source: str | None = Query(None, pattern="^(human|propagated|predicted|pending)$"),
) -> ObjectsPublic:
    visible_stream(who, stream)
    rows = objects.list_objects(
        stream=stream, after=after, limit=limit, label_source=label_source, streams=who.streams
    )
    return _with_media(objects, rows)


def _with_media(objects: ObjectReads, rows: list[dict[str, Any]]) -> ObjectsPublic:
    """A page of objects, each with the names of its media (one query for the page)."""
    media = objects.media_names_of([r["id"] for r in rows])
    return ObjectsPublic(data=[object_public(r, media[r["id"]]) for r in rows], count=len(rows))


def _existing(objects: ObjectReads, object_id: int, who: Principal) -> dict[str, Any]:
    """The object (404 if there is none, or it is outside a scoped key's streams)."""
    return visible(who, objects.get_object(object_id), f"object {object_id}")


@router.get("/{object_id}")
def get_object(object_id: PathId, objects: ObjectsDB, who: SignedIn) -> ObjectPublic:
    """One object, its current label (and a guess while it is pending) and its cluster."""
    row = _existing(objects, object_id, who)
    return object_public(row, objects.media_names(object_id))


@router.get("/{object_id}/cluster")
def get_cluster(
    object_id: PathId,
    objects: ObjectsDB,
    who: SignedIn,
    after: int = Query(0, ge=0, le=INT64_MAX),
    limit: int = Query(100, ge=1, le=1000),
) -> ObjectsPublic:
    """The members of the object's cluster (its center first if ``after`` is 0)."""
    center = _existing(objects, object_id, who)["center_id"]
    rows = objects.cluster_members(center, limit, after)
    return _with_media(objects, rows)


MediaName = Annotated[str, Path(pattern=r"^[a-z0-9_]{1,40}$", description="rgb, depth, …")]


@router.get("/{object_id}/media/{name}")
def get_media(object_id: PathId, name: MediaName, objects: ObjectsDB, who: SignedIn) -> Response:
    """What the robot sent: ``rgb``, ``depth``, ``mask`` (PNG) or ``points`` (.npy)."""
    if who.streams is not None:
        _existing(objects, object_id, who)
    found = objects.get_media(object_id, name)
    if found is None:
        raise NotFound(f"object {object_id} has no {name!r} media")
    return Response(found[1], media_type=found[0], headers={"Cache-Control": "max-age=86400"})


@router.post("/{object_id}/label", openapi_extra=request_body(LabelCreate))
async def relabel(
    object_id: PathId,
    svc: Services,
    who: Supervisor,
    body: Annotated[LabelCreate, Depends(json_body(LabelCreate))],
) -> LabelPublic:
    """A human label for any object (a correction); its satellites follow if it is a center."""
    result = await asyncio.wrap_future(svc.writer.set_label(object_id, body.label, who.id))
    return LabelPublic(**result)


@router.delete("/{object_id}/label")
async def undo_label(object_id: PathId, svc: Services, who: Supervisor) -> LabelPublic:
    """Withdraw the human label (undo); a center's question goes back to the queue."""
    result = await asyncio.wrap_future(svc.writer.set_label(object_id, None, who.id))
    return LabelPublic(**result)

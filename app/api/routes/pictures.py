"""An object's pictures drawn on the server (``app.web.pictures``) and its RGB-D crop
as a point cloud for the 3D viewer.

- ``GET /api/v1/objects/{id}/views/{top,side,front}.png`` — a point cloud seen from
  three sides; ``depth.png`` — the depth crop in a perceptual colour map;
  ``features.png`` — the feature vector as a heat map; ``preview.png`` — the one small
  picture that stands for the object in a strip (RGB, else top view, else features).
- ``GET /api/v1/objects/{id}/cloud.npy`` — an RGB-D crop back-projected to a coloured
  point cloud (n × 6 float32: x, y, z in metres, r, g, b in 0–1).
"""

from __future__ import annotations

from fastapi import APIRouter, Response

from ...errors import NotFound
from ...web import cloud
from ...web.pictures import ViewName, draw
from ..deps import ObjectsDB, PathId, Services, SignedIn, visible

__all__ = ["router"]

router = APIRouter(prefix="/api/v1/objects", tags=["objects"])

# Rendered pictures never change (an object's media and vector are immutable).
_IMMUTABLE = {"Cache-Control": "private, max-age=86400, immutable"}


@router.get(
    "/{object_id}/views/{name}.png",
    response_class=Response,
    responses={200: {"content": {"image/png": {}}}},
)
def object_view(object_id: PathId, name: ViewName, svc: Services, who: SignedIn) -> Response:
    """A picture of an object rendered on the server (PNG)."""
    if who.streams is not None:
        visible(who, svc.reads.objects.get_object(object_id), f"object {object_id}")
    png = svc.pictures.get((object_id, name))
    if png is None:
        png = draw(svc.reads.objects, object_id, name)
        svc.pictures.put((object_id, name), png)
    return Response(png, media_type="image/png", headers=_IMMUTABLE)


@router.get(
    "/{object_id}/cloud.npy",
    response_class=Response,
    responses={200: {"content": {"application/octet-stream": {}}}},
)
def object_cloud(object_id: PathId, objects: ObjectsDB, who: SignedIn) -> Response:
    """An RGB-D crop as a coloured point cloud (.npy, n × 6 float32: x y z r g b),
    back-projected through a Kinect's pinhole; LiDAR points are at ``/media/points``."""
    visible(who, objects.get_object(object_id), f"object {object_id}")
    depth = objects.get_media(object_id, "depth")
    if depth is None:
        raise NotFound(f"object {object_id} has no depth crop to make a point cloud of")
    rgb = objects.get_media(object_id, "rgb")
    npy = cloud.depth_cloud(depth[1], None if rgb is None else rgb[1])
    return Response(npy, media_type="application/octet-stream", headers=_IMMUTABLE)

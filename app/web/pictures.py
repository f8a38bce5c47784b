"""The pictures of an object drawn on the server, and the cache that keeps them.

``top``, ``side``, ``front``: a point cloud seen from three sides; ``depth``: the
depth crop in a perceptual colour map; ``features``: the feature vector as a heat
map; ``preview``: the one small picture that stands for the object in a strip (RGB,
else the top view, else the features). An object's media and vector never change,
so neither does a picture of it.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from typing import Literal

from ..db.reads import ObjectReads
from ..errors import NotFound
from . import render

__all__ = ["CACHE_BYTES", "Pictures", "ViewName", "draw", "points_in"]

ViewName = Literal["top", "side", "front", "depth", "features", "preview"]
CACHE_BYTES = 64 * 2**20


class Pictures:
    """A small LRU of rendered PNGs per app (rendering a big cloud takes tens of ms)."""

    def __init__(self, limit: int = CACHE_BYTES) -> None:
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


def draw(objects: ObjectReads, object_id: int, name: ViewName) -> bytes:
    """The PNG of one of an object's pictures; :class:`NotFound` if it has no such thing."""
    row = objects.get_object(object_id)
    if row is None:
        raise NotFound(f"no object {object_id}")
    if name in render.VIEWS or (name == "preview" and row["kind"] == "points"):
        found = objects.get_media(object_id, "points")
        if found is None:
            raise NotFound(f"object {object_id} has no point cloud")
        pts = render.load_points(found[1])
        if name == "preview":
            return render.point_view(pts, "top", size=96)
        return render.point_view(pts, name)
    if name == "depth":
        found = objects.get_media(object_id, "depth")
        if found is None:
            raise NotFound(f"object {object_id} has no depth crop")
        return render.depth_colour(found[1])
    if name == "preview":
        rgb = objects.get_media(object_id, "rgb")
        if rgb is not None:
            return render.thumbnail(rgb[1], 96)
    x = objects.feature_vector(object_id)
    if x is None:
        raise NotFound(f"object {object_id} has no feature vector")
    if name == "preview":
        return render.thumbnail(render.feature_map(x, min_size=96), 96)
    return render.feature_map(x)


def points_in(
    objects: ObjectReads, object_id: int
) -> tuple[int, tuple[float, float, float]] | None:
    """How many points an object's cloud has and its bounding box size (None: no cloud)."""
    found = objects.get_media(object_id, "points")
    if found is None:
        return None
    pts = render.load_points(found[1])
    return len(pts), render.extent(pts)

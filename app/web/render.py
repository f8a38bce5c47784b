"""Server-side pictures of an object for a person: colour-mapped depth, point-cloud views, features.

Everything here is numpy + Pillow and returns PNG bytes. Colours come from a
perceptually uniform map (viridis) so that equal steps in depth or height read as
equal steps in brightness, also in grey and for colour-blind supervisors.

Point clouds are drawn in their own frame, taken as the robot convention
(x forward, y left, z up; KITTI's Velodyne and ROS REP 103): *top* looks down the
z axis (forward is up in the picture), *side* looks from the object's right
(along +y; forward is to the right), *front* looks back at it from ahead (along −x;
its left is on the picture's right). The three views share one scale, so sizes
compare across them, and nearer points are drawn brighter and over farther ones.

Example
-------
>>> import numpy as np
>>> pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float32)
>>> png = point_view(pts, "top", size=32)
>>> png[:8] == b"\\x89PNG\\r\\n\\x1a\\n"
True
"""

from __future__ import annotations

import io
import math
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from PIL import Image

__all__ = [
    "VIEWS",
    "View",
    "depth_colour",
    "dot_size",
    "extent",
    "feature_map",
    "load_points",
    "point_view",
    "thumbnail",
    "viridis",
]

View = Literal["top", "side", "front"]
VIEWS: tuple[View, ...] = ("top", "side", "front")

# Polynomial fit of matplotlib's viridis (degree 6 per channel, Horner order c0..c6);
# within 4/255 of the 256-entry table everywhere (checked in the tests against matplotlib).
_VIRIDIS = np.array(
    [
        [0.2777273272234177, 0.005407344544966578, 0.3340998053353061],
        [0.1050930431085774, 1.404613529898575, 1.384590162594685],
        [-0.3308618287255563, 0.214847559468213, 0.09509516302823659],
        [-4.634230498983486, -5.799100973351585, -19.33244095627987],
        [6.228269936347081, 14.17993336680509, 56.69055260068105],
        [4.776384997670288, -13.74514537774601, -65.35303263337234],
        [-5.435455855934631, 4.645852612178535, 26.3124352495832],
    ]
)
_LUT: NDArray[np.uint8] | None = None

# Pixel axes (horizontal, vertical-up) and the axis towards the viewer, with signs.
_AXES: dict[View, tuple[tuple[int, float], tuple[int, float], tuple[int, float]]] = {
    "top": ((1, -1.0), (0, 1.0), (2, 1.0)),
    "side": ((0, 1.0), (2, 1.0), (1, -1.0)),
    "front": ((1, 1.0), (2, 1.0), (0, 1.0)),
}


def viridis(t: NDArray[np.floating]) -> NDArray[np.uint8]:
    """Map values in [0, 1] (clipped) to viridis RGB, shape ``t.shape + (3,)``, uint8.

    >>> viridis(np.array([0.0, 1.0])).tolist()
    [[71, 1, 85], [252, 231, 33]]
    """
    global _LUT
    if _LUT is None:
        x = np.linspace(0.0, 1.0, 256)[:, None]
        rgb = np.zeros((256, 3))
        for c in _VIRIDIS[::-1]:
            rgb = rgb * x + c
        _LUT = np.clip(np.rint(rgb * 255), 0, 255).astype(np.uint8)
    idx = np.rint(np.clip(np.nan_to_num(t, nan=0.0), 0.0, 1.0) * 255).astype(np.intp)
    out: NDArray[np.uint8] = _LUT[idx]
    return out


def _png(pixels: NDArray[np.uint8]) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(pixels).save(buf, format="PNG", optimize=False, compress_level=6)
    return buf.getvalue()


def depth_colour(png: bytes) -> bytes:
    """A 16-bit depth PNG (millimetres, 0 = no reading) as an RGBA viridis PNG.

    Near is bright, far is dark; the range is the 2nd–98th percentile of the valid
    readings, so one stray far pixel does not flatten the object. No reading is
    transparent.
    """
    with Image.open(io.BytesIO(png)) as im:
        d = np.asarray(im).astype(np.float64)
    if d.ndim == 3:  # a colour PNG sent as depth: use its first channel
        d = d[..., 0]
    valid = d > 0
    out = np.zeros((*d.shape, 4), dtype=np.uint8)
    if valid.any():
        lo, hi = np.percentile(d[valid], [2.0, 98.0])
        span = hi - lo if hi > lo else 1.0
        near = 1.0 - (d - lo) / span
        out[..., :3] = viridis(near)
        out[..., 3] = np.where(valid, 255, 0).astype(np.uint8)
    return _png(out)


def load_points(npy: bytes) -> NDArray[np.float32]:
    """The stored ``points`` media (``.npy``, n × 3 or n × 4) as finite n × 3 float32."""
    arr = np.load(io.BytesIO(npy), allow_pickle=False)
    pts = np.asarray(arr, dtype=np.float32).reshape(-1, arr.shape[-1] if arr.ndim > 1 else 3)
    pts = pts[:, :3]
    return pts[np.isfinite(pts).all(axis=1)]


def extent(points: NDArray[np.float32]) -> tuple[float, float, float]:
    """The bounding box's size along x, y, z (0 for an empty cloud)."""
    if len(points) == 0:
        return (0.0, 0.0, 0.0)
    size = points.max(axis=0) - points.min(axis=0)
    return (float(size[0]), float(size[1]), float(size[2]))


def dot_size(n: int, size: int = 240) -> int:
    """The side in pixels of one point's dot in a ``size`` px view of ``n`` points:
    about a quarter of the spacing of n points spread over the picture, 1 to 8 px.

    >>> [dot_size(n) for n in (6, 50, 600, 4000, 100_000)]
    [8, 8, 2, 1, 1]
    """
    if n <= 0:
        return 1
    return int(min(8, max(1, round(size / (4 * math.sqrt(n))))))


def point_view(points: NDArray[np.float32], view: View, size: int = 240) -> bytes:
    """One orthographic view of a point cloud as a ``size`` × ``size`` RGBA PNG.

    A z-buffer keeps the nearest point of each pixel. Dots grow as clouds shrink
    (:func:`dot_size`), so that a 6-point crop reads as a shape, not as 1-pixel specks.
    """
    img = np.zeros((size, size, 4), dtype=np.uint8)
    if len(points) == 0:
        return _png(img)
    (h_ax, h_sign), (v_ax, v_sign), (d_ax, d_sign) = _AXES[view]
    # float64: a cloud spanning ±3e38 (valid float32) would overflow its extent in float32.
    points = np.asarray(points, dtype=np.float64)
    lo, hi = points.min(axis=0), points.max(axis=0)
    mid = (lo + hi) / 2
    pad = 6
    # One scale for the three views: the largest extent fills the picture.
    scale = (size - 2 * pad - 1) / max(float((hi - lo).max()), 1e-6)
    p = points - mid
    u = np.rint(size / 2 + h_sign * p[:, h_ax] * scale).astype(np.intp)
    v = np.rint(size / 2 - v_sign * p[:, v_ax] * scale).astype(np.intp)
    depth_span = float(hi[d_ax] - lo[d_ax])
    near = (d_sign * p[:, d_ax]) / depth_span + 0.5 if depth_span > 0 else np.full(len(p), 1.0)
    zbuf = np.full(size * size, -np.inf)
    dot = dot_size(len(points), size)
    lo_off = -(dot // 2)
    offsets = [(du, dv) for du in range(lo_off, lo_off + dot) for dv in range(lo_off, lo_off + dot)]
    for du, dv in offsets:
        uu, vv = np.clip(u + du, 0, size - 1), np.clip(v + dv, 0, size - 1)
        np.maximum.at(zbuf, vv * size + uu, near)
    hit = np.isfinite(zbuf)
    # Dim the far end a little less than the map's black so that far points stay visible.
    shade = 0.15 + 0.85 * np.clip(zbuf[hit], 0.0, 1.0)
    flat = img.reshape(-1, 4)
    flat[hit, :3] = viridis(shade)
    flat[hit, 3] = 255
    return _png(img)


def feature_map(vector: NDArray[np.floating], min_size: int = 128) -> bytes:
    """A feature vector drawn as a square heat map (row-major cells, viridis).

    Objects with no picture (robots that send only features) still get a face:
    similar vectors look alike. Values are scaled by the largest magnitude; small
    vectors are enlarged with square cells of at least ``min_size`` pixels in all.
    """
    x = np.nan_to_num(np.asarray(vector, dtype=np.float64).ravel())
    n = max(len(x), 1)
    cols = rows = math.ceil(math.sqrt(n))
    top = float(np.abs(x).max()) if len(x) else 0.0
    t = np.zeros(rows * cols)
    t[: len(x)] = np.abs(x) / top if top > 0 else 0.0
    img = np.zeros((rows * cols, 4), dtype=np.uint8)
    img[:, :3] = viridis(t)
    img[:, 3] = 255
    img[len(x) :, 3] = 0
    cell = max(1, math.ceil(min_size / cols))
    grid = img.reshape(rows, cols, 4).repeat(cell, axis=0).repeat(cell, axis=1)
    return _png(np.ascontiguousarray(grid))


def thumbnail(png: bytes, size: int = 96) -> bytes:
    """A PNG scaled down to fit ``size`` × ``size`` (never up), as PNG."""
    with Image.open(io.BytesIO(png)) as im:
        im.load()
        small = im.copy()
    if small.mode not in ("RGB", "RGBA", "L", "LA"):
        small = small.convert("RGBA")
    small.thumbnail((size, size))
    buf = io.BytesIO()
    small.save(buf, format="PNG")
    return buf.getvalue()

"""An RGB-D crop as a coloured point cloud, for the label page's 3D viewer.

Each depth pixel with a reading is back-projected through a pinhole camera with the
Kinect's focal length (the Washington RGB-D dataset's 570.3 px). The crop's place in
the frame is not stored, so its center stands for the principal point: the shape is
right up to a small shear, which a viewer that orbits the object does not show.
"""

from __future__ import annotations

import io

import numpy as np
from numpy.typing import NDArray
from PIL import Image

__all__ = ["FOCAL_PX", "MAX_POINTS", "depth_cloud", "depth_points"]

FOCAL_PX = 570.3
MAX_POINTS = 40_000


def _decode(png: bytes) -> NDArray[np.float64]:
    with Image.open(io.BytesIO(png)) as im:
        return np.asarray(im).astype(np.float64)


def depth_points(
    depth: NDArray[np.floating], rgb: NDArray[np.floating] | None = None
) -> NDArray[np.float32]:
    """Depth in millimetres (h × w, 0 = no reading) and RGB (h × w × 3, 0–255) as an
    n × 6 float32 array: x (right), y (down), z (ahead) in metres, then r, g, b in 0–1.

    >>> depth_points(np.array([[1000.0, 0.0]])).astype(float).round(4).tolist()
    [[-0.0009, 0.0, 1.0, 0.8, 0.8, 0.8]]
    """
    h, w = depth.shape
    v, u = np.nonzero(depth > 0)
    if len(u) > MAX_POINTS:  # evenly thinned: the viewer needs the shape, not every pixel
        keep = np.linspace(0, len(u) - 1, MAX_POINTS).astype(np.intp)
        u, v = u[keep], v[keep]
    z = depth[v, u] / 1000.0
    x = (u - (w - 1) / 2) * z / FOCAL_PX
    y = (v - (h - 1) / 2) * z / FOCAL_PX
    if rgb is not None and rgb.shape[:2] == depth.shape:
        colour = rgb[v, u, :3] / 255.0
    else:
        colour = np.full((len(u), 3), 0.8)
    return np.column_stack([x, y, z, colour]).astype(np.float32)


def depth_cloud(depth_png: bytes, rgb_png: bytes | None = None) -> bytes:
    """:func:`depth_points` of a depth PNG (and its RGB crop), as ``.npy`` bytes."""
    d = _decode(depth_png)
    if d.ndim == 3:  # a colour PNG sent as depth: its first channel, as the views read it
        d = d[..., 0]
    rgb = None
    if rgb_png is not None:
        rgb = _decode(rgb_png)
        if rgb.ndim == 2:
            rgb = np.repeat(rgb[..., None], 3, axis=2)
    buf = io.BytesIO()
    np.save(buf, depth_points(d, rgb), allow_pickle=False)
    return buf.getvalue()

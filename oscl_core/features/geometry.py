"""Depth images, LiDAR range images and their surface normals — the inputs of HMP.

REFERENCE.md §5.3–5.5: an RGB-D crop's depth (mm) is back-projected through the
Kinect intrinsics and each pixel gets the normal of a local plane fitted by PCA
(§5.4); a LiDAR object's points are projected spherically into a range image at
0.2° per pixel (§5.5, PCL ``RangeImage::createFromPointCloud``) and get normals
the same way; both images are then resized by the 250/50 rule (§5.3 step 2,
:mod:`oscl_core.features.resize`, re-exported here).

Conventions (fixed here once for the whole project):

* **Normals point towards the sensor**: ``n · p ≤ 0`` for the point ``p`` they
  belong to (the sensor is the origin). The authors' RGB-D C++ and Bo's MATLAB
  multiply by ``sign(n · p)``, i.e. their normals point *away* from the sensor;
  PCL's ``RangeImage::getNormal`` (the authors' KITTI normals) points towards it.
  Flip the sign (``-n``) to compare with archived RGB-D normals.
* **The normal is the eigenvector of the smallest eigenvalue** of the local
  scatter matrix. The authors' C++ took the largest one (a tangent direction,
  REFERENCE §9.18), so archived RGB-D features were computed from tangents.
* **Camera frame** (RGB-D): X right, Y down, Z forward, metres.
* **Sensor frame** (LiDAR, Velodyne): x forward, y left, z up, metres. In a
  range image row 0 is the top (highest elevation) and column 0 the leftmost
  pixel as seen from the sensor (largest azimuth, since y is left).

Example
-------
>>> import numpy as np
>>> depth = np.full((3, 4), 1000.0)
>>> depth_to_points(depth, offset=(239, 319))[1, 1]
array([0., 0., 1.])
>>> resize_for_hmp(np.zeros((300, 100))).shape
(250, 83)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .._validation import Param, validate_params
from ..exceptions import DimensionMismatchError, InvalidInputError, NonFiniteInputError
from ._normals import _grid_normals, _smallest_eigvec
from .resize import cubic_weights, hmp_size, resize_for_hmp  # the resizing of §5.3 step 2

__all__ = [
    "KINECT",
    "Intrinsics",
    "RangeImage",
    "cubic_weights",
    "depth_normals",
    "depth_to_points",
    "hmp_size",
    "range_image",
    "range_normals",
    "resize_for_hmp",
    "warm_up",
]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class Intrinsics:
    """Pinhole intrinsics in pixels: focal lengths ``fx, fy``, principal point ``cx, cy``."""

    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        validate_params(
            {
                "fx": Param(float, 0.0, low_open=True),
                "fy": Param(float, 0.0, low_open=True),
                "cx": Param(float),
                "cy": Param(float),
            },
            {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy},
        )


#: The Kinect constants of the RGB-D Object Dataset (REFERENCE §5.4, Bo's ``depthtocloud``).
KINECT = Intrinsics(fx=570.3, fy=570.3, cx=320.0, cy=240.0)


@dataclass(frozen=True, eq=False, slots=True)
class RangeImage:
    """A spherical range image of a LiDAR point cloud, cropped to the occupied pixels.

    Attributes
    ----------
    depth : ndarray of shape (H, W), float64
        Range ``‖p‖`` in metres of the point that won each pixel; 0 where no point fell.
    points : ndarray of shape (H, W, 3), float64
        That point (sensor frame, metres); 0 where ``depth`` is 0.
    azimuth0 : float
        Azimuth (radians, in (−π, π]) of the left edge of column 0. Column ``c``
        covers azimuths ``(azimuth0 − (c + 1)·resolution, azimuth0 − c·resolution]``.
    elevation0 : float
        Elevation (radians) of the top edge of row 0. Row ``r`` covers elevations
        ``(elevation0 − (r + 1)·resolution, elevation0 − r·resolution]``.
    resolution : float
        Angular size of a pixel in radians, the same on both axes.
    """

    depth: FloatArray
    points: FloatArray
    azimuth0: float
    elevation0: float
    resolution: float

    @property
    def valid(self) -> NDArray[np.bool_]:
        """``(H, W)`` mask of the pixels that hold a point."""
        return self.depth > 0.0


# --------------------------------------------------------------------------- validation

_NORMAL_TABLE = {
    "radius": Param(int, 1),
    "min_neighbours": Param(int, 3),
}
_REL_THRESHOLD = Param(float, 0.0, low_open=True)


def _as_depth(depth_mm: Any) -> FloatArray:
    arr = np.asarray(depth_mm)
    if arr.dtype.kind not in "iuf":
        raise InvalidInputError(f"depth image must be numeric, got dtype {arr.dtype}")
    if arr.ndim != 2 or arr.shape[0] == 0 or arr.shape[1] == 0:
        raise DimensionMismatchError(f"depth image must be (H, W) with H, W >= 1, got {arr.shape}")
    out = np.ascontiguousarray(arr, dtype=np.float64)
    if not np.isfinite(out).all():
        raise NonFiniteInputError("depth image holds NaN or infinity")
    if (out < 0.0).any():
        raise InvalidInputError("depth image holds negative depths")
    return out


def _as_offset(offset: Any) -> tuple[float, float]:
    try:
        row, col = (float(v) for v in offset)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"offset must be (row_offset, col_offset), got {offset!r}") from exc
    if not (math.isfinite(row) and math.isfinite(col)):
        raise NonFiniteInputError(f"offset must be finite, got {offset!r}")
    return row, col


def _normal_params(radius: int, rel_threshold: float | None, min_neighbours: int) -> float:
    validate_params(_NORMAL_TABLE, {"radius": radius, "min_neighbours": min_neighbours})
    if rel_threshold is None:
        return math.inf
    _REL_THRESHOLD.check("rel_threshold", rel_threshold)
    return float(rel_threshold)


# --------------------------------------------------------------------------- RGB-D


def depth_to_points(
    depth_mm: NDArray[Any], offset: tuple[float, float], intrinsics: Intrinsics = KINECT
) -> FloatArray:
    """Back-project a depth crop (millimetres) to camera-frame points (metres).

    REFERENCE §5.4: for the 0-based crop pixel ``(r, c)`` with depth ``z`` (mm),
    ``X = (c + col_offset − cx)·z / (fx·1000)``, ``Y = (r + row_offset − cy)·z / (fy·1000)``,
    ``Z = z / 1000``. A missing depth (0) gives the point (0, 0, 0).

    Parameters
    ----------
    depth_mm : array_like of shape (H, W)
        Depth in millimetres (``uint16`` as stored, or float); 0 = missing.
    offset : (float, float)
        ``(row_offset, col_offset)``: where the crop's pixel (0, 0) lies in the full
        frame, 0-based. The authors' C++ reads the dataset's ``_loc.txt`` "a,b" as
        row a, column b (REFERENCE §5.4). The dataset's own point cloud of
        ``apple_1_1_1`` matches column a − 1, row b − 1 instead; the reader decides.
    intrinsics : Intrinsics
        The camera; the Kinect constants by default.

    Returns
    -------
    ndarray of shape (H, W, 3), float64
        ``(X, Y, Z)`` per pixel: X right, Y down, Z forward.

    Raises
    ------
    DimensionMismatchError
        ``depth_mm`` is not a non-empty 2-D array.
    NonFiniteInputError
        NaN or infinity in ``depth_mm`` or ``offset``.
    InvalidInputError
        Negative depths, or a malformed ``offset``.
    """
    z = _as_depth(depth_mm) / 1000.0
    row, col = _as_offset(offset)
    H, W = z.shape
    out = np.empty((H, W, 3))
    u = (np.arange(W, dtype=np.float64) + (col - intrinsics.cx)) / intrinsics.fx
    v = (np.arange(H, dtype=np.float64) + (row - intrinsics.cy)) / intrinsics.fy
    out[..., 0] = z * u[None, :]
    out[..., 1] = z * v[:, None]
    out[..., 2] = z
    return out


def depth_normals(
    depth_mm: NDArray[Any],
    offset: tuple[float, float],
    intrinsics: Intrinsics = KINECT,
    radius: int = 5,
    rel_threshold: float = 0.01,
    min_neighbours: int = 4,
) -> FloatArray:
    """Surface normals of a depth crop by local PCA (REFERENCE §5.4), towards the camera.

    For each pixel with a depth, the window of ``radius`` (11 × 11 by default,
    clipped at the borders) keeps the pixels with a depth and
    ``|Z_nb − Z_ij| < rel_threshold·‖p_ij‖`` (the pixel itself included). With at
    least ``min_neighbours`` of them (the C++'s "more than 3"), the normal is the
    unit eigenvector of the *smallest* eigenvalue of their centred 3 × 3 scatter
    matrix, signed so that ``n · p_ij ≤ 0``. Everything else gets (0, 0, 0),
    including windows whose points are collinear.

    Two deliberate differences from the authors' C++ (module docstring): the
    smallest, not the largest, eigenvector, and the opposite sign. Bo's MATLAB
    ``pcnormal`` compares with ``0.01·Z_ij`` instead of ``0.01·‖p_ij‖``.

    Parameters
    ----------
    depth_mm, offset, intrinsics
        As in :func:`depth_to_points`; use the raw, unresized depth (§5.3 step 1).
    radius : int
        Half-size of the window in pixels (≥ 1).
    rel_threshold : float
        Depth-consistency bound as a fraction of the pixel's range (> 0).
    min_neighbours : int
        Fewest consistent window pixels for a normal (≥ 3).

    Returns
    -------
    ndarray of shape (H, W, 3), float64
        Unit normals in the camera frame, or zeros.
    """
    thr = _normal_params(radius, rel_threshold, min_neighbours)
    pts = depth_to_points(depth_mm, offset, intrinsics)
    z = np.ascontiguousarray(pts[..., 2])
    out = np.zeros_like(pts)
    _grid_normals(pts, z, z > 0.0, int(radius), thr, int(min_neighbours), out)
    return out


# --------------------------------------------------------------------------- LiDAR

_RANGE_TABLE = {
    "resolution_deg": Param(float, 0.0, 360.0, low_open=True),
    "min_size": Param(int, 1),
    "border": Param(int, 0),
}


def _as_cloud(points: Any) -> FloatArray:
    arr = np.asarray(points)
    if arr.dtype.kind not in "iuf":
        raise InvalidInputError(f"point cloud must be numeric, got dtype {arr.dtype}")
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise DimensionMismatchError(f"point cloud must be (N, 3), got shape {arr.shape}")
    if arr.shape[0] == 0:
        raise DimensionMismatchError("point cloud is empty")
    out = np.ascontiguousarray(arr, dtype=np.float64)
    if not np.isfinite(out).all():
        raise NonFiniteInputError("point cloud holds NaN or infinity")
    return out


def _azimuth_centre(azimuth: FloatArray) -> float:
    # The middle of the cloud's azimuth extent, i.e. opposite the middle of the
    # largest empty gap on the circle. Columns measured from here keep every
    # object contiguous, also one that straddles atan2's ±π cut behind the
    # sensor; unlike a circular mean it stays right for objects wider than 180°.
    s = np.sort(azimuth)
    gaps = np.empty_like(s)
    gaps[:-1] = np.diff(s)
    gaps[-1] = s[0] + 2.0 * math.pi - s[-1]
    k = int(np.argmax(gaps))
    gap_middle = s[k] + 0.5 * gaps[k]
    return float(gap_middle + math.pi)


def range_image(
    points: NDArray[Any], resolution_deg: float = 0.2, min_size: int = 1, border: int = 1
) -> RangeImage:
    """Spherical range image of a point cloud in the sensor frame (REFERENCE §5.5).

    The counterpart of PCL's ``RangeImage::createFromPointCloud`` (identity sensor
    pose, noise 0, min range 0) followed by ``cropImage()``: azimuth
    ``atan2(y, x)`` gives the column, elevation ``asin(z/‖p‖)`` the row, at
    ``resolution_deg`` per pixel on both axes. Pixel edges lie on multiples of the
    resolution (as in PCL's full-sphere grid); the image is cropped to the
    occupied pixels plus ``border`` empty pixels on each side. Where several points
    fall into one pixel the closest wins (a z-buffer; the first of equal ranges).
    Points at the origin have no direction and are dropped.

    Axes: row 0 = highest elevation, column 0 = largest azimuth (leftmost as seen
    from the sensor, y being left). Azimuths are measured from the middle of the
    cloud's angular extent, so an object behind the sensor stays contiguous across
    ±180°. The saved arrays are indexed ``[row, col]`` throughout; the C++'s
    ``x + y·height`` indexing bug (REFERENCE §9.20) is not reproduced.

    Parameters
    ----------
    points : array_like of shape (N, 3)
        x forward, y left, z up, metres, sensor at the origin.
    resolution_deg : float
        Pixel size in degrees (0.2 in the paper).
    min_size : int
        Refuse clouds whose image (border included) is smaller than this on either
        side; 15 reproduces the authors' selection of KITTI objects (§5.5).
    border : int
        Empty pixels kept around the occupied box (PCL's ``border_size`` 1).

    Returns
    -------
    RangeImage

    Raises
    ------
    DimensionMismatchError
        ``points`` is not ``(N, 3)`` with N ≥ 1.
    NonFiniteInputError
        NaN or infinity in ``points``.
    InvalidInputError
        Every point is at the origin, or the image is smaller than ``min_size``.
    """
    validate_params(
        _RANGE_TABLE, {"resolution_deg": resolution_deg, "min_size": min_size, "border": border}
    )
    cloud = _as_cloud(points)
    rng = np.sqrt(np.einsum("ij,ij->i", cloud, cloud))
    keep = rng > 0.0
    if not keep.any():
        raise InvalidInputError("every point of the cloud is at the sensor origin")
    cloud, rng = cloud[keep], rng[keep]
    res = math.radians(float(resolution_deg))
    border = int(border)

    azimuth = np.arctan2(cloud[:, 1], cloud[:, 0])
    elevation = np.arcsin(np.clip(cloud[:, 2] / rng, -1.0, 1.0))
    # The reference azimuth is a whole number of pixels, so pixel edges stay on
    # multiples of the resolution whatever the cloud.
    ref = round(_azimuth_centre(azimuth) / res) * res
    rel = np.mod(azimuth - ref + math.pi, 2.0 * math.pi) - math.pi
    # Cell k covers relative azimuths (−(k+1)·res, −k·res]: k grows to the right.
    k = np.floor(-rel / res).astype(np.int64)
    j = np.floor(-elevation / res).astype(np.int64)
    k_min, j_min = int(k.min()), int(j.min())
    cols = k - k_min + border
    rows = j - j_min + border
    H = int(j.max()) - j_min + 1 + 2 * border
    W = int(k.max()) - k_min + 1 + 2 * border
    if min(H, W) < int(min_size):
        raise InvalidInputError(f"range image of {H}×{W} pixels is smaller than {min_size}")

    # z-buffer: sort by pixel, then by range (lexsort is stable, so equal ranges
    # keep input order); the first entry of each pixel wins.
    flat = rows * W + cols
    order = np.lexsort((rng, flat))
    first = np.ones(order.shape[0], dtype=bool)
    first[1:] = flat[order[1:]] != flat[order[:-1]]
    win = order[first]
    depth = np.zeros(H * W)
    grid = np.zeros((H * W, 3))
    depth[flat[win]] = rng[win]
    grid[flat[win]] = cloud[win]

    azimuth0 = ref - (k_min - border) * res
    azimuth0 = math.pi - (math.pi - azimuth0) % (2.0 * math.pi)  # into (−π, π]
    return RangeImage(
        depth=depth.reshape(H, W),
        points=grid.reshape(H, W, 3),
        azimuth0=azimuth0,
        elevation0=-(j_min - border) * res,
        resolution=res,
    )


def range_normals(
    img: RangeImage,
    radius: int = 2,
    rel_threshold: float | None = None,
    min_neighbours: int = 3,
) -> FloatArray:
    """Surface normals of a range image by local PCA, towards the sensor.

    The same compiled routine as :func:`depth_normals`, on the image's 3-D points:
    the window of ``radius`` around each occupied pixel keeps the occupied pixels
    (and, if ``rel_threshold`` is given, only those with
    ``|range_nb − range_ij| < rel_threshold·range_ij``); with at least
    ``min_neighbours`` of them the normal is the smallest-eigenvalue eigenvector of
    their scatter, signed so that ``n · p ≤ 0``; otherwise (0, 0, 0).

    The defaults follow PCL's ``RangeImage::getNormal`` (no depth rule, at least 3
    points, oriented towards the sensor) except the window: the authors called it
    with radius 5 (REFERENCE §5.5), i.e. 11 × 11 pixels of 0.2°. On KITTI drive
    0001 (exemplar, paper defaults, dictionaries learned from the crops) radius 5
    gave 0.921 accuracy with 19.9 % queries at 0.2° against radius 2's 0.907 with
    17.8 %, but 0.867 against 0.967 at 0.1°, so the smaller window stays. Unlike
    the C++, a pixel without a normal is zero, never uninitialised (§9.20).

    Returns
    -------
    ndarray of shape (H, W, 3), float64
        Unit normals in the sensor frame, or zeros.
    """
    thr = _normal_params(radius, rel_threshold, min_neighbours)
    depth = np.ascontiguousarray(img.depth, dtype=np.float64)
    pts = np.ascontiguousarray(img.points, dtype=np.float64)
    if pts.shape != (*depth.shape, 3):
        raise DimensionMismatchError(
            f"range image points {pts.shape} do not match its depth {depth.shape}"
        )
    out = np.zeros_like(pts)
    _grid_normals(pts, depth, depth > 0.0, int(radius), thr, int(min_neighbours), out)
    return out


def warm_up() -> None:
    """Compile (or load from numba's cache) the normal estimator and the 3 × 3 eigensolver."""
    depth = np.full((4, 4), 1000.0)
    depth_normals(depth, (0.0, 0.0))
    _smallest_eigvec(np.eye(3))

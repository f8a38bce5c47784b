"""The KITTI object benchmark: ``label_2`` boxes, calibration, points in a camera box."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..exceptions import MalformedFileError
from ._base import BoolArray, Float64Array, PathLike, _points_xyz, _read_text, _readonly

__all__ = ["Calib", "ObjectLabel", "points_in_camera_box", "read_calib", "read_label_2"]


@dataclass(frozen=True)
class ObjectLabel:
    """One line of a KITTI object-benchmark ``label_2`` file.

    Attributes
    ----------
    type
        Class name; ``DontCare`` regions are kept (their 3D fields are −1 / −1000).
    truncated
        0 (fully visible) … 1 (fully truncated).
    occluded
        0 visible, 1 partly, 2 largely occluded, 3 unknown.
    alpha
        Observation angle (radians).
    bbox
        2D box left, top, right, bottom (pixels, image 2).
    h, w, l
        3D box height, width, length (metres).
    x, y, z
        Bottom-face centre of the box in rectified camera coordinates (metres).
    ry
        Yaw about the camera's y axis (radians).
    """

    type: str
    truncated: float
    occluded: int
    alpha: float
    bbox: tuple[float, float, float, float]
    h: float
    w: float
    l: float  # noqa: E741  # the devkit's name for the box length
    x: float
    y: float
    z: float
    ry: float


def read_label_2(path: PathLike) -> list[ObjectLabel]:
    """Read a KITTI object ``label_2`` file (15 fields per line).

    Every line is returned, ``DontCare`` included; filter with
    ``[o for o in labels if o.type != "DontCare"]``. The list index is the
    line number (blank lines skipped).
    """
    p = Path(path)
    out = []
    for n, raw in enumerate(_read_text(p).splitlines(), start=1):
        fields = raw.split()
        if not fields:
            continue
        if len(fields) != 15:
            raise MalformedFileError(f"{p}: line {n} has {len(fields)} fields, label_2 has 15")
        try:
            v = [float(f) for f in fields[1:]]
        except ValueError as exc:
            raise MalformedFileError(f"{p}: line {n}: {exc}") from exc
        if not all(math.isfinite(x) for x in v) or not v[1].is_integer():
            raise MalformedFileError(f"{p}: line {n}: a non-finite value or a fractional occluded")
        out.append(
            ObjectLabel(
                type=fields[0],
                truncated=v[0],
                occluded=int(v[1]),
                alpha=v[2],
                bbox=(v[3], v[4], v[5], v[6]),
                h=v[7],
                w=v[8],
                l=v[9],
                x=v[10],
                y=v[11],
                z=v[12],
                ry=v[13],
            )
        )
    return out


@dataclass(frozen=True, eq=False)
class Calib:
    """The calibration of one KITTI object-benchmark frame (read-only arrays).

    Attributes
    ----------
    P2
        (3, 4) projection of rectified camera coordinates into image 2.
    R0_rect
        (3, 3) rectifying rotation of the reference camera.
    Tr_velo_to_cam
        (3, 4) rigid transform from Velodyne to (unrectified) camera 0 coordinates.
    """

    P2: Float64Array
    R0_rect: Float64Array
    Tr_velo_to_cam: Float64Array

    def velo_to_rect(self, points: Any) -> Float64Array:
        """Velodyne points (N, ≥3) in rectified camera coordinates, (N, 3) float64.

        ``X_rect = R0_rect · (Tr_velo_to_cam · [x, y, z, 1]ᵀ)``.
        """
        xyz = _points_xyz(points)
        cam = xyz @ self.Tr_velo_to_cam[:, :3].T + self.Tr_velo_to_cam[:, 3]
        rect: Float64Array = cam @ self.R0_rect.T
        return rect


# Aliases used by the KITTI tracking benchmark's calib files.
_CALIB_KEYS = {
    "P2": (("P2",), (3, 4)),
    "R0_rect": (("R0_rect", "R_rect"), (3, 3)),
    "Tr_velo_to_cam": (("Tr_velo_to_cam", "Tr_velo_cam"), (3, 4)),
}


def read_calib(path: PathLike) -> Calib:
    """Read a KITTI object-benchmark calibration file (``P0: …``, ``R0_rect: …``, …).

    Only P2, R0_rect and Tr_velo_to_cam are kept; other lines are ignored.
    """
    p = Path(path)
    entries: dict[str, str] = {}
    for raw in _read_text(p).splitlines():
        key, sep, rest = raw.partition(":")
        if sep:
            entries[key.strip()] = rest
    matrices = {}
    for name, (aliases, shape) in _CALIB_KEYS.items():
        found = next((a for a in aliases if a in entries), None)
        if found is None:
            raise MalformedFileError(f"{p}: calibration has no {name} line")
        try:
            values = np.array(entries[found].split(), dtype=np.float64)
        except ValueError as exc:
            raise MalformedFileError(f"{p}: {found}: {exc}") from exc
        if values.size != shape[0] * shape[1] or not np.isfinite(values).all():
            raise MalformedFileError(
                f"{p}: {found} has {values.size} numbers, needs {shape[0] * shape[1]} finite ones"
            )
        matrices[name] = _readonly(values.reshape(shape))
    return Calib(**matrices)


def points_in_camera_box(points_velo: Any, label: ObjectLabel, calib: Calib) -> BoolArray:
    """Which Velodyne points lie in a ``label_2`` box (the standard KITTI box test).

    Points go to rectified camera coordinates (:meth:`Calib.velo_to_rect`), then
    into the box frame ``p′ = R_y(ry)ᵀ (p − (x, y, z))`` with
    ``R_y(ry) = [[cos, 0, sin], [0, 1, 0], [−sin, 0, cos]]``, and are kept when
    ``|x′| ≤ l/2, |z′| ≤ w/2, −h ≤ y′ ≤ 0`` (camera y points down, so the box
    rises from its bottom face at y). A ``DontCare`` label (negative sizes) holds
    no point.

    Returns
    -------
    ndarray of bool, shape (N,)
    """
    rect = calib.velo_to_rect(points_velo)
    dx, dy, dz = rect[:, 0] - label.x, rect[:, 1] - label.y, rect[:, 2] - label.z
    c, s = math.cos(label.ry), math.sin(label.ry)
    xb = c * dx - s * dz
    zb = s * dx + c * dz
    inside: BoolArray = (
        (np.abs(xb) <= label.l / 2) & (np.abs(zb) <= label.w / 2) & (dy >= -label.h) & (dy <= 0.0)
    )
    return inside

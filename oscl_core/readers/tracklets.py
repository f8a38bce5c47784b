"""KITTI raw tracklets: ``tracklet_labels.xml``, and the points of a scan inside a box."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..exceptions import MalformedFileError
from ._base import (
    BoolArray,
    Float32Array,
    Float64Array,
    IntArray,
    PathLike,
    _missing,
    _points_xyz,
    _readonly,
)

__all__ = ["Tracklet", "crop_frame", "points_in_tracklet_box", "read_tracklets"]


@dataclass(frozen=True, eq=False)
class Tracklet:
    """One object of a KITTI raw drive, with a pose in each frame it is visible in.

    Attributes
    ----------
    object_type
        ``Car``, ``Van``, ``Truck``, ``Pedestrian``, ``Person (sitting)``,
        ``Cyclist``, ``Tram`` or ``Misc``.
    h, w, l
        Box height, width and length in metres.
    first_frame
        Frame index of the first pose.
    poses
        Read-only float64 array of shape (n, 6): tx, ty, tz (bottom-face centre,
        Velodyne frame, metres) and rx, ry, rz (radians; rx = ry = 0 in KITTI).
    states, occlusions, truncations
        Read-only int64 arrays of length n (the devkit's per-pose flags).
    """

    object_type: str
    h: float
    w: float
    l: float  # noqa: E741  # the devkit's name for the box length
    first_frame: int
    poses: Float64Array
    states: IntArray
    occlusions: IntArray
    truncations: IntArray

    @property
    def frames(self) -> range:
        """The frames this tracklet has a pose in."""
        return range(self.first_frame, self.first_frame + self.poses.shape[0])

    def pose_at(self, frame: int) -> Float64Array | None:
        """The (6,) pose tx, ty, tz, rx, ry, rz in ``frame``, or None when not visible."""
        if frame not in self.frames:
            return None
        row: Float64Array = self.poses[frame - self.first_frame]
        return row


def _child(path: Path, node: ET.Element, tag: str, where: str) -> ET.Element:
    found = node.find(tag)
    if found is None:
        raise MalformedFileError(f"{path}: {where} has no <{tag}>")
    return found


def _number(path: Path, node: ET.Element, tag: str, where: str) -> float:
    text = _child(path, node, tag, where).text
    try:
        value = float(text if text is not None else "")
    except ValueError as exc:
        raise MalformedFileError(f"{path}: {where} <{tag}> is not a number: {text!r}") from exc
    if not math.isfinite(value):
        raise MalformedFileError(f"{path}: {where} <{tag}> is not finite: {text!r}")
    return value


def _integer(path: Path, node: ET.Element, tag: str, where: str) -> int:
    value = _number(path, node, tag, where)
    if not value.is_integer():
        raise MalformedFileError(f"{path}: {where} <{tag}> is not an integer: {value!r}")
    return int(value)


def _items(path: Path, node: ET.Element, where: str) -> list[ET.Element]:
    # Boost serialisation writes a <count> before the <item>s of every container.
    count = _integer(path, node, "count", where)
    items = node.findall("item")
    if len(items) != count:
        raise MalformedFileError(f"{path}: {where} says <count>{count}, holds {len(items)} items")
    return items


_POSE_TAGS = ("tx", "ty", "tz", "rx", "ry", "rz")
_FLAG_TAGS = ("state", "occlusion", "truncation")


def read_tracklets(path: PathLike) -> list[Tracklet]:
    """Parse a KITTI raw ``tracklet_labels.xml`` (the devkit's boost-serialisation XML).

    Returns
    -------
    list of Tracklet
        In file order; a tracklet's index in this list is its ``tracklet_id``.
    """
    p = Path(path)
    if not p.is_file():
        raise _missing(p)
    try:
        # ElementTree resolves no external entity, and expat >= 2.4 bounds entity expansion.
        root = ET.parse(p).getroot()
    except ET.ParseError as exc:
        raise MalformedFileError(f"{p}: not well-formed XML ({exc})") from exc
    except OSError as exc:
        raise MalformedFileError(f"{p}: cannot be read ({exc})") from exc
    container = root if root.tag == "tracklets" else root.find("tracklets")
    if container is None:
        raise MalformedFileError(f"{p}: no <tracklets> element (not a KITTI tracklet file)")
    out = []
    for i, item in enumerate(_items(p, container, "<tracklets>")):
        where = f"tracklet {i}"
        type_node = _child(p, item, "objectType", where)
        object_type = (type_node.text or "").strip()
        if not object_type:
            raise MalformedFileError(f"{p}: {where} has an empty <objectType>")
        poses_node = _child(p, item, "poses", where)
        rows, flags = [], []
        for j, pose in enumerate(_items(p, poses_node, f"{where} <poses>")):
            pw = f"{where} pose {j}"
            rows.append([_number(p, pose, tag, pw) for tag in _POSE_TAGS])
            flags.append([_integer(p, pose, tag, pw) for tag in _FLAG_TAGS])
        poses = np.array(rows, dtype=np.float64).reshape(-1, 6)
        flag_arr = np.array(flags, dtype=np.int64).reshape(-1, 3)
        out.append(
            Tracklet(
                object_type=object_type,
                h=_number(p, item, "h", where),
                w=_number(p, item, "w", where),
                l=_number(p, item, "l", where),
                first_frame=_integer(p, item, "first_frame", where),
                poses=_readonly(poses),
                states=_readonly(flag_arr[:, 0].copy()),
                occlusions=_readonly(flag_arr[:, 1].copy()),
                truncations=_readonly(flag_arr[:, 2].copy()),
            )
        )
    return out


def points_in_tracklet_box(
    points: Any,
    tx: float,
    ty: float,
    tz: float,
    rz: float,
    h: float,
    w: float,
    l: float,  # noqa: E741  # the devkit's name for the box length
) -> BoolArray:
    """Which Velodyne points lie in a tracklet box (bottom-centred, yaw ``rz``).

    Parameters
    ----------
    points
        Array of shape (N, 3) or (N, 4); only x, y, z are used.
    tx, ty, tz, rz
        The box pose: bottom-face centre (metres) and yaw (radians) in the
        Velodyne frame. rx and ry, always 0 in KITTI, are not taken.
    h, w, l
        Box height, width and length (metres).

    Returns
    -------
    ndarray of bool, shape (N,)
        True where ``|x′| ≤ l/2, |y′| ≤ w/2, 0 ≤ z′ ≤ h`` with
        ``(x′, y′) = R(−rz)·(x − tx, y − ty)`` and ``z′ = z − tz``.
    """
    return _tracklet_mask(_points_xyz(points), tx, ty, tz, rz, h, w, l)


def _tracklet_mask(
    xyz: Float64Array,
    tx: float,
    ty: float,
    tz: float,
    rz: float,
    h: float,
    w: float,
    l: float,  # noqa: E741
) -> BoolArray:
    dx, dy, dz = xyz[:, 0] - tx, xyz[:, 1] - ty, xyz[:, 2] - tz
    c, s = math.cos(rz), math.sin(rz)
    # R(−rz) = [[c, s], [−s, c]]: the point seen from a box whose length lies along x′.
    xb = c * dx + s * dy
    yb = -s * dx + c * dy
    inside: BoolArray = (np.abs(xb) <= l / 2) & (np.abs(yb) <= w / 2) & (dz >= 0.0) & (dz <= h)
    return inside


def crop_frame(
    points: Any, tracklets: Sequence[Tracklet], frame: int
) -> list[tuple[int, Float32Array]]:
    """Cut every tracklet visible in ``frame`` out of that frame's scan.

    Returns
    -------
    list of (int, ndarray of float32, shape (M, k))
        ``(tracklet_index, rows of points inside its box)`` for each tracklet
        with a pose in ``frame``, in tracklet order; a box with no point gives an
        empty (0, k) array, so the list has one entry per visible tracklet.

    Notes
    -----
    Only the yaw rz of a pose is used (see :func:`points_in_tracklet_box`); KITTI
    tracklets have rx = ry = 0.
    """
    arr = np.asarray(points)
    xyz = _points_xyz(arr)
    out = []
    for i, t in enumerate(tracklets):
        pose = t.pose_at(frame)
        if pose is None:
            continue
        mask = _tracklet_mask(xyz, pose[0], pose[1], pose[2], pose[5], t.h, t.w, t.l)
        out.append((i, np.ascontiguousarray(arr[mask], dtype=np.float32)))
    return out

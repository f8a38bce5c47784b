"""Readers of the raw data formats: KITTI scans, boxes and labels, Washington RGB-D crops.

Every reader takes a path (``str`` or :class:`pathlib.Path`) and raises
:class:`~oscl_core.exceptions.MalformedFileError` naming the file and the problem
when the file is missing, truncated or malformed; nothing is repaired silently.

KITTI Velodyne
    :func:`read_velodyne_bin` (``.bin``, float32 x, y, z, intensity),
    :func:`read_pcd` (ASCII PCD v0.7), :func:`read_xyz_table` (a header-less table).
KITTI raw tracklets
    :func:`read_tracklets` parses ``tracklet_labels.xml`` into :class:`Tracklet`
    records; :func:`points_in_tracklet_box` and :func:`crop_frame` cut the objects
    out of a scan; :func:`iter_kitti_crops` streams crops already cut and saved.
KITTI object benchmark
    :func:`read_label_2` (:class:`ObjectLabel`), :func:`read_calib` (:class:`Calib`)
    and :func:`points_in_camera_box`.
Washington RGB-D Object dataset
    :func:`read_rgbd_crop` (a ``*_crop.png`` and its siblings),
    :func:`read_rgbd_arrays` (the same from in-memory PNG bytes, for uploads) and
    :func:`iter_rgbd_dataset` (a ``<class>/<instance>/*_crop.png`` tree).

Two box conventions are in use. A tracklet box lives in Velodyne coordinates
(x forward, y left, z up); its pose (tx, ty, tz) is the centre of the box's
*bottom* face and rz its yaw, so a point is inside when, translated by −t and
rotated by −rz, it satisfies ``|x| ≤ l/2, |y| ≤ w/2, 0 ≤ z ≤ h``. A ``label_2``
box lives in rectified camera coordinates (x right, y down, z forward); (x, y, z)
is again the bottom-face centre and ry the yaw about the camera's y axis, so the
box spans ``y − h ≤ Y ≤ y`` and a point is inside when, in the box frame,
``|x′| ≤ l/2, |z′| ≤ w/2, −h ≤ y′ ≤ 0``. Both tests are inclusive.

Example
-------
A box 4 m long, 2 m wide and 1.5 m high, yawed by 90°: its length now runs along y.

>>> import numpy as np
>>> pts = np.array([[10.0, 1.5, 0.5], [11.5, 0.0, 0.5], [10.0, 0.0, 1.6]], dtype=np.float32)
>>> points_in_tracklet_box(pts, tx=10.0, ty=0.0, tz=0.0, rz=np.pi / 2, h=1.5, w=2.0, l=4.0)
array([ True, False, False])
"""

from __future__ import annotations

import csv
import io
import math
import struct
import xml.etree.ElementTree as ET
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from PIL import Image

from ._validation import Param, validate_params
from .exceptions import DimensionMismatchError, InvalidInputError, MalformedFileError

__all__ = [
    "Calib",
    "LidarCrop",
    "ObjectLabel",
    "RgbdCrop",
    "Tracklet",
    "crop_frame",
    "iter_kitti_crops",
    "iter_rgbd_dataset",
    "points_in_camera_box",
    "points_in_tracklet_box",
    "read_calib",
    "read_kitti_crop_index",
    "read_label_2",
    "read_pcd",
    "read_rgbd_arrays",
    "read_rgbd_crop",
    "read_tracklets",
    "read_velodyne_bin",
    "read_xyz_table",
]

PathLike = str | Path
Float32Array = NDArray[np.float32]
Float64Array = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]

# x, y, z, intensity as little-endian float32: the layout of every KITTI .bin.
_VELO_DTYPE = np.dtype("<f4")
_VELO_ROW_BYTES = 4 * _VELO_DTYPE.itemsize

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# Signature (8) + IHDR length and type (8) + width, height, bit depth, colour type (10).
_PNG_HEADER_BYTES = 26
_PNG_GRAY = 0

_DEFAULT_MAX_PIXELS = 4_000_000
_DECODE_ERRORS = (OSError, SyntaxError, ValueError, EOFError, struct.error)


# --------------------------------------------------------------------------- helpers


def _missing(path: Path) -> MalformedFileError:
    return MalformedFileError(f"{path}: no such file")


def _read_bytes(path: Path) -> bytes:
    if not path.is_file():
        raise _missing(path)
    try:
        return path.read_bytes()
    except OSError as exc:
        raise MalformedFileError(f"{path}: cannot be read ({exc})") from exc


def _read_text(path: Path) -> str:
    data = _read_bytes(path)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise MalformedFileError(f"{path}: not a text file ({exc})") from exc


def _check_finite(path: Path, arr: NDArray[Any]) -> None:
    if not np.isfinite(arr).all():
        bad = int(np.flatnonzero(~np.isfinite(arr).all(axis=1))[0])
        raise MalformedFileError(f"{path}: row {bad} holds NaN or infinity")


def _points_xyz(points: Any) -> Float64Array:
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise DimensionMismatchError(f"points must be (N, 3) or (N, 4), got shape {arr.shape}")
    if arr.dtype.kind not in "biuf":
        raise InvalidInputError(f"points must be numeric, got dtype {arr.dtype}")
    return arr[:, :3].astype(np.float64, copy=False)


def _readonly(arr: NDArray[Any]) -> NDArray[Any]:
    arr.setflags(write=False)
    return arr


# --------------------------------------------------------------------------- scans


def read_velodyne_bin(path: PathLike) -> Float32Array:
    """Read a KITTI Velodyne scan.

    Parameters
    ----------
    path
        A ``.bin`` file: consecutive little-endian float32 quadruples x, y, z
        (metres, Velodyne frame) and reflectance.

    Returns
    -------
    ndarray of float32, shape (N, 4)
        One row per point; an empty file gives shape (0, 4).
    """
    p = Path(path)
    data = _read_bytes(p)
    if len(data) % _VELO_ROW_BYTES:
        raise MalformedFileError(
            f"{p}: size {len(data)} bytes is not a multiple of {_VELO_ROW_BYTES} "
            "(float32 x, y, z, intensity)"
        )
    pts = np.frombuffer(data, dtype=_VELO_DTYPE).reshape(-1, 4).astype(np.float32)
    _check_finite(p, pts)
    return pts


def _pcd_header(path: Path, lines: list[str]) -> tuple[dict[str, list[str]], int]:
    header: dict[str, list[str]] = {}
    for i, raw in enumerate(lines):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        header[key.upper()] = values
        if key.upper() == "DATA":
            return header, i + 1
    raise MalformedFileError(f"{path}: PCD header has no DATA line (not a PCD file, or truncated)")


def read_pcd(path: PathLike) -> Float32Array:
    """Read an ASCII PCD v0.7 point cloud.

    Parameters
    ----------
    path
        A ``.pcd`` file with a header (``FIELDS``, ``SIZE``, ``TYPE``, ``COUNT``,
        ``WIDTH``, ``HEIGHT``, ``POINTS``, ``DATA ascii``) and one point per line.

    Returns
    -------
    ndarray of float32, shape (N, 4) or (N, 3)
        Columns x, y, z and, when the file has an ``intensity`` field, intensity.
        Other fields (rgb, normals, …) are dropped.

    Raises
    ------
    MalformedFileError
        Without fields x, y, z; with ``DATA binary`` or ``binary_compressed``
        (only ascii is supported); when the body holds fewer or more points than
        ``POINTS`` says, a row of the wrong width, or NaN/infinity.
    """
    p = Path(path)
    lines = _read_text(p).splitlines()
    header, body_start = _pcd_header(p, lines)
    data_kind = " ".join(header["DATA"]).lower()
    if data_kind != "ascii":
        raise MalformedFileError(f"{p}: PCD DATA {data_kind!r} is not supported, only DATA ascii")
    fields = header.get("FIELDS")
    if not fields:
        raise MalformedFileError(f"{p}: PCD header has no FIELDS line")
    counts_raw = header.get("COUNT", ["1"] * len(fields))
    for key in ("SIZE", "TYPE"):
        if key in header and len(header[key]) != len(fields):
            raise MalformedFileError(
                f"{p}: PCD {key} has {len(header[key])} entries for {len(fields)} FIELDS"
            )
    try:
        counts = [int(c) for c in counts_raw]
        if "POINTS" in header:
            n_points = int(header["POINTS"][0])
        else:
            n_points = int(header["WIDTH"][0]) * int(header["HEIGHT"][0])
    except (KeyError, IndexError, ValueError) as exc:
        raise MalformedFileError(f"{p}: PCD header has a bad COUNT/POINTS/WIDTH/HEIGHT") from exc
    if len(counts) != len(fields) or min(counts) < 1 or n_points < 0:
        raise MalformedFileError(f"{p}: PCD COUNT {counts_raw} does not fit FIELDS {fields}")
    # A field with COUNT k occupies k consecutive columns of a row.
    offsets = np.concatenate([[0], np.cumsum(counts)[:-1]]).tolist()
    column = dict(zip(fields, offsets, strict=True))
    missing = [f for f in ("x", "y", "z") if f not in column]
    if missing:
        raise MalformedFileError(f"{p}: PCD FIELDS {fields} lack {', '.join(missing)}")
    wanted = [column["x"], column["y"], column["z"]]
    if "intensity" in column:
        wanted.append(column["intensity"])
    width = sum(counts)
    body = [ln for ln in lines[body_start:] if ln.strip()]
    if len(body) != n_points:
        raise MalformedFileError(
            f"{p}: PCD header says POINTS {n_points}, the body holds {len(body)} rows"
        )
    if n_points == 0:
        return np.zeros((0, len(wanted)), dtype=np.float32)
    try:
        table = np.loadtxt(body, dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise MalformedFileError(f"{p}: PCD body is not a numeric table ({exc})") from exc
    if table.shape[1] != width:
        raise MalformedFileError(
            f"{p}: PCD rows have {table.shape[1]} numbers, FIELDS/COUNT say {width}"
        )
    # Parsed as float64 and rounded once to float32: the derived .bin crops of
    # drive 0001 hold exactly these values (tests/core/test_readers.py).
    pts = np.ascontiguousarray(table[:, wanted], dtype=np.float32)
    _check_finite(p, pts)
    return pts


def read_xyz_table(path: PathLike, columns: int = 3) -> Float32Array:
    """Read a header-less whitespace table of points and keep its first ``columns`` columns.

    For point clouds stored without a PCD header, such as the Washington RGB-D
    Object dataset's ``*.pcd`` files (columns x y z rgb imX imY).

    Returns
    -------
    ndarray of float32, shape (N, columns)
    """
    validate_params({"columns": Param(int, 1)}, {"columns": columns})
    p = Path(path)
    rows = [ln for ln in _read_text(p).splitlines() if ln.strip()]
    if not rows:
        raise MalformedFileError(f"{p}: the table holds no rows")
    try:
        table = np.loadtxt(rows, dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise MalformedFileError(f"{p}: not a numeric table ({exc})") from exc
    if table.shape[1] < columns:
        raise MalformedFileError(
            f"{p}: the table has {table.shape[1]} columns, {columns} were asked for"
        )
    pts = np.ascontiguousarray(table[:, :columns], dtype=np.float32)
    _check_finite(p, pts)
    return pts


# --------------------------------------------------------------------------- tracklets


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


# --------------------------------------------------------------------------- derived crops


@dataclass(frozen=True, eq=False)
class LidarCrop:
    """The points of one tracklet in one frame.

    Attributes
    ----------
    points
        float32 array of shape (N, 4): x, y, z, intensity in absolute Velodyne
        coordinates (not centred on the box).
    label
        The tracklet's object type.
    frame, track_id
        Frame index and tracklet index within the drive.
    source
        The ``.bin`` file the points came from.
    """

    points: Float32Array
    label: str
    frame: int
    track_id: int
    source: str


_INDEX_INT = ("frame", "tracklet_id", "state", "occlusion", "truncation", "n_points")
_INDEX_FLOAT = ("h", "w", "l", "tx", "ty", "tz", "rz")
_INDEX_STR = ("cls", "file")


def _find_crop_index(folder: Path) -> Path:
    for candidate in (folder / "index.csv", folder / "derived_object_crops" / "index.csv"):
        if candidate.is_file():
            return candidate
    raise MalformedFileError(
        f"{folder}: neither index.csv nor derived_object_crops/index.csv (not a crop folder)"
    )


def read_kitti_crop_index(folder: PathLike) -> list[dict[str, Any]]:
    """Read the ``index.csv`` of a folder of derived KITTI crops.

    Parameters
    ----------
    folder
        The drive folder or its ``derived_object_crops/`` subfolder.

    Returns
    -------
    list of dict
        One dict per crop with the index columns converted (``frame``,
        ``tracklet_id``, ``state``, ``occlusion``, ``truncation``, ``n_points``
        as int; ``h``, ``w``, ``l``, ``tx``, ``ty``, ``tz``, ``rz`` as float;
        ``cls``, ``file`` as str) and ``path``, the crop's :class:`~pathlib.Path`
        (``file`` is relative to the index folder's parent).
    """
    index = _find_crop_index(Path(folder))
    root = index.parent.parent
    reader = csv.DictReader(io.StringIO(_read_text(index)))
    header = reader.fieldnames or []
    missing = [c for c in (*_INDEX_INT, *_INDEX_FLOAT, *_INDEX_STR) if c not in header]
    if missing:
        raise MalformedFileError(f"{index}: columns {', '.join(missing)} are missing")
    rows = []
    for line, raw in enumerate(reader, start=2):
        try:
            row: dict[str, Any] = {c: int(raw[c]) for c in _INDEX_INT}
            row.update({c: float(raw[c]) for c in _INDEX_FLOAT})
        except (TypeError, ValueError) as exc:
            raise MalformedFileError(f"{index}: line {line}: {exc}") from exc
        row.update({c: raw[c] for c in _INDEX_STR})
        if row["n_points"] < 0 or not row["file"]:
            raise MalformedFileError(f"{index}: line {line}: bad n_points or empty file")
        row["path"] = root / row["file"]
        rows.append(row)
    return rows


def _kitti_crops(rows: list[dict[str, Any]]) -> Iterator[LidarCrop]:
    for row in rows:
        path: Path = row["path"]
        pts = read_velodyne_bin(path)
        if pts.shape[0] != row["n_points"]:
            raise MalformedFileError(
                f"{path}: holds {pts.shape[0]} points, index.csv says {row['n_points']}"
            )
        yield LidarCrop(pts, row["cls"], row["frame"], row["tracklet_id"], str(path))


def iter_kitti_crops(folder: PathLike) -> Iterator[LidarCrop]:
    """Stream the derived KITTI crops listed in ``index.csv``, one ``.bin`` at a time.

    The index is read (and checked) now; each crop file is read when the
    iterator reaches it, so memory holds one crop at a time. A crop whose
    point count differs from the index raises :class:`MalformedFileError` then.
    """
    return _kitti_crops(read_kitti_crop_index(folder))


# --------------------------------------------------------------------------- KITTI object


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


# --------------------------------------------------------------------------- RGB-D


@dataclass(frozen=True, eq=False)
class RgbdCrop:
    """One object crop of the Washington RGB-D Object dataset.

    Attributes
    ----------
    rgb
        uint8 array of shape (H, W, 3).
    depth
        uint16 array of shape (H, W), millimetres; 0 where the sensor saw nothing.
    mask
        bool array of shape (H, W) (the object's pixels), or None without a mask.
    loc
        ``(row_offset, col_offset)`` of the crop's top-left pixel in the 640 × 480
        frame (0-based), or None. ``*_loc.txt`` holds "a,b" with **a the column (x)
        and b the row (y)**, 1-based (MATLAB): the dataset's own point cloud of
        apple_1_1_1 (``imX``, ``imY`` columns) back-projects exactly with offsets
        (b − 1, a − 1), and the other reading puts none of its points inside the
        crop. The authors' C++ read it the other way round (REFERENCE.md §5.4).
    label
        Class name (the category folder), or "".
    source
        The ``*_crop.png`` path, or ``"<bytes>"``.
    """

    rgb: NDArray[np.uint8]
    depth: NDArray[np.uint16]
    mask: BoolArray | None
    loc: tuple[int, int] | None
    label: str
    source: str


def _png_size(name: str, data: bytes, max_pixels: int) -> tuple[int, int, int, int]:
    """Width, height, bit depth and colour type from the IHDR chunk, before any decoding."""
    if len(data) < _PNG_HEADER_BYTES or not data.startswith(_PNG_SIGNATURE):
        raise MalformedFileError(f"{name}: not a PNG image")
    if data[12:16] != b"IHDR":
        raise MalformedFileError(f"{name}: PNG has no IHDR chunk first")
    width, height = struct.unpack(">II", data[16:24])
    bit_depth, colour_type = data[24], data[25]
    if width == 0 or height == 0:
        raise MalformedFileError(f"{name}: PNG of size {width} × {height}")
    # Checked on the header alone, so a small file claiming a huge canvas is
    # refused before Pillow allocates or inflates anything.
    if width * height > max_pixels:
        raise MalformedFileError(
            f"{name}: image of {width} × {height} = {width * height} pixels exceeds "
            f"max_pixels = {max_pixels}"
        )
    return width, height, bit_depth, colour_type


def _decode_png(name: str, data: bytes) -> Image.Image:
    try:
        im = Image.open(io.BytesIO(data), formats=["PNG"])
        im.load()
    except _DECODE_ERRORS as exc:
        raise MalformedFileError(f"{name}: undecodable PNG ({exc})") from exc
    return im


_RGB_MODES = {"RGB", "RGBA", "P", "PA", "L", "LA"}


def _decode_rgb(name: str, data: bytes, max_pixels: int) -> NDArray[np.uint8]:
    _, _, bit_depth, _ = _png_size(name, data, max_pixels)
    im = _decode_png(name, data)
    if im.mode not in _RGB_MODES or bit_depth == 16:
        raise MalformedFileError(
            f"{name}: colour image must be 8-bit RGB, RGBA, palette or grey, got mode "
            f"{im.mode} with {bit_depth}-bit samples"
        )
    return np.array(im.convert("RGB"), dtype=np.uint8)


def _decode_depth(name: str, data: bytes, max_pixels: int) -> NDArray[np.uint16]:
    _, _, bit_depth, colour_type = _png_size(name, data, max_pixels)
    # The header, not Pillow's mode name (I;16, I;16B or I by version), decides.
    if bit_depth != 16 or colour_type != _PNG_GRAY:
        raise MalformedFileError(
            f"{name}: depth image must be a 16-bit greyscale PNG (millimetres), got "
            f"{bit_depth}-bit samples of PNG colour type {colour_type}"
        )
    im = _decode_png(name, data)
    return np.array(im, dtype=np.uint16)


def _decode_mask(name: str, data: bytes, max_pixels: int) -> BoolArray:
    _png_size(name, data, max_pixels)
    im = _decode_png(name, data)
    if im.mode not in ("1", "L", "I", "I;16", "I;16B", "I;16L"):
        im = im.convert("L")
    mask: BoolArray = np.asarray(im) != 0
    return mask


def _assemble(
    names: tuple[str, str, str],
    rgb_data: bytes,
    depth_data: bytes,
    mask_data: bytes | None,
    max_pixels: int,
    loc: tuple[int, int] | None,
    label: str,
    source: str,
) -> RgbdCrop:
    validate_params({"max_pixels": Param(int, 1)}, {"max_pixels": max_pixels})
    rgb = _decode_rgb(names[0], rgb_data, max_pixels)
    depth = _decode_depth(names[1], depth_data, max_pixels)
    if rgb.shape[:2] != depth.shape:
        raise MalformedFileError(
            f"{names[0]} is {rgb.shape[1]} × {rgb.shape[0]} (W × H) but "
            f"{names[1]} is {depth.shape[1]} × {depth.shape[0]}"
        )
    mask = None
    if mask_data is not None:
        mask = _decode_mask(names[2], mask_data, max_pixels)
        if mask.shape != depth.shape:
            raise MalformedFileError(
                f"{names[2]} is {mask.shape[1]} × {mask.shape[0]} (W × H) but "
                f"{names[1]} is {depth.shape[1]} × {depth.shape[0]}"
            )
    return RgbdCrop(rgb, depth, mask, loc, label, source)


def _as_bytes(what: str, data: Any) -> bytes:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise InvalidInputError(f"{what} must be bytes, got {type(data).__name__}")
    return bytes(data)


def read_rgbd_arrays(
    rgb_png_bytes: bytes,
    depth_png_bytes: bytes,
    mask_png_bytes: bytes | None = None,
    *,
    max_pixels: int = _DEFAULT_MAX_PIXELS,
    loc: tuple[int, int] | None = None,
    label: str = "",
) -> RgbdCrop:
    """Decode an RGB-D crop from in-memory PNG files (e.g. base64-decoded uploads).

    Parameters
    ----------
    rgb_png_bytes
        An 8-bit PNG (RGB; RGBA, palette and grey are converted to RGB).
    depth_png_bytes
        A 16-bit greyscale PNG in millimetres.
    mask_png_bytes
        Optional PNG; its non-zero pixels are the object.
    max_pixels
        Largest accepted width × height of each image, checked on the PNG header
        before any pixel data is inflated.
    loc, label
        Stored as given.

    Returns
    -------
    RgbdCrop
        With ``source == "<bytes>"``.

    Raises
    ------
    MalformedFileError
        For data that is not a decodable PNG, an image above ``max_pixels``, a
        depth image that is not 16-bit greyscale, or images of different sizes.
    """
    return _assemble(
        ("rgb image (bytes)", "depth image (bytes)", "mask image (bytes)"),
        _as_bytes("rgb_png_bytes", rgb_png_bytes),
        _as_bytes("depth_png_bytes", depth_png_bytes),
        None if mask_png_bytes is None else _as_bytes("mask_png_bytes", mask_png_bytes),
        max_pixels,
        loc,
        label,
        "<bytes>",
    )


_CROP_SUFFIX = "_crop.png"


def _read_loc(path: Path) -> tuple[int, int]:
    text = _read_text(path).strip()
    parts = [s.strip() for s in text.replace(",", " ").split()]
    try:
        a, b = (int(s) for s in parts)
    except ValueError as exc:
        raise MalformedFileError(f"{path}: expected two integers 'a,b', got {text!r}") from exc
    if a < 1 or b < 1:
        raise MalformedFileError(f"{path}: crop offsets are 1-based, got {text!r}")
    return b - 1, a - 1  # "a,b" = 1-based column, row (see RgbdCrop.loc)


def read_rgbd_crop(
    crop_png: PathLike, label: str = "", *, max_pixels: int = _DEFAULT_MAX_PIXELS
) -> RgbdCrop:
    """Read a Washington RGB-D crop: ``<base>_crop.png`` and its siblings.

    ``<base>_depthcrop.png`` (16-bit, millimetres) is required;
    ``<base>_maskcrop.png`` and ``<base>_loc.txt`` are read when present.
    The checks are those of :func:`read_rgbd_arrays`.
    """
    p = Path(crop_png)
    if not p.name.endswith(_CROP_SUFFIX):
        raise MalformedFileError(f"{p}: an RGB-D crop file name ends in {_CROP_SUFFIX}")
    base = p.name[: -len(_CROP_SUFFIX)]
    depth_path = p.with_name(f"{base}_depthcrop.png")
    mask_path = p.with_name(f"{base}_maskcrop.png")
    loc_path = p.with_name(f"{base}_loc.txt")
    return _assemble(
        (str(p), str(depth_path), str(mask_path)),
        _read_bytes(p),
        _read_bytes(depth_path),
        _read_bytes(mask_path) if mask_path.exists() else None,
        max_pixels,
        _read_loc(loc_path) if loc_path.exists() else None,
        label,
        str(p),
    )


def _rgbd_walk(folder: Path, max_pixels: int) -> Iterator[RgbdCrop]:
    for class_dir in sorted(d for d in folder.iterdir() if d.is_dir()):
        for instance_dir in sorted(d for d in class_dir.iterdir() if d.is_dir()):
            for crop in sorted(instance_dir.glob(f"*{_CROP_SUFFIX}")):
                yield read_rgbd_crop(crop, label=class_dir.name, max_pixels=max_pixels)


def iter_rgbd_dataset(
    folder: PathLike, *, max_pixels: int = _DEFAULT_MAX_PIXELS
) -> Iterator[RgbdCrop]:
    """Stream every ``<class>/<instance>/*_crop.png`` under ``folder`` in sorted order.

    The label of a crop is its class folder's name. Crops are read one at a
    time as the iterator advances.
    """
    root = Path(folder)
    if not root.is_dir():
        raise MalformedFileError(f"{root}: no such folder")
    validate_params({"max_pixels": Param(int, 1)}, {"max_pixels": max_pixels})
    return _rgbd_walk(root, max_pixels)

"""LiDAR crops already cut out of KITTI scans and saved, with their ``index.csv``."""

from __future__ import annotations

import csv
import io
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..exceptions import MalformedFileError
from ._base import Float32Array, PathLike, _read_text
from .velodyne import read_velodyne_bin

__all__ = ["LidarCrop", "iter_kitti_crops", "read_kitti_crop_index"]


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

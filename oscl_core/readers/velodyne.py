"""KITTI Velodyne scans: ``.bin`` (float32 x, y, z, intensity), ASCII PCD v0.7, plain tables."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .._validation import Param, validate_params
from ..exceptions import MalformedFileError
from ._base import Float32Array, PathLike, _check_finite, _read_bytes, _read_text

__all__ = ["read_pcd", "read_velodyne_bin", "read_xyz_table"]

# x, y, z, intensity as little-endian float32: the layout of every KITTI .bin.
_VELO_DTYPE = np.dtype("<f4")
_VELO_ROW_BYTES = 4 * _VELO_DTYPE.itemsize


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
    # drive 0001 hold exactly these values (tests/core/readers/test_readers.py).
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

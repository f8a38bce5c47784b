"""What every reader shares: path types, reading a file or failing with its name."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..exceptions import DimensionMismatchError, InvalidInputError, MalformedFileError

PathLike = str | Path
Float32Array = NDArray[np.float32]
Float64Array = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]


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

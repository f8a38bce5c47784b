"""Reading a labelled stream of feature vectors for experiments.

``--data`` accepts a ``.npz`` with ``X`` (n × d floats) and ``y`` (n labels,
numbers or strings), as ``oscl features`` writes it. A dataset *folder*
(Washington RGB-D crops, KITTI object crops) is refused with the command that
turns it into such a file.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..exceptions import DimensionMismatchError, InvalidInputError, NonFiniteInputError

__all__ = ["Dataset", "load_dataset"]


@dataclass(frozen=True)
class Dataset:
    """A stream: vectors ``X`` (n × d), labels ``y`` as strings, and where it came from."""

    X: NDArray[Any]
    y: NDArray[np.str_]
    source: str

    def __len__(self) -> int:
        return int(self.X.shape[0])

    def take(self, order: NDArray[np.int64]) -> Dataset:
        return Dataset(self.X[order], self.y[order], self.source)


def load_dataset(path: str | Path, dtype: Any = np.float32) -> Dataset:
    """Load a ``.npz`` stream; raise :class:`InvalidInputError` naming the file and the problem."""
    p = Path(path)
    if p.is_dir():
        raise InvalidInputError(
            f"{p}: a dataset folder needs HMP features first: run "
            f"`oscl features --data {p} --out FEATURES.npz` and pass the .npz"
        )
    if not p.exists():
        raise InvalidInputError(f"{p}: no such file")
    try:
        with np.load(p, allow_pickle=False) as z:
            if "X" not in z.files or "y" not in z.files:
                raise InvalidInputError(
                    f"{p}: a stream .npz must hold arrays X and y, has {z.files}"
                )
            X = np.asarray(z["X"])
            y = np.asarray(z["y"])
    except (OSError, ValueError) as exc:
        raise InvalidInputError(f"{p}: not a readable .npz file ({exc})") from exc
    if X.ndim != 2 or X.shape[0] == 0 or X.shape[1] == 0:
        raise DimensionMismatchError(f"{p}: X must be (n, d) with n, d >= 1, got {X.shape}")
    if y.shape != (X.shape[0],):
        raise DimensionMismatchError(f"{p}: y must have one label per row of X, got {y.shape}")
    if X.dtype.kind not in "biuf":
        raise InvalidInputError(f"{p}: X must be numeric, got {X.dtype}")
    X = np.ascontiguousarray(X, dtype=dtype)
    if not np.isfinite(X).all():
        raise NonFiniteInputError(f"{p}: X holds NaN or infinity")
    return Dataset(X, y.astype(str), str(p))

"""Resizing by the HMP size rule (REFERENCE.md §5.3 step 2) with OpenCV's bicubic kernel.

The long side is brought down to ``max_side`` (250) and then the short side up to
``min_side`` (50), each step one bicubic resize as the authors' C++ did it with
OpenCV's ``INTER_CUBIC``, written out here (:func:`cubic_weights`).

Example
-------
>>> import numpy as np
>>> hmp_size(300, 100), resize_for_hmp(np.zeros((300, 100))).shape
((250, 83), (250, 83))
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .._validation import Param, validate_params
from ..exceptions import DimensionMismatchError, InvalidInputError, NonFiniteInputError

__all__ = ["cubic_weights", "hmp_size", "resize_for_hmp"]

_RESIZE_TABLE = {
    "max_side": Param(int, 1),
    "min_side": Param(int, 1),
}

# Keys' cubic convolution constant of OpenCV's INTER_CUBIC (the authors' resizer).
_KEYS_A = -0.75


def _scaled(n: int, factor: float) -> int:
    # Round half up, never below one pixel.
    return max(1, math.floor(n * factor + 0.5))


def _hmp_steps(height: int, width: int, max_side: int, min_side: int) -> list[tuple[int, int]]:
    """The sizes after each of the C++'s (at most two) resizes."""
    steps = []
    h, w = height, width
    if max(h, w) > max_side:
        f = max_side / max(h, w)
        h, w = _scaled(h, f), _scaled(w, f)
        steps.append((h, w))
    # The later C++ (after 2a66c8b) measures the short side on the downscaled image.
    if min(h, w) < min_side:
        f = min_side / min(h, w)
        h, w = _scaled(h, f), _scaled(w, f)
        steps.append((h, w))
    return steps


def hmp_size(height: int, width: int, max_side: int = 250, min_side: int = 50) -> tuple[int, int]:
    """The ``(height, width)`` that :func:`resize_for_hmp` produces for an image of this size."""
    steps = _hmp_steps(height, width, max_side, min_side)
    return steps[-1] if steps else (height, width)


def cubic_weights(n_src: int, n_dst: int) -> NDArray[np.float64]:
    """The ``(n_dst, n_src)`` matrix of OpenCV's bicubic resize along one axis.

    OpenCV's ``INTER_CUBIC``: destination pixel ``i`` samples the source at
    ``x = (i + ½)·n_src/n_dst − ½`` with Keys' kernel (a = −0.75) on the four
    pixels ``⌊x⌋ − 1 … ⌊x⌋ + 2``; taps beyond the border fall on the edge pixel,
    and shrinking does not low-pass first. Rows sum to 1. (Written out rather than
    calling ``cv2.resize``: OpenCV is a 170 MB dependency for this one kernel.
    The tests compare the two.)
    """
    x = (np.arange(n_dst) + 0.5) * (n_src / n_dst) - 0.5
    left = np.floor(x)
    t = x - left
    a = _KEYS_A
    # Keys' kernel at distances 1 + t, t, 1 − t and 2 − t (the last by the unit sum).
    w0 = ((a * (t + 1) - 5 * a) * (t + 1) + 8 * a) * (t + 1) - 4 * a
    w1 = ((a + 2) * t - (a + 3)) * t * t + 1
    w2 = ((a + 2) * (1 - t) - (a + 3)) * (1 - t) * (1 - t) + 1
    taps = np.clip(left.astype(np.int64)[:, None] + np.arange(-1, 3), 0, n_src - 1)
    weights = np.stack([w0, w1, w2, 1.0 - w0 - w1 - w2], axis=1)
    M = np.zeros((n_dst, n_src))
    np.add.at(M, (np.repeat(np.arange(n_dst), 4), taps.ravel()), weights.ravel())
    return M


def _resize_cubic(src: NDArray[Any], h: int, w: int) -> NDArray[Any]:
    # Separable: rows, then columns, of every channel at once.
    H, W = src.shape[:2]
    rows = np.tensordot(cubic_weights(H, h), src, axes=(1, 0))  # (h, W, ...)
    out = np.tensordot(cubic_weights(W, w), rows, axes=(1, 1))  # (w, h, ...)
    return np.swapaxes(out, 0, 1).astype(src.dtype, copy=False)


def resize_for_hmp(
    image: NDArray[Any], max_side: int = 250, min_side: int = 50
) -> NDArray[np.floating[Any]]:
    """Resize an image by the HMP size rule (REFERENCE §5.3 step 2), as the C++ does.

    If the longer side exceeds ``max_side`` the image is scaled so that it becomes
    ``max_side``; then, if the shorter side (of that result) is below
    ``min_side``, it is scaled up so that it becomes ``min_side``. Sizes round half
    up (:func:`hmp_size`). Each step is one bicubic resize, OpenCV's
    ``INTER_CUBIC`` (:func:`cubic_weights`), per channel; it overshoots next to
    steps (e.g. next to missing depth) and the result is not clipped. Normals are
    resized like any channel and not re-normalised, as in the C++.

    Parameters
    ----------
    image : array_like of shape (H, W) or (H, W, C)
        float32/float64 kept; any other numeric type is converted to float64.

    Returns
    -------
    ndarray of shape (H', W') or (H', W', C)
        Always a new array, also when no resizing is needed (then an exact copy).
    """
    validate_params(_RESIZE_TABLE, {"max_side": max_side, "min_side": min_side})
    arr = np.asarray(image)
    if arr.dtype.kind not in "iuf":
        raise InvalidInputError(f"image must be numeric, got dtype {arr.dtype}")
    if arr.ndim not in (2, 3) or 0 in arr.shape:
        raise DimensionMismatchError(f"image must be (H, W) or (H, W, C), got {arr.shape}")
    dtype = arr.dtype if arr.dtype in (np.float32, np.float64) else np.dtype(np.float64)
    out = arr.astype(dtype)  # a copy, also for float input
    if not np.isfinite(out).all():
        raise NonFiniteInputError("image holds NaN or infinity")
    for h, w in _hmp_steps(out.shape[0], out.shape[1], int(max_side), int(min_side)):
        out = _resize_cubic(out, h, w)
    return out

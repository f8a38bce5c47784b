"""Bounds measured ahead: the insertions a caller announces share one 16-bit pass.

:meth:`~oscl_core.labelling.active.ActiveLearner.prepare` is a hint that the next
insertions will be of given vectors, in that order (the service's writer gives it for
each batch). :class:`Ahead` measures them against the asked objects in one pass over
their 16-bit copies, reading each copy once for all of them (``coarse_l1`` of several
queries) instead of once per insertion; an insertion then takes its bounds from here
and measures only the rows asked since.

Nothing else changes: the bounds are certified either way, so every decision is still
settled by the same exact distances; a hint that turns out wrong (another vector, a
refused one) is dropped.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ._coarse import CoarseRows

__all__ = ["PREPARE_MAX", "Ahead"]

# Insertions measured ahead, at most: 64 × 4,000 asked objects × 16 bytes of bounds is
# 4 MB; the rest of a longer batch is measured one at a time.
PREPARE_MAX = 64

Bounds = tuple[NDArray[np.float64], NDArray[np.float64]]


class Ahead:
    """Announced vectors (as stored) with their bounds to the first m coarse rows."""

    def __init__(self) -> None:
        self._rows: list[tuple[NDArray[Any], NDArray[np.float64], NDArray[np.float64]]] = []

    def __len__(self) -> int:
        return len(self._rows)

    def clear(self) -> None:
        self._rows = []

    def measure(self, coarse: CoarseRows, xs: Sequence[Any], dtype: np.dtype[Any]) -> None:
        """Measure the first :data:`PREPARE_MAX` of ``xs`` (stored as ``dtype``)."""
        self._rows = []
        rows = [np.asarray(x, dtype=dtype).reshape(-1) for x in xs[:PREPARE_MAX]]
        if any(r.shape != (coarse.dim,) or not np.isfinite(r).all() for r in rows):
            return  # (the insertion refuses it: a hint is no place to say so)
        lower, upper = coarse.bounds_many(np.stack(rows))
        self._rows = list(zip(rows, lower, upper, strict=True))

    def bounds(self, coarse: CoarseRows, x: NDArray[Any]) -> Bounds:
        """The bounds of ``x`` to every row of ``coarse``: from here where ``x`` was
        announced (the rows added since measured now), else measured now."""
        for i, (r, lower, upper) in enumerate(self._rows):
            if r.dtype == x.dtype and np.array_equal(r, x):
                del self._rows[: i + 1]  # (those before it were not inserted)
                if lower.size == len(coarse):
                    return lower, upper
                late = coarse.bounds(x, start=lower.size)
                return np.concatenate([lower, late[0]]), np.concatenate([upper, late[1]])
        return coarse.bounds(x)

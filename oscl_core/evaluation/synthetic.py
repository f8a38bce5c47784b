"""Synthetic clustered streams, generated like the conformance streams.

Classes are Gaussians with a rank-``rank`` covariance plus isotropic noise around
random means, in random order; :func:`make_stream` yields them in chunks so a
paper-scale stream (41,876 × 42,000 float32, 7 GB) never has to exist twice.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["make_stream", "stream_chunks"]


def stream_chunks(
    n: int,
    d: int,
    *,
    n_classes: int = 10,
    rank: int = 5,
    noise: float = 0.5,
    spread: float = 1.0,
    seed: int = 0,
    dtype: Any = np.float32,
    chunk: int = 1024,
    normalize: bool = True,
) -> Iterator[tuple[NDArray[Any], NDArray[np.int64]]]:
    """Yield ``(X_chunk, y_chunk)`` blocks of a seeded clustered stream.

    ``normalize`` L2-normalises every vector (HMP features arrive normalised).
    """
    rng = np.random.default_rng(seed)
    means = rng.normal(0.0, spread, size=(n_classes, d))
    bases = rng.normal(0.0, 1.0 / np.sqrt(rank), size=(n_classes, rank, d))
    labels = rng.integers(0, n_classes, size=n)
    for start in range(0, n, chunk):
        y = labels[start : start + chunk]
        X = noise * rng.normal(size=(y.shape[0], d))
        z = rng.normal(size=(y.shape[0], rank))
        for c in np.unique(y):
            rows = y == c
            X[rows] += means[c] + z[rows] @ bases[c]
        if normalize:
            X /= np.linalg.norm(X, axis=1, keepdims=True)
        yield X.astype(dtype), y.astype(np.int64)


def make_stream(n: int, d: int, **kwargs: Any) -> tuple[NDArray[Any], NDArray[np.int64]]:
    """The whole stream at once (for small n·d)."""
    parts = list(stream_chunks(n, d, **kwargs))
    return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])

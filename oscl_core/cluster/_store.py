"""A growable, contiguous matrix of feature rows that never copies to grow.

The clusterers keep every inserted vector (Algorithm 1 recomputes similarities
from the stored features). Growing a numpy array by doubling costs a full copy
and, for a moment, twice the memory; at the paper's scale (41,876 × 42,000
float32 = 7 GB) that breaks a 1.3× memory budget. Instead we reserve a large
range of *virtual* address space once with ``MAP_NORESERVE``: Linux commits a
page only when it is first written, so resident memory is exactly the rows
stored so far, and the matrix stays one contiguous block that the numba kernels
index directly. Where such a reservation is refused (strict overcommit, other
platforms) the store falls back to ordinary geometric growth.
"""

from __future__ import annotations

import mmap
import sys
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["RowStore"]

# MAP_NORESERVE is not exported by Python's mmap module; 0x4000 on Linux.
_MAP_NORESERVE = getattr(mmap, "MAP_NORESERVE", 0x4000 if sys.platform.startswith("linux") else 0)
_RESERVE_BYTES = 1 << 40  # 1 TiB of address space; only written pages cost memory


class RowStore:
    """Append-only ``(n, d)`` matrix of ``dtype`` with amortised O(d) appends.

    ``view()`` returns the first ``n`` rows without copying; a view stays valid
    until the next append that needs to grow the fallback buffer, so callers
    take a fresh view per operation.
    """

    __slots__ = ("_buf", "_dtype", "_mapped", "_n", "dim")

    def __init__(self, dim: int, dtype: np.dtype[Any], capacity: int = 0) -> None:
        self.dim = int(dim)
        self._dtype = np.dtype(dtype)
        self._n = 0
        self._mapped = False
        self._buf = self._reserve(max(int(capacity), 0))

    def _reserve(self, capacity: int) -> NDArray[Any]:
        row_bytes = max(self.dim * self._dtype.itemsize, 1)
        if _MAP_NORESERVE:
            rows = max(capacity, _RESERVE_BYTES // row_bytes)
            try:
                mm = mmap.mmap(
                    -1,
                    rows * row_bytes,
                    flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS | _MAP_NORESERVE,
                    prot=mmap.PROT_READ | mmap.PROT_WRITE,
                )
            except (OSError, OverflowError, ValueError):
                pass
            else:
                self._mapped = True
                return np.frombuffer(mm, dtype=self._dtype).reshape(rows, self.dim)
        return np.empty((max(capacity, 16), self.dim), dtype=self._dtype)

    def __len__(self) -> int:
        return self._n

    @property
    def dtype(self) -> np.dtype[Any]:
        return self._dtype

    def append(self, x: NDArray[Any]) -> int:
        """Store one row and return its index."""
        if self._n == self._buf.shape[0]:
            self._grow(self._n + 1)
        self._buf[self._n] = x
        self._n += 1
        return self._n - 1

    def extend(self, X: NDArray[Any]) -> None:
        """Store many rows at once (used when loading saved state)."""
        need = self._n + X.shape[0]
        if need > self._buf.shape[0]:
            self._grow(need)
        self._buf[self._n : need] = X
        self._n = need

    def _grow(self, need: int) -> None:
        new = np.empty((max(need, 2 * self._buf.shape[0]), self.dim), dtype=self._dtype)
        new[: self._n] = self._buf[: self._n]
        self._buf = new
        self._mapped = False

    def view(self) -> NDArray[Any]:
        """The stored rows, ``(n, d)``, without a copy."""
        return self._buf[: self._n]

    def row(self, i: int) -> NDArray[Any]:
        row: NDArray[Any] = self._buf[i]
        return row

    @property
    def nbytes(self) -> int:
        """Bytes of feature data held (resident), not the reserved address space."""
        return self._n * self.dim * self._dtype.itemsize

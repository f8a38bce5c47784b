"""What both clusterers share: the stored stream, the star-shaped partition, saving.

A vertex id is its insertion index. The partition is held as one ``center``
array (a center is its own center) plus, per center, the set of its
satellites; ``stored`` holds each satellite's dissimilarity to its center
(Algorithm 1 needs it for Eq. 8). Subclasses implement ``insert``.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from typing import Any, ClassVar, Protocol, Self

import numpy as np
from numpy.typing import NDArray

from .._estimator import Estimator
from .._validation import Flag, Options, Param, as_vector, check_dtype
from ..exceptions import InvalidInputError, StateError, UnknownVertexError
from ._store import RowStore
from .events import InsertEvent, Role
from .kernels import Kernel, make_kernel

__all__ = ["Clusterer", "StreamGraph", "to_similarity"]

STATE_VERSION = 1


class Clusterer(Protocol):
    """The online clustering contract the learner and the service rely on."""

    kernel: Kernel

    def insert(self, x: Any) -> InsertEvent: ...
    def __len__(self) -> int: ...
    def role(self, vertex: int) -> Role: ...
    def center_of(self, vertex: int) -> int: ...
    def satellites(self, center: int) -> list[int]: ...
    def centers(self) -> NDArray[np.int64]: ...
    def partition(self) -> NDArray[np.int64]: ...
    def predict(self, x: Any) -> int: ...
    def features(self) -> NDArray[Any]: ...
    def get_state(self) -> dict[str, NDArray[Any]]: ...


class _Growable:
    """A 1-D numpy array that grows by doubling (per-vertex bookkeeping, 16 bytes a vertex)."""

    __slots__ = ("_a", "n")

    def __init__(self, dtype: Any, fill: Any) -> None:
        self._a = np.full(64, fill, dtype=dtype)
        self.n = 0

    def append(self, value: Any) -> None:
        if self.n == self._a.shape[0]:
            self._a = np.concatenate([self._a, np.empty_like(self._a)])
        self._a[self.n] = value
        self.n += 1

    def load(self, values: NDArray[Any]) -> None:
        self._a = np.array(values, dtype=self._a.dtype, copy=True)
        if self._a.shape[0] == 0:
            self._a = np.empty(64, dtype=self._a.dtype)
        self.n = values.shape[0]

    @property
    def a(self) -> NDArray[Any]:
        """The live prefix (a view: writes go through)."""
        return self._a[: self.n]


class StreamGraph(Estimator):
    """Base of the clusterers: stored vectors, star-shaped partition, state round-trip.

    A subclass stores its own hyper-parameters before calling ``__init__`` here,
    which checks them all (:class:`~oscl_core._estimator.Estimator`).
    """

    # Whether a vertex may have no center (−1) in saved state: OSC's deleted vertices.
    _allows_detached: ClassVar[bool] = False
    # The stored vectors, the kernel and the stored dissimilarities are built for these.
    _fixed: ClassVar[frozenset[str]] = frozenset(
        {"kernel", "xi", "sigma", "dtype", "capacity", "backend"}
    )
    _attribute: ClassVar[dict[str, str]] = {"kernel": "kernel_name"}

    _parameter_table: ClassVar[dict[str, Param | Options | Flag]] = {
        "kernel": Options(("icb", "gaussian", "cosine")),
        "dtype": Options(("float32", "float64")),
        "xi": Param(float, 0.0),
        "sigma": Param(float, 0.0, low_open=True),
        "capacity": Param(int, 0),
    }

    def __init__(
        self,
        *,
        kernel: str = "icb",
        xi: float = 1e-6,
        sigma: float = 1.0,
        dtype: str = "float32",
        capacity: int = 0,
        backend: str = "numba",
    ) -> None:
        self.kernel_name = kernel
        self.xi = xi
        self.sigma = sigma
        self.dtype = _dtype_name(dtype)
        self.capacity = capacity
        self.backend = backend
        self._validate()
        self.kernel: Kernel = make_kernel(kernel, xi=xi, sigma=sigma, backend=backend)
        self._dtype = check_dtype(dtype)
        self._store: RowStore | None = None
        self._center = _Growable(np.int64, -1)
        self._stored = _Growable(np.float64, np.nan)
        self._queried = _Growable(np.bool_, False)
        self._sats: dict[int, set[int]] = {}
        self._centers = np.empty(0, dtype=np.int64)  # ascending ids

    # ----------------------------------------------------------------- reading
    def __len__(self) -> int:
        return self._center.n

    @property
    def dim(self) -> int | None:
        """Dimension of the stream, fixed by the first insertion (None before)."""
        return None if self._store is None else self._store.dim

    def check_vertex(self, vertex: int) -> int:
        """Return ``vertex`` as an int, or raise :class:`UnknownVertexError`."""
        if isinstance(vertex, bool) or not isinstance(vertex, (int, np.integer)):
            raise UnknownVertexError(f"vertex id must be an integer, got {vertex!r}")
        v = int(vertex)
        if not 0 <= v < len(self):
            raise UnknownVertexError(f"unknown vertex {vertex!r} (the graph has {len(self)})")
        if self._is_deleted(v):
            raise UnknownVertexError(f"vertex {v} was deleted")
        return v

    def _is_deleted(self, vertex: int) -> bool:
        return False

    def role(self, vertex: int) -> Role:
        v = self.check_vertex(vertex)
        return Role.CENTER if self._center.a[v] == v else Role.SATELLITE

    def center_of(self, vertex: int) -> int:
        """The center of ``vertex`` (itself for a center)."""
        return int(self._center.a[self.check_vertex(vertex)])

    def satellites(self, center: int) -> list[int]:
        """The satellites of ``center`` in increasing id order (empty for a satellite)."""
        return sorted(self._sats.get(self.check_vertex(center), ()))

    def cluster_size(self, center: int) -> int:
        """Center plus satellites (the C++ ``degree + 1``)."""
        c = self.check_vertex(center)
        if c not in self._sats:
            raise InvalidInputError(f"vertex {c} is a satellite, not a center")
        return len(self._sats[c]) + 1

    def centers(self) -> NDArray[np.int64]:
        """Current center ids, ascending."""
        return self._centers.copy()

    def partition(self) -> NDArray[np.int64]:
        """``partition()[v]`` is the center of vertex ``v`` (a copy)."""
        return self._center.a.copy()

    def stored_similarity(self, vertex: int) -> float:
        """The similarity of a satellite to its center as the clusterer stored it."""
        v = self.check_vertex(vertex)
        if self._center.a[v] == v:
            raise InvalidInputError(f"vertex {v} is a center; it has no stored similarity")
        return to_similarity(float(self._stored.a[v]))

    def stored_delta(self, vertex: int) -> float:
        """The dissimilarity δ = 1/s the clusterer stored for ``vertex`` (NaN for a center).

        This is the exact float64 that :meth:`get_state` saves (``1/stored_similarity``
        may differ from it in the last bit), for stores that persist the graph row by row.
        """
        return float(self._stored.a[self.check_vertex(vertex)])

    def queried(self) -> NDArray[np.bool_]:
        """``queried()[v]`` is True if a label query was ever raised for vertex ``v``."""
        return self._queried.a.copy()

    @property
    def n_queries(self) -> int:
        """Cumulative label queries (REFERENCE.md §1.7 for the exemplar method, §2.4 for OSC)."""
        return int(self._queried.a.sum())

    def features(self) -> NDArray[Any]:
        """The stored vectors, ``(n, d)``, read-only view."""
        if self._store is None:
            return np.empty((0, 0), dtype=self._dtype)
        view = self._store.view()
        view.flags.writeable = False
        return view

    def predict(self, x: Any) -> int:
        """The center a vector would be given now, without inserting it (−1: none yet,
        it would start a cluster of its own); reads only. Implemented by each clusterer.

        Raises :class:`~oscl_core.exceptions.InvalidInputError` as :meth:`insert` would.
        """
        raise NotImplementedError

    def iter_clusters(self) -> Iterator[tuple[int, list[int]]]:
        """(center, sorted satellites) for every cluster, centers ascending."""
        for c in self._centers.tolist():
            yield c, sorted(self._sats[c])

    # --------------------------------------------------------------- mutation
    def insert(self, x: Any) -> InsertEvent:
        """Insert one vector and return what changed (implemented by each clusterer)."""
        raise NotImplementedError

    def _accept(self, x: Any) -> NDArray[Any]:
        """Validate ``x`` against the stream; raise before anything is changed."""
        return as_vector(x, self.dim, self._dtype)

    def _append(self, x: NDArray[Any]) -> int:
        if self._store is None:
            self._store = RowStore(x.shape[0], self._dtype, self.capacity)
        v = self._store.append(x)
        self._center.append(-2)  # set by the subclass before the insert returns
        self._stored.append(np.nan)
        self._queried.append(False)
        return v

    def _attach(self, vertex: int, center: int, delta: float) -> None:
        self._center.a[vertex] = center
        self._stored.a[vertex] = delta
        self._sats[center].add(vertex)

    def _detach(self, vertex: int) -> int:
        old = int(self._center.a[vertex])
        if old >= 0 and old != vertex:
            self._sats[old].discard(vertex)
        return old

    def _make_center(self, vertex: int) -> None:
        self._center.a[vertex] = vertex
        self._stored.a[vertex] = np.nan
        self._sats.setdefault(vertex, set())
        pos = int(np.searchsorted(self._centers, vertex))
        self._centers = np.insert(self._centers, pos, vertex)

    def _unmake_center(self, vertex: int) -> None:
        pos = int(np.searchsorted(self._centers, vertex))
        self._centers = np.delete(self._centers, pos)

    # ------------------------------------------------------------------ state
    def _extra_state(self) -> dict[str, NDArray[Any]]:
        return {}

    def _load_extra_state(self, state: Mapping[str, NDArray[Any]]) -> None:
        return None

    def get_state(self) -> dict[str, NDArray[Any]]:
        """The whole state as plain numpy arrays (``np.savez`` without pickle loads it).

        Keys: ``class``, ``version``, ``params`` (a JSON string), ``X``, ``center``,
        ``stored``, ``queried`` and the subclass's own arrays.
        """
        import json

        X = self._store.view() if self._store is not None else np.empty((0, 0), self._dtype)
        return {
            "class": np.array(type(self).__name__),
            "version": np.array(STATE_VERSION),
            "params": np.array(json.dumps(self.get_params(), sort_keys=True)),
            "X": X.copy(),
            "center": self._center.a.copy(),
            "stored": self._stored.a.copy(),
            "queried": self._queried.a.copy(),
            **self._extra_state(),
        }

    @classmethod
    def from_state(cls, state: Mapping[str, Any]) -> Self:
        """Rebuild a clusterer from :meth:`get_state` arrays, without re-inserting anything.

        ``state["X"]`` may also be a :class:`RowStore` of the clusterer's dtype: it is
        adopted, not copied, so a caller that streams the vectors from a database into
        a store never holds them twice (7 GB at the paper's scale).
        """
        import json

        given = state.get("X")
        try:
            name = str(state["class"])
            version = int(state["version"])
            params = json.loads(str(state["params"]))
            X = given.view() if isinstance(given, RowStore) else np.asarray(state["X"])
            center = np.asarray(state["center"], dtype=np.int64)
            stored = np.asarray(state["stored"], dtype=np.float64)
            queried = np.asarray(state["queried"], dtype=np.bool_)
        except (KeyError, ValueError, TypeError) as exc:
            raise StateError(f"state is missing or has a malformed entry: {exc}") from exc
        if name != cls.__name__:
            raise StateError(f"state was saved by {name}, not {cls.__name__}")
        if version != STATE_VERSION:
            raise StateError(f"state version {version} is not supported (expected {STATE_VERSION})")
        n = center.shape[0]
        if stored.shape != (n,) or queried.shape != (n,) or (n and X.shape[0] != n):
            raise StateError("state arrays disagree on the number of vertices")
        lowest = -1 if cls._allows_detached else 0
        if n and (center.min() < lowest or center.max() >= n):
            raise StateError("state holds a center id out of range")
        if n and np.isnan(stored[(center >= 0) & (center != np.arange(n))]).any():
            raise StateError("state holds a satellite without its stored similarity")
        obj = cls(**params)
        if n and isinstance(given, RowStore) and given.dtype == obj._dtype:
            obj._store = given
        elif n:
            obj._store = RowStore(X.shape[1], obj._dtype, max(obj.capacity, n))
            obj._store.extend(X.astype(obj._dtype, copy=False))
        obj._center.load(center)
        obj._stored.load(stored)
        obj._queried.load(queried)
        ids = np.arange(n)
        is_center = center == ids
        attached = ~is_center & (center >= 0)  # -1: no center (a deleted OSC vertex)
        if not np.all(is_center[center[attached]]):
            raise StateError("state assigns a satellite to a vertex that is not a center")
        obj._centers = ids[is_center].astype(np.int64)
        obj._sats = {int(c): set() for c in obj._centers}
        for v in np.flatnonzero(attached).tolist():
            obj._sats[int(center[v])].add(v)
        obj._load_extra_state(state)
        return obj


def to_similarity(delta: float) -> float:
    """s = 1/δ (δ = 0 gives +inf: identical vectors under ICB with ξ = 0)."""
    return float("inf") if delta == 0.0 else 1.0 / delta


def _dtype_name(dtype: Any) -> Any:
    try:
        return np.dtype(dtype).name
    except TypeError:
        return dtype  # rejected by the parameter table with a clear message

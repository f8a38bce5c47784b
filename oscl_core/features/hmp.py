"""Hierarchical Matching Pursuit features (Bo, Ren, Fox), as the paper computes them.

Two layers of sparse coding per image channel (REFERENCE.md §5.3):

1. all 5 × 5 patches (stride 1), each with its mean removed (DC), coded by OMP
   with 5 atoms against the layer-1 dictionary; absolute values;
2. 4 × 4 max pooling (non-overlapping, remainders dropped);
3. all 4 × 4 neighbourhoods of the pooled map (stride 1), contrast-normalised by
   max(‖x‖, 0.1), coded by OMP with 10 atoms against the layer-2 dictionary;
   absolute values;
4. spatial-pyramid max pooling over 3 × 3, 2 × 2 and 1 × 1 cells (14 cells), then
   L2 normalisation: a vector of 14 × (layer-2 atoms).

The channels are gray (1), RGB (3), depth (1) and surface normals (3). The
paper's 42,000-dim RGB-D vector is [depth | normals | gray | RGB] with layer-2
dictionaries of 500/1000/500/1000 atoms, each block normalised and the whole
scaled so that every block has norm 1/2 (REFERENCE.md §5.6). LiDAR objects have
no colour: their vector is [depth | normals] (21,000 dims, blocks of norm 1/√2).

Orders (the "contract" the dictionaries are learned with): patch positions and
the pixels inside a patch are column-major, a multi-channel patch is
channel-major ([R(25) | G(25) | B(25)]), a layer-2 vector is atom-major with the
16 positions column-major inside each atom, pyramid cells are level by level
(3 × 3, 2 × 2, 1 × 1) and row-major inside a level.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numba
import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from numpy.typing import NDArray

from ..exceptions import DimensionMismatchError, InvalidInputError, MalformedFileError
from .omp import omp_gram

__all__ = [
    "CHANNELS",
    "ChannelDictionary",
    "HMPConfig",
    "HMPDictionaries",
    "channel_feature",
    "encode",
    "layer1_patches",
    "layer1_pooled",
    "layer2_patches",
    "max_pool",
    "pooled_codes",
    "pyramid_pool",
]

CHANNELS = ("gray", "rgb", "depth", "normal")
_DEPTH_OF = {"gray": 1, "rgb": 3, "depth": 1, "normal": 3}
_EPS = 2.0**-52  # the C++'s guard in the L2 normalisations


@dataclass(frozen=True)
class HMPConfig:
    """The constants of the pipeline (defaults: the authors' ``hmp.config``/``hmp.h``)."""

    patch: int = 5
    pool: int = 4
    patch2: int = 4
    pyramid: tuple[int, ...] = (3, 2, 1)
    sparsity1: int = 5
    sparsity2: int = 10
    contrast_floor: float = 0.1
    max_side: int = 250
    min_side: int = 50

    @property
    def n_cells(self) -> int:
        return sum(p * p for p in self.pyramid)


def _gram32(D: NDArray[Any]) -> NDArray[np.float32]:
    """``DᵀD`` computed in float64 and stored in float32 (the OMP's working precision)."""
    D64 = np.asarray(D, dtype=np.float64)
    return np.ascontiguousarray(D64.T @ D64, dtype=np.float32)


@dataclass(frozen=True)
class ChannelDictionary:
    """Layer-1 ``first`` (patch² · c, K1) and layer-2 ``second`` (patch2² · K1, K2) atoms."""

    first: NDArray[np.float64]
    second: NDArray[np.float64]
    first32: NDArray[np.float32] = field(init=False, repr=False, compare=False)
    second32: NDArray[np.float32] = field(init=False, repr=False, compare=False)
    gram1: NDArray[np.float32] = field(init=False, repr=False, compare=False)
    gram2: NDArray[np.float32] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name in ("first", "second"):
            D = getattr(self, name)
            if D.ndim != 2 or not np.isfinite(D).all():
                raise InvalidInputError(f"{name} dictionary must be a finite 2-D array")
        if self.second.shape[0] % self.first.shape[1]:
            raise DimensionMismatchError(
                f"layer-2 atoms have {self.second.shape[0]} rows, not a multiple of the "
                f"{self.first.shape[1]} layer-1 atoms"
            )
        # Extraction runs in float32 (see channel_feature): the atoms and their Gram
        # matrices are converted once per dictionary (frozen dataclass: setattr).
        for name, D in (("first32", self.first), ("second32", self.second)):
            object.__setattr__(self, name, np.ascontiguousarray(D, dtype=np.float32))
        object.__setattr__(self, "gram1", _gram32(self.first))
        object.__setattr__(self, "gram2", _gram32(self.second))

    @property
    def n_first(self) -> int:
        return int(self.first.shape[1])

    @property
    def n_second(self) -> int:
        return int(self.second.shape[1])


@dataclass(frozen=True)
class HMPDictionaries:
    """The four channels' dictionaries; ``lidar_only`` sets hold depth and normal only."""

    channels: Mapping[str, ChannelDictionary]
    meta: Mapping[str, str] = field(default_factory=dict)

    def __getitem__(self, channel: str) -> ChannelDictionary:
        try:
            return self.channels[channel]
        except KeyError:
            raise InvalidInputError(
                f"no dictionary for channel {channel!r} (have {sorted(self.channels)})"
            ) from None

    @property
    def lidar_only(self) -> bool:
        return not {"gray", "rgb"} <= set(self.channels)

    def save(self, path: str | Path, *, compact: bool = False) -> None:
        """Plain ``.npz`` (no pickle): ``<channel>_first``, ``<channel>_second``, ``meta_*``.

        Atoms are stored in float32. ``compact=True`` stores the layer-2 atoms (99.6 % of the
        numbers of a paper-sized set) in 8 bits instead: ``<channel>_second`` as int8 and
        ``<channel>_second_scale`` (float32, one per atom) with ``atom ≈ q · scale``,
        ``scale = max|atom| / 127``; :meth:`load` renormalises the atoms. A paper-sized
        set takes 3.5 MiB instead of 21.5 (README, "The default dictionaries").
        """
        arrays: dict[str, NDArray[Any]] = {}
        for name, d in self.channels.items():
            arrays[f"{name}_first"] = d.first.astype(np.float32)
            if compact:
                peak = np.abs(d.second).max(axis=0)
                scale = np.where(peak > 0, peak / 127.0, 1.0)
                arrays[f"{name}_second"] = np.rint(d.second / scale).astype(np.int8)
                arrays[f"{name}_second_scale"] = scale.astype(np.float32)
            else:
                arrays[f"{name}_second"] = d.second.astype(np.float32)
        for k, v in self.meta.items():
            arrays[f"meta_{k}"] = np.array(str(v))
        np.savez_compressed(path, **arrays)  # type: ignore[arg-type]  # numpy's stub

    @classmethod
    def load(cls, path: str | Path, config: HMPConfig | None = None) -> HMPDictionaries:
        """Load and validate a dictionary file written by :meth:`save`."""
        cfg = config or HMPConfig()
        p = Path(path)
        try:
            with np.load(p, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except (OSError, ValueError) as exc:
            raise MalformedFileError(f"{p}: not a readable dictionary file ({exc})") from exc
        channels = {}
        for name in CHANNELS:
            if f"{name}_first" not in arrays:
                continue
            if f"{name}_second" not in arrays:
                raise MalformedFileError(f"{p}: has {name}_first but no {name}_second")
            first = arrays[f"{name}_first"].astype(np.float64)
            second = arrays[f"{name}_second"].astype(np.float64)
            if f"{name}_second_scale" in arrays:  # save(compact=True): 8-bit atoms
                scale = arrays[f"{name}_second_scale"].astype(np.float64)
                if scale.shape != (second.shape[-1],) or not np.isfinite(scale).all():
                    raise MalformedFileError(
                        f"{p}: {name}_second_scale must hold one finite number per atom "
                        f"({second.shape[-1]}), has shape {scale.shape}"
                    )
                second = second * scale
                norms = np.sqrt(np.einsum("ij,ij->j", second, second))
                second /= np.where(norms > 0, norms, 1.0)
            rows = cfg.patch**2 * _DEPTH_OF[name]
            if first.ndim != 2 or first.shape[0] != rows:
                raise MalformedFileError(
                    f"{p}: {name}_first must have {rows} rows ({cfg.patch}×{cfg.patch}×"
                    f"{_DEPTH_OF[name]}), has shape {first.shape}"
                )
            if second.ndim != 2 or second.shape[0] != cfg.patch2**2 * first.shape[1]:
                raise MalformedFileError(
                    f"{p}: {name}_second must have {cfg.patch2**2 * first.shape[1]} rows, "
                    f"has shape {second.shape}"
                )
            try:
                channels[name] = ChannelDictionary(first, second)
            except InvalidInputError as exc:
                raise MalformedFileError(f"{p}: {exc}") from exc
        if not {"depth", "normal"} <= set(channels):
            raise MalformedFileError(f"{p}: needs at least the depth and normal dictionaries")
        meta = {k[5:]: str(v) for k, v in arrays.items() if k.startswith("meta_")}
        return cls(channels, meta)


# ---------------------------------------------------------------------- stages
def layer1_patches(
    image: NDArray[Any], size: int = 5, dtype: Any = np.float64
) -> tuple[NDArray[Any], int, int]:
    """All ``size × size`` patches (stride 1) with their mean removed.

    Returns ``(P, rows, cols)``: P is ``(rows · cols, size² · C)`` of ``dtype``,
    positions in column-major order (position index = col · rows + row), each
    patch column-major per channel and channel-major across channels.
    """
    img = np.asarray(image, dtype=dtype)
    if img.ndim == 2:
        img = img[:, :, None]
    H, W, C = img.shape
    if size > H or size > W:
        raise DimensionMismatchError(f"image {H}×{W} is smaller than a {size}×{size} patch")
    win = sliding_window_view(img, (size, size), axis=(0, 1))  # (H', W', C, size, size)
    rows, cols = win.shape[0], win.shape[1]
    # (col, row, channel, patch-col, patch-row): column-major positions and pixels
    P = win.transpose(1, 0, 2, 4, 3).reshape(rows * cols, C * size * size)
    P = P - P.mean(axis=1, keepdims=True)  # DC removal over all channels of the patch
    return P, rows, cols


def max_pool(codes: NDArray[Any], block: int = 4) -> NDArray[Any]:
    """Non-overlapping ``block × block`` max pooling of an (R, C, K) map; remainders dropped."""
    R, C, K = codes.shape
    r, c = R // block, C // block
    if r == 0 or c == 0:
        raise DimensionMismatchError(f"a {R}×{C} code map is smaller than one {block}×{block} cell")
    trimmed = codes[: r * block, : c * block]
    out: NDArray[Any] = trimmed.reshape(r, block, c, block, K).max(axis=(1, 3))
    return out


def layer2_patches(
    pooled: NDArray[Any], size: int = 4, floor: float = 0.1
) -> tuple[NDArray[Any], int, int]:
    """All ``size × size`` neighbourhoods of a pooled (R, C, K) map, contrast-normalised.

    Returns ``(P, rows, cols)`` with P ``(rows · cols, size² · K)`` (the map's dtype)
    in column-major position order; each vector is atom-major with its 16 positions
    column-major, divided by max(‖x‖, floor).
    """
    R, C, K = pooled.shape
    if size > R or size > C:
        raise DimensionMismatchError(f"pooled map {R}×{C} is smaller than {size}×{size}")
    win = sliding_window_view(pooled, (size, size), axis=(0, 1))  # (R', C', K, size, size)
    rows, cols = win.shape[0], win.shape[1]
    P = np.ascontiguousarray(win.transpose(1, 0, 2, 4, 3)).reshape(rows * cols, K * size * size)
    # ‖x‖² of every neighbourhood from a summed-area table of the map's squared
    # norms: 4× faster than reducing the (N, 16·K) matrix row by row.
    sq = np.einsum("ijk,ijk->ij", pooled, pooled, dtype=np.float64)
    area = np.pad(sq, ((1, 0), (1, 0))).cumsum(axis=0).cumsum(axis=1)
    box = area[size:, size:] - area[:-size, size:] - area[size:, :-size] + area[:-size, :-size]
    norms = np.sqrt(np.maximum(box, 0.0)).T.ravel()  # column-major positions
    P /= np.maximum(norms, floor)[:, None].astype(P.dtype)
    return P, rows, cols


def _level_cells(n: int, p: int) -> NDArray[np.int64]:
    """Cell index ⌈(i+1)/(n/p)⌉ − 1 (at most p − 1) of each of n rows at pyramid level p."""
    out: NDArray[np.int64] = np.minimum(
        np.ceil((np.arange(n) + 1) / (n / p)).astype(np.int64) - 1, p - 1
    )
    return out


def pyramid_pool(codes: NDArray[Any], levels: tuple[int, ...] = (3, 2, 1)) -> NDArray[Any]:
    """Spatial-pyramid max pooling of an (R, C, K) map into ``Σ p²`` cells × K.

    Position (r, c) belongs, at level p, to cell (⌈(r+1)/(R/p)⌉ − 1, ⌈(c+1)/(C/p)⌉ − 1)
    (the C++'s mapping); a cell no position maps to stays 0.
    """
    R, C, K = codes.shape
    cells = []
    for p in levels:
        row_cell = _level_cells(R, p)
        col_cell = _level_cells(C, p)
        level = np.zeros((p, p, K), dtype=codes.dtype)
        # The mapping is monotone: each cell is a block of contiguous rows and columns,
        # so a slice and one max per cell (reduceat along rows is 20× slower).
        r_bounds = np.searchsorted(row_cell, np.arange(p + 1))
        c_bounds = np.searchsorted(col_cell, np.arange(p + 1))
        for i in range(p):
            for j in range(p):
                block = codes[r_bounds[i] : r_bounds[i + 1], c_bounds[j] : c_bounds[j + 1]]
                if block.shape[0] and block.shape[1]:
                    level[i, j] = block.max(axis=(0, 1))
        cells.append(level.reshape(p * p, K))
    return np.concatenate(cells, axis=0)


@numba.njit(cache=True)
def _scatter_abs(support: Any, coef: Any, out: Any) -> None:  # pragma: no cover - compiled
    for i in range(support.shape[0]):
        for t in range(support.shape[1]):
            k = support[i, t]
            if k >= 0:
                out[i, k] = abs(coef[i, t])


@numba.njit(cache=True)
def _max_abs_into_cells(
    support: Any, coef: Any, cells: Any, out: Any
) -> None:  # pragma: no cover - compiled
    # out[c, k] = max |coef| of atom k over the positions p with c in cells[p]
    # (cells[p] < 0: p is in no cell). One pass over the sparse codes instead of
    # a dense (positions × atoms) map that is pooled afterwards.
    for p in range(support.shape[0]):
        for q in range(cells.shape[1]):
            c = cells[p, q]
            if c < 0:
                continue
            for t in range(support.shape[1]):
                k = support[p, t]
                if k >= 0:
                    v = out.dtype.type(abs(coef[p, t]))
                    if v > out[c, k]:
                        out[c, k] = v


def encode(
    P: NDArray[Any], D: NDArray[Any], gram: NDArray[Any], n_nonzero: int
) -> NDArray[np.float32]:
    """|OMP codes| of the rows of P, dense (N, K) float32 (the dictionary is trusted).

    ``Dᵀx`` and the OMP's correlation updates run in the dtype of ``D``.
    """
    dtx = np.asarray(P, dtype=D.dtype) @ D
    codes = omp_gram(gram.astype(D.dtype, copy=False), dtx, n_nonzero)
    out = np.zeros((P.shape[0], D.shape[1]), dtype=np.float32)
    _scatter_abs(codes.support, codes.coef, out)
    return out


def _pool_cells(rows: int, cols: int, block: int) -> NDArray[np.int64]:
    """Cell of each column-major position under ``block × block`` pooling (−1: dropped)."""
    r, c = rows // block, cols // block
    if r == 0 or c == 0:
        raise DimensionMismatchError(
            f"a {rows}×{cols} code map is smaller than one {block}×{block} cell"
        )
    row_cell = np.arange(rows) // block
    col_cell = np.arange(cols) // block
    cell = col_cell[:, None] + c * row_cell[None, :]  # (col, row): column-major positions
    cell[(col_cell[:, None] >= c) | (row_cell[None, :] >= r)] = -1
    return cell.reshape(-1, 1)


def _pyramid_cells(rows: int, cols: int, levels: tuple[int, ...]) -> NDArray[np.int64]:
    """The cell of each column-major position at every pyramid level, as in :func:`pyramid_pool`."""
    out = np.empty((rows * cols, len(levels)), dtype=np.int64)
    offset = 0
    for q, p in enumerate(levels):
        row_cell = _level_cells(rows, p)
        col_cell = _level_cells(cols, p)
        out[:, q] = offset + (p * row_cell[None, :] + col_cell[:, None]).ravel()
        offset += p * p
    return out


def pooled_codes(
    P: NDArray[Any],
    D: NDArray[Any],
    gram: NDArray[Any],
    n_nonzero: int,
    cells: NDArray[np.int64],
    n_cells: int,
) -> NDArray[np.float32]:
    """Max-pooled |OMP codes| of the rows of P: ``(n_cells, K)`` float32.

    ``cells[p]`` lists the cells position ``p`` belongs to (−1: none). Equal to
    :func:`encode` followed by :func:`max_pool` or :func:`pyramid_pool`, without
    the dense code map.
    """
    dtx = np.asarray(P, dtype=D.dtype) @ D
    codes = omp_gram(gram.astype(D.dtype, copy=False), dtx, n_nonzero)
    out = np.zeros((n_cells, D.shape[1]), dtype=np.float32)
    _max_abs_into_cells(codes.support, codes.coef, cells, out)
    return out


def layer1_pooled(
    image: NDArray[Any], D: NDArray[Any], gram: NDArray[Any], config: HMPConfig | None = None
) -> NDArray[np.float32]:
    """Stages 1–2 of one channel image: its ``(H'/4, W'/4, K1)`` max-pooled |layer-1 codes|.

    ``D`` is the layer-1 dictionary (cast to float32, the extraction's precision)
    and ``gram`` its ``DᵀD``.
    """
    cfg = config or HMPConfig()
    P, rows, cols = layer1_patches(image, cfg.patch, np.float32)
    return _layer1_pooled(P, rows, cols, np.asarray(D, dtype=np.float32), gram, cfg)


def _layer1_pooled(
    P: NDArray[Any], rows: int, cols: int, D: NDArray[Any], gram: NDArray[Any], cfg: HMPConfig
) -> NDArray[np.float32]:
    if P.shape[1] != D.shape[0]:
        raise DimensionMismatchError(
            f"patches have {P.shape[1]} values, the layer-1 dictionary {D.shape[0]} rows"
        )
    r, c = rows // cfg.pool, cols // cfg.pool
    cells = _pool_cells(rows, cols, cfg.pool)
    return pooled_codes(P, D, gram, cfg.sparsity1, cells, r * c).reshape(r, c, -1)


def _normalise(v: NDArray[np.float64]) -> NDArray[np.float64]:
    out: NDArray[np.float64] = v / np.sqrt(float(v @ v) + _EPS)
    return out


@dataclass
class StageTimes:
    """Seconds spent per stage (for the features benchmark)."""

    patches1: float = 0.0
    layer1: float = 0.0  # Dᵀx, OMP and max pooling
    patches2: float = 0.0
    layer2: float = 0.0  # Dᵀx, OMP and pyramid pooling
    normalise: float = 0.0

    def add(self, other: StageTimes) -> None:
        for k in vars(self):
            setattr(self, k, getattr(self, k) + getattr(other, k))


def channel_feature(
    image: NDArray[Any],
    dictionary: ChannelDictionary,
    config: HMPConfig | None = None,
    times: StageTimes | None = None,
) -> NDArray[np.float64]:
    """The two-layer HMP feature of one channel image (H, W) or (H, W, C): 14 · K2, unit norm.

    Patches, ``Dᵀx`` and the OMP's correlation updates are float32 (half the
    memory traffic and twice the SIMD width of float64); OMP's Cholesky factor
    and coefficients stay float64. Against an all-float64 pipeline the feature
    differs only where a near-tie between two atoms is decided the other way, or
    where float32's stopping floor ends a code before an atom worth < 1e-5 of the
    first (:mod:`oscl_core.features.omp`).
    """
    cfg = config or HMPConfig()
    t = time.perf_counter()
    P, rows, cols = layer1_patches(image, cfg.patch, np.float32)
    t1 = time.perf_counter()
    pooled = _layer1_pooled(P, rows, cols, dictionary.first32, dictionary.gram1, cfg)
    t2 = time.perf_counter()
    P2, rows2, cols2 = layer2_patches(pooled, cfg.patch2, cfg.contrast_floor)
    t3 = time.perf_counter()
    cells = _pyramid_cells(rows2, cols2, cfg.pyramid)
    pyramid = pooled_codes(
        P2, dictionary.second32, dictionary.gram2, cfg.sparsity2, cells, cfg.n_cells
    )
    t4 = time.perf_counter()
    feature = _normalise(pyramid.ravel().astype(np.float64))
    if times is not None:
        times.add(StageTimes(t1 - t, t2 - t1, t3 - t2, t4 - t3, time.perf_counter() - t4))
    return feature

"""Features for a whole dataset folder, streamed, on worker processes.

A dataset folder is either a Washington RGB-D Object tree
(``<class>/<instance>/*_crop.png`` with its depth, mask and loc siblings) or a
folder of KITTI object crops with an ``index.csv`` (DESIGN.md). Objects are read
one at a time, features are computed in ``workers`` single-threaded processes
(two processes beat one process with two threads on two cores: the numba and
BLAS thread pools spin-wait on each other), and rows are written as they come
into a memory-mapped array, so memory stays bounded whatever the folder's size.
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .exceptions import InvalidInputError
from .features import FeatureExtractor
from .hmp import HMPDictionaries
from .readers import (
    iter_kitti_crops,
    iter_rgbd_dataset,
    read_kitti_crop_index,
    read_rgbd_crop,
    read_velodyne_bin,
)

__all__ = ["DatasetFolder", "compute_features", "init_worker", "open_folder", "worker_extractor"]


@dataclass(frozen=True)
class DatasetFolder:
    """A dataset folder: its kind (``rgbd`` or ``lidar``) and its objects' descriptors."""

    kind: str
    path: Path
    items: list[tuple[str, str]]  # (file to read, label)

    def __len__(self) -> int:
        return len(self.items)

    def images(self) -> Iterator[Any]:
        """The raw objects in order (RgbdCrop or LidarCrop), read lazily."""
        if self.kind == "rgbd":
            return iter_rgbd_dataset(self.path)
        return iter_kitti_crops(self.path)


def open_folder(path: str | Path) -> DatasetFolder:
    """Recognise a dataset folder; raise :class:`InvalidInputError` naming what is missing."""
    p = Path(path)
    if not p.is_dir():
        raise InvalidInputError(f"{p}: not a folder")
    if (p / "index.csv").exists() or (p / "derived_object_crops" / "index.csv").exists():
        rows = read_kitti_crop_index(p)
        return DatasetFolder("lidar", p, [(str(r["path"]), str(r["cls"])) for r in rows])
    crops = sorted(p.glob("*/*/*_crop.png"))
    if crops:
        return DatasetFolder("rgbd", p, [(str(c), c.parent.parent.name) for c in crops])
    raise InvalidInputError(
        f"{p}: neither a KITTI crop folder (index.csv) nor a Washington RGB-D Object tree "
        "(<class>/<instance>/*_crop.png)"
    )


# --------------------------------------------------------------- worker side
_WORKER: dict[str, Any] = {}


def init_worker(dictionaries_path: str, resolution_deg: float) -> None:
    """Initialise a feature worker process: one thread, one :class:`FeatureExtractor`.

    One thread per process: the parallelism is the processes themselves.
    """
    import numba
    from threadpoolctl import threadpool_limits

    numba.set_num_threads(1)
    _WORKER["limits"] = threadpool_limits(1)
    _WORKER["extractor"] = FeatureExtractor(
        HMPDictionaries.load(dictionaries_path), resolution_deg=resolution_deg
    )


def worker_extractor() -> FeatureExtractor:
    """The extractor of a process set up by :func:`init_worker`."""
    extractor: FeatureExtractor = _WORKER["extractor"]
    return extractor


def _feature(kind: str, item: tuple[str, str]) -> NDArray[np.float32]:
    extractor = worker_extractor()
    path, _label = item
    if kind == "rgbd":
        crop = read_rgbd_crop(path)
        return extractor.rgbd(crop.rgb, crop.depth, crop.loc)
    return extractor.lidar(read_velodyne_bin(path))


def _feature_rgbd(item: tuple[str, str]) -> NDArray[np.float32]:
    return _feature("rgbd", item)


def _feature_lidar(item: tuple[str, str]) -> NDArray[np.float32]:
    return _feature("lidar", item)


def compute_features(
    folder: DatasetFolder,
    dictionaries: HMPDictionaries,
    out: str | Path,
    *,
    workers: int = 2,
    resolution_deg: float = 0.2,
    progress: Callable[[int], None] | None = None,
) -> Path:
    """Write ``out`` (.npz): ``X`` (n × d float32), ``y`` (labels), ``source`` (files)."""
    out = Path(out)
    n = len(folder)
    if n == 0:
        raise InvalidInputError(f"{folder.path}: no objects")
    probe = FeatureExtractor(dictionaries)
    dim = probe.rgbd_dim if folder.kind == "rgbd" else probe.lidar_dim
    fn = _feature_rgbd if folder.kind == "rgbd" else _feature_lidar
    with tempfile.TemporaryDirectory(dir=out.parent if out.parent.exists() else None) as tmp:
        dict_path = str(Path(tmp) / "dictionaries.npz")
        dictionaries.save(dict_path)
        X = np.lib.format.open_memmap(
            Path(tmp) / "X.npy", mode="w+", dtype=np.float32, shape=(n, dim)
        )
        if workers <= 1:
            init_worker(dict_path, resolution_deg)
            rows = map(fn, folder.items)
            for i, row in enumerate(rows):
                X[i] = row
                if progress:
                    progress(i + 1)
        else:
            ctx = get_context("spawn")
            with ProcessPoolExecutor(
                workers,
                mp_context=ctx,
                initializer=init_worker,
                initargs=(dict_path, resolution_deg),
            ) as pool:
                for i, row in enumerate(pool.map(fn, folder.items, chunksize=4)):
                    X[i] = row
                    if progress:
                        progress(i + 1)
        X.flush()
        labels = np.array([label for _, label in folder.items])
        sources = np.array([path for path, _ in folder.items])
        np.savez(out, X=X, y=labels, source=sources, kind=np.array(folder.kind))
        del X
    return out

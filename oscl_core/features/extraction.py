"""Features for a whole dataset folder, streamed, on worker processes.

A dataset folder is either a Washington RGB-D Object tree
(``<class>/<instance>/*_crop.png`` with its depth, mask and loc siblings), any
other folder holding such crops at some depth (labelled by the dataset's file
names, ``<class>_<instance>_<video>_<frame>_crop.png``), or a folder of KITTI
object crops with an ``index.csv`` (as ``oscl_core.readers`` reads them).
Objects are read one at a time, features are computed in ``workers``
single-threaded processes (two processes beat one process with two threads on
two cores: the numba and BLAS thread pools spin-wait on each other), and rows are
written as they come into a memory-mapped array, so memory stays bounded whatever
the folder's size. With one worker the features are computed in the calling
process, single-threaded too, and the caller's thread settings are restored after.
"""

from __future__ import annotations

import re
import tempfile
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numba
import numpy as np
from numpy.typing import NDArray
from threadpoolctl import threadpool_limits

from ..exceptions import InvalidInputError
from ..readers import (
    iter_kitti_crops,
    read_kitti_crop_index,
    read_rgbd_crop,
    read_velodyne_bin,
)
from .hmp import HMPDictionaries
from .pipeline import FeatureExtractor

__all__ = ["DatasetFolder", "compute_features", "init_worker", "open_folder", "worker_extractor"]


@dataclass(frozen=True)
class DatasetFolder:
    """A dataset folder: its kind (``rgbd`` or ``lidar``) and its objects' descriptors."""

    kind: str
    path: Path
    items: list[tuple[str, str]]  # (file to read, label)
    #: Files left out, with why (an RGB crop without its depth crop).
    skipped: tuple[tuple[str, str], ...] = ()

    def __len__(self) -> int:
        return len(self.items)

    def images(self) -> Iterator[Any]:
        """The raw objects in order (RgbdCrop or LidarCrop), read lazily."""
        if self.kind == "rgbd":
            return (read_rgbd_crop(path, label=label) for path, label in self.items)
        return iter_kitti_crops(self.path)


# The Washington RGB-D Object dataset's names: <class>_<instance>_<video>_<frame>_crop.png,
# where the class may itself hold underscores (cell_phone, food_bag).
_WASHINGTON_NAME = re.compile(r"^(?P<cls>.+?)_\d+_\d+_\d+_crop\.png$")


def _loose_rgbd(p: Path) -> DatasetFolder | None:
    """Crops anywhere below ``p``, labelled by their file names; None if there are none."""
    found = sorted(p.rglob("*_crop.png"))
    if not found:
        return None
    items: list[tuple[str, str]] = []
    skipped: list[tuple[str, str]] = []
    for crop in found:
        depth = crop.with_name(crop.name[: -len("_crop.png")] + "_depthcrop.png")
        if not depth.is_file():
            skipped.append((str(crop), f"no {depth.name} beside it"))
            continue
        m = _WASHINGTON_NAME.match(crop.name)
        items.append((str(crop), m["cls"] if m else crop.parent.name))
    if not items:
        raise InvalidInputError(
            f"{p}: {len(found)} RGB crop(s) (*_crop.png) but none with its depth crop "
            f"(*_depthcrop.png), e.g. {found[0]}"
        )
    return DatasetFolder("rgbd", p, items, tuple(skipped))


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
    loose = _loose_rgbd(p)
    if loose is not None:
        return loose
    raise InvalidInputError(
        f"{p}: neither a KITTI crop folder (index.csv) nor a Washington RGB-D Object tree "
        "(<class>/<instance>/*_crop.png) nor a folder with RGB-D crops (*_crop.png beside "
        "*_depthcrop.png) in it"
    )


# --------------------------------------------------------------- worker side
_WORKER: dict[str, Any] = {}


def init_worker(dictionaries_path: str, resolution_deg: float) -> None:
    """Initialise a feature worker process: one thread, one :class:`FeatureExtractor`.

    One thread per process: the parallelism is the processes themselves. Only for
    processes of our own pools: it changes the thread settings of the process for good
    (:func:`compute_features` scopes them with :func:`_one_thread` instead).
    """
    numba.set_num_threads(1)
    _WORKER["limits"] = threadpool_limits(1)
    _WORKER["extractor"] = FeatureExtractor(
        HMPDictionaries.load(dictionaries_path), resolution_deg=resolution_deg
    )


def worker_extractor() -> FeatureExtractor:
    """The extractor of a process set up by :func:`init_worker`."""
    extractor: FeatureExtractor = _WORKER["extractor"]
    return extractor


@contextmanager
def _one_thread() -> Iterator[None]:
    """numba and BLAS on one thread inside the block, the caller's settings after it.

    numba's count is the calling thread's own; threadpoolctl's limits are the
    process's BLAS pools', restored on exit.
    """
    previous = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        with threadpool_limits(1):
            yield
    finally:
        numba.set_num_threads(previous)


def _feature(extractor: FeatureExtractor, kind: str, item: tuple[str, str]) -> NDArray[np.float32]:
    path, _label = item
    if kind == "rgbd":
        crop = read_rgbd_crop(path)
        return extractor.rgbd(crop.rgb, crop.depth, crop.loc)
    return extractor.lidar(read_velodyne_bin(path))


def _feature_rgbd(item: tuple[str, str]) -> NDArray[np.float32]:
    return _feature(worker_extractor(), "rgbd", item)


def _feature_lidar(item: tuple[str, str]) -> NDArray[np.float32]:
    return _feature(worker_extractor(), "lidar", item)


def compute_features(
    folder: DatasetFolder,
    dictionaries: HMPDictionaries,
    out: str | Path,
    *,
    workers: int = 2,
    resolution_deg: float = 0.2,
    progress: Callable[[int], None] | None = None,
) -> Path:
    """Write ``out`` (.npz): ``X`` (n × d float32), ``y`` (labels), ``source`` (files).

    ``workers`` spawned single-threaded processes compute the rows; with ``workers <= 1``
    this process does, on one numba and BLAS thread for the duration of the call only.
    """
    out = Path(out)
    n = len(folder)
    if n == 0:
        raise InvalidInputError(f"{folder.path}: no objects")
    probe = FeatureExtractor(dictionaries)
    dim = probe.rgbd_dim if folder.kind == "rgbd" else probe.lidar_dim
    with tempfile.TemporaryDirectory(dir=out.parent if out.parent.exists() else None) as tmp:
        dict_path = str(Path(tmp) / "dictionaries.npz")
        dictionaries.save(dict_path)
        X = np.lib.format.open_memmap(
            Path(tmp) / "X.npy", mode="w+", dtype=np.float32, shape=(n, dim)
        )
        if workers <= 1:
            # The dictionaries as a worker has them (the file stores float32).
            extractor = FeatureExtractor(
                HMPDictionaries.load(dict_path), resolution_deg=resolution_deg
            )
            with _one_thread():
                for i, item in enumerate(folder.items):
                    X[i] = _feature(extractor, folder.kind, item)
                    if progress:
                        progress(i + 1)
        else:
            fn = _feature_rgbd if folder.kind == "rgbd" else _feature_lidar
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

"""Server-side HMP features for posted RGB-D crops and point clouds.

Decoding and checking the payload happens in the request's thread (a bad PNG is a
422 before anything is queued); the sparse coding itself runs in spawned,
single-threaded worker processes, so that it never blocks the event loop nor the
writer, and two crops use both cores.
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.connection
import os
import threading
from collections.abc import AsyncIterator, Awaitable, Callable
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from contextlib import asynccontextmanager
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from oscl_core.features.extraction import init_worker, worker_extractor
from oscl_core.features.pipeline import FeatureExtractor

from ..settings import Settings
from .dictionaries import default_dictionaries_path, load_dictionaries

__all__ = ["FeatureService"]


def _exit_with_parent() -> None:
    """End this feature process as soon as the server that started it is gone.

    A pool's worker that has coded a crop does not notice by itself that its parent
    died without shutting the pool down (SIGKILL, the OOM killer): it stayed, idle for
    good with its dictionaries (~300 MiB), and multiprocessing's resource tracker with
    it. The parent's sentinel becomes readable when the parent ends, so a daemon
    thread waits on it (no polling) and ends the process.
    """
    parent = multiprocessing.parent_process()
    if parent is None:
        return

    def watch() -> None:
        multiprocessing.connection.wait([parent.sentinel])
        os._exit(0)

    threading.Thread(target=watch, name="oscl-parent-watch", daemon=True).start()


def _init_worker(dictionaries_path: str, resolution_deg: float) -> None:
    """A feature process: gone with the server, then the core's worker set-up."""
    _exit_with_parent()
    init_worker(dictionaries_path, resolution_deg)


def _rgbd(
    rgb: NDArray[np.uint8], depth: NDArray[np.uint16], loc: tuple[int, int] | None
) -> NDArray[np.float32]:
    return worker_extractor().rgbd(rgb, depth, loc)


def _lidar(points: NDArray[np.float32]) -> NDArray[np.float32]:
    return worker_extractor().lidar(points)


async def _no_wait() -> None:
    return None


@asynccontextmanager
async def _any_order() -> AsyncIterator[Callable[[], Awaitable[None]]]:
    yield _no_wait


class FeatureService:
    """A lazily started pool of feature workers with one set of dictionaries."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self._pool: ProcessPoolExecutor | None = None
        self._lock = threading.Lock()
        self._dims: tuple[int, int] | None = None
        self._path: Path | None = None

    def _dictionaries_path(self) -> Path:
        if self._path is None:
            path, cache = self.settings.dictionaries, self.settings.cache_dir
            d = load_dictionaries(path, cache)
            self._path = path if path else default_dictionaries_path(cache)
            probe = FeatureExtractor(d)
            self._dims = (probe.rgbd_dim, probe.lidar_dim)
        return self._path

    @property
    def dims(self) -> tuple[int, int]:
        """(RGB-D dimension, LiDAR dimension) of the features this server computes."""
        with self._lock:
            self._dictionaries_path()
            assert self._dims is not None
            return self._dims

    def _executor(self) -> ProcessPoolExecutor:
        with self._lock:
            if self._pool is None:
                self._pool = ProcessPoolExecutor(
                    self.settings.feature_processes,
                    mp_context=get_context("spawn"),
                    initializer=_init_worker,
                    initargs=(str(self._dictionaries_path()), self.settings.resolution_deg),
                )
            return self._pool

    def _submit(self, fn: Any, *args: Any) -> Future[NDArray[np.float32]]:
        try:
            return self._executor().submit(fn, *args)
        except BrokenProcessPool:
            # A worker died (killed, out of memory): start a fresh pool and retry once.
            with self._lock:
                if self._pool is not None:
                    self._pool.shutdown(wait=False, cancel_futures=True)
                self._pool = None
            return self._executor().submit(fn, *args)

    def in_order(self, robot: int) -> Any:
        """No wait across requests: objects are inserted as their features are ready."""
        return _any_order()

    def rgbd(
        self, rgb: NDArray[np.uint8], depth: NDArray[np.uint16], loc: tuple[int, int] | None
    ) -> Future[NDArray[np.float32]]:
        return self._submit(_rgbd, rgb, depth, loc)

    def lidar(self, points: NDArray[np.float32]) -> Future[NDArray[np.float32]]:
        return self._submit(_lidar, points)

    def close(self) -> None:
        with self._lock:
            if self._pool is not None:
                self._pool.shutdown(wait=True, cancel_futures=True)
                self._pool = None

"""The extraction process of one ``oscl worker``: jobs in over a pipe, features out.

It runs apart from the worker's AMQP connection so that the worker can keep its
heartbeats while a crop is coded, kill it when a job runs past the time limit (numba's
native loops cannot be interrupted from Python), and tell a crash (the process is
gone) from an input the extractor refuses (a 422). One thread, like the server's own
feature processes.

Dictionaries are loaded once per content: the cache is keyed by the SHA-256 the job
names, so a changed file (a new digest in the jobs) is loaded on its first job and
the previous set serves the jobs still queued with its digest.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import tempfile
import time
from collections import OrderedDict
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numba
import numpy as np
from threadpoolctl import threadpool_limits

from oscl_core.exceptions import OsclError
from oscl_core.features import FeatureExtractor
from oscl_core.hmp import HMPDictionaries

from .protocol import Job, decode_job

__all__ = ["DictionaryCache", "serve_jobs"]

#: Reply statuses (HTTP's meaning): a feature, an object that cannot be one, try later.
OK, REFUSED, UNAVAILABLE = 200, 422, 503


class DictionariesUnavailable(Exception):
    """The job's dictionaries are not readable here, or differ from the job's digest."""


def file_digest(path: str | Path) -> str:
    """SHA-256 of a file's bytes, in hex."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class DictionaryCache:
    """At most ``size`` extractors, one per dictionaries digest (and resolution)."""

    def __init__(self, size: int = 2) -> None:
        self.size = size
        self.loads = 0
        self._items: OrderedDict[tuple[str, float], FeatureExtractor] = OrderedDict()
        self._dir = Path(tempfile.mkdtemp(prefix="oscl-worker-"))

    def get(self, path: str, digest: str, resolution_deg: float) -> FeatureExtractor:
        key = (digest, resolution_deg)
        found = self._items.get(key)
        if found is not None:
            self._items.move_to_end(key)
            return found
        # A private copy: the file may be replaced (renamed over) while it is read.
        copy = self._dir / f"{digest[:32]}.npz"
        try:
            data = Path(path).read_bytes()
        except OSError as exc:
            raise DictionariesUnavailable(f"this worker cannot read {path}: {exc}") from exc
        got = hashlib.sha256(data).hexdigest()
        if got != digest:
            raise DictionariesUnavailable(
                f"{path} on this worker is not the server's dictionaries "
                f"(SHA-256 {got[:12]}…, the job's {digest[:12]}…)"
            )
        copy.write_bytes(data)
        try:
            extractor = FeatureExtractor(HMPDictionaries.load(copy), resolution_deg=resolution_deg)
        finally:
            copy.unlink(missing_ok=True)
        _warm_up(extractor)
        self.loads += 1
        self._items[key] = extractor
        while len(self._items) > self.size:
            self._items.popitem(last=False)
        return extractor


def _warm_up(extractor: FeatureExtractor) -> None:
    """Run both pipelines once on tiny inputs: numba loads its compiled kernels now,
    outside any job's time limit."""
    rng = np.random.default_rng(0)
    points = rng.uniform([8, -1, -1], [9, 1, 1], size=(200, 3)).astype(np.float32)
    rgb = rng.integers(1, 255, size=(24, 24, 3), dtype=np.uint8)
    depth = rng.integers(600, 900, size=(24, 24)).astype(np.uint16)
    with contextlib.suppress(OsclError):
        extractor.lidar(points)
    with contextlib.suppress(OsclError):
        extractor.rgbd(rgb, depth, None)


def _prepare(
    cache: DictionaryCache, body: bytes, headers: dict[str, Any]
) -> tuple[int, Any] | tuple[FeatureExtractor, Job]:
    """The job and its extractor, or (status, message) if it cannot run here."""
    try:
        job = decode_job(body, headers)
    except ValueError as exc:
        return REFUSED, f"a malformed job: {exc}"
    try:
        return cache.get(job.dictionaries, job.digest, job.resolution_deg), job
    except (DictionariesUnavailable, OsclError) as exc:
        return UNAVAILABLE, str(exc)


def _extract(fx: FeatureExtractor, job: Job) -> tuple[int, Any]:
    try:
        if job.kind == "rgbd":
            x = fx.rgbd(job.arrays["rgb"], job.arrays["depth"], job.loc)
        else:
            x = fx.lidar(job.arrays["points"])
    except OsclError as exc:
        return REFUSED, str(exc)
    except MemoryError:
        raise  # a crash: the process ends and the job goes back once
    except Exception as exc:  # the same input fails the same way on any worker
        return REFUSED, f"feature extraction failed: {type(exc).__name__}: {exc}"
    return OK, np.ascontiguousarray(x, dtype="<f4").tobytes()


def serve_jobs(conn: Connection) -> None:
    """The process's loop: ``(body, headers)`` in; ``("started",)`` once the dictionaries
    are loaded (the time limit runs from there), then ``("done", status, bytes or
    message, dictionary loads so far, milliseconds of extraction)``.

    Ends when the worker closes its end of the pipe (or dies).
    """
    numba.set_num_threads(1)
    limits = threadpool_limits(1)  # noqa: F841 - kept for the process's life
    cache = DictionaryCache()
    conn.send(("ready", os.getpid()))
    while True:
        try:
            body, headers = conn.recv()
        except (EOFError, OSError):
            return
        prepared = _prepare(cache, body, headers)
        if isinstance(prepared[0], int):
            conn.send(("done", prepared[0], prepared[1], cache.loads, 0.0))
            continue
        fx, job = prepared
        conn.send(("started",))
        t0 = time.perf_counter()
        status, payload = _extract(fx, job)
        conn.send(("done", status, payload, cache.loads, 1e3 * (time.perf_counter() - t0)))

"""The extraction process of one ``oscl worker``: jobs in over a pipe, features out.

It runs apart from the worker's AMQP connection so that the worker can keep its
heartbeats while a crop is coded, kill it when a job runs past the time limit (numba's
native loops cannot be interrupted from Python), and tell a crash (the process is
gone) from an input the extractor refuses (a 422). One thread, like the server's own
feature processes.

Dictionaries are loaded once per content: the cache is keyed by the SHA-256 the job
names, so a changed file (a new digest in the jobs) is loaded on its first job and
the previous set serves the jobs still queued with its digest.

A job names the server's dictionaries by their digest; its path is a hint, right only
where the workers share the server's files. A set is looked for by content, in this
order: the worker's own sets (``oscl worker --dictionaries``, the default set; hashed
once at start), ``<store>/<digest>.npz`` (a folder an operator fills with the servers'
files, ``<cache_dir>/dictionaries``), then the job's path. Where none has the digest,
the job is answered with a 500 that names the digest and where it was looked for
(:data:`MISMATCH`): the same job fails the same way on this worker, so it is not given
back to the queue, and the robot's post fails at once instead of being retried.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import tempfile
import time
from collections import OrderedDict
from collections.abc import Mapping
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numba
import numpy as np
from threadpoolctl import threadpool_limits

from oscl_core.exceptions import OsclError
from oscl_core.features.hmp import HMPDictionaries
from oscl_core.features.pipeline import FeatureExtractor

from .protocol import Crop, decode_job

__all__ = ["DictionaryCache", "own_dictionaries", "serve_jobs"]

#: Reply statuses (HTTP's meaning): a feature, an object that cannot be one, try later,
#: this worker has not the server's dictionaries (no retry helps: an operator must act).
OK, REFUSED, UNAVAILABLE, MISMATCH = 200, 422, 503, 500


class DictionariesUnavailable(Exception):
    """No set this worker can read has the job's digest (the server's dictionaries)."""


def file_digest(path: str | Path) -> str:
    """SHA-256 of a file's bytes, in hex."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def own_dictionaries(paths: list[Path]) -> dict[str, str]:
    """``digest → path`` of a worker's own sets, each hashed once (a missing file is left out)."""
    own: dict[str, str] = {}
    for path in paths:
        with contextlib.suppress(OSError):
            own.setdefault(file_digest(path), str(path))
    return own


class DictionaryCache:
    """At most ``size`` extractors, one per dictionaries digest (and resolution).

    ``own``: the worker's own sets (``digest → path``); ``store``: a folder of sets named
    ``<digest>.npz``. Both are looked in before the path a job names.
    """

    def __init__(
        self, size: int = 2, own: Mapping[str, str] | None = None, store: Path | None = None
    ) -> None:
        self.size = size
        self.loads = 0
        self.own = dict(own or {})
        self.store = store
        self._items: OrderedDict[tuple[str, float], FeatureExtractor] = OrderedDict()
        self._dir = Path(tempfile.mkdtemp(prefix="oscl-worker-"))

    def _find(self, path: str, digest: str) -> bytes:
        """The bytes of a set whose SHA-256 is ``digest``, read where it may be."""
        places = [self.own.get(digest)]
        if self.store is not None:
            places.append(str(self.store / f"{digest}.npz"))
        places.append(path or None)
        tried: list[str] = []
        for place in dict.fromkeys(p for p in places if p):
            try:
                data = Path(place).read_bytes()
            except FileNotFoundError:
                if place == path:
                    tried.append(f"this worker cannot read {place}: no such file")
                continue
            except OSError as exc:
                tried.append(f"this worker cannot read {place}: {exc}")
                continue
            got = hashlib.sha256(data).hexdigest()
            if got == digest:
                return data
            tried.append(
                f"{place} on this worker is not the server's dictionaries (SHA-256 {got[:12]}…)"
            )
        mine = ", ".join(f"{p} ({d[:12]}…)" for d, p in self.own.items()) or "none"
        where = (
            f"; or copy the server's file to {self.store / f'{digest}.npz'}" if self.store else ""
        )
        raise DictionariesUnavailable(
            f"this worker has not the server's dictionaries (SHA-256 {digest[:12]}…): "
            f"{'; '.join(tried) or 'not found'}. Its own sets: {mine}. Start it with "
            f"--dictionaries naming a copy of the server's file{where}"
        )

    def has(self, digest: str, resolution_deg: float) -> bool:
        """Whether the extractor of that set is loaded already."""
        return (digest, resolution_deg) in self._items

    def get(self, path: str, digest: str, resolution_deg: float) -> FeatureExtractor:
        key = (digest, resolution_deg)
        found = self._items.get(key)
        if found is not None:
            self._items.move_to_end(key)
            return found
        data = self._find(path, digest)
        # A private copy: the file may be replaced (renamed over) while it is read.
        copy = self._dir / f"{digest[:32]}.npz"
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


def _extract(fx: FeatureExtractor, crop: Crop) -> tuple[int, Any]:
    try:
        if crop.kind == "rgbd":
            x = fx.rgbd(crop.arrays["rgb"], crop.arrays["depth"], crop.loc)
        else:
            x = fx.lidar(crop.arrays["points"])
    except OsclError as exc:
        return REFUSED, str(exc)
    except MemoryError:
        raise  # a crash: the process ends and the job goes back once
    except Exception as exc:  # the same input fails the same way on any worker
        return REFUSED, f"feature extraction failed: {type(exc).__name__}: {exc}"
    return OK, np.ascontiguousarray(x, dtype="<f4").tobytes()


def _run_job(
    conn: Connection, cache: DictionaryCache, body: bytes, headers: dict[str, Any]
) -> None:
    """One job: ``("loading",)`` and ``("loaded",)`` around the load of a set of
    dictionaries (that is not the job's time), then ``("job", status, message, loads)``
    if the job cannot run here, or per crop, as each is done, ``("crop", status, bytes
    or message, loads, ms, (received, started, ended))``: the last three are the wall
    clock (``time.time()``) when the job came down the pipe and the crop's extraction
    began and ended, which the reply carries for the broker's overhead breakdown."""
    received = time.time()
    try:
        job = decode_job(body, headers)
    except ValueError as exc:
        conn.send(("job", REFUSED, f"a malformed job: {exc}", cache.loads))
        return
    loading = not cache.has(job.digest, job.resolution_deg)
    if loading:
        conn.send(("loading",))
    try:
        fx = cache.get(job.dictionaries, job.digest, job.resolution_deg)
    except DictionariesUnavailable as exc:
        conn.send(("job", MISMATCH, str(exc), cache.loads))
        return
    except OsclError as exc:
        conn.send(("job", UNAVAILABLE, str(exc), cache.loads))
        return
    if loading:
        conn.send(("loaded",))  # the time limit runs from here
    for crop in job.crops:
        started, t0 = time.time(), time.perf_counter()
        status, payload = _extract(fx, crop)
        ms = 1e3 * (time.perf_counter() - t0)
        conn.send(("crop", status, payload, cache.loads, ms, (received, started, time.time())))


def serve_jobs(
    conn: Connection, own: Mapping[str, str] | None = None, store: Path | None = None
) -> None:
    """The process's loop: ``(body, headers)`` of a job in, its answers out (``_run_job``).

    ``own`` and ``store``: where the worker's own sets are (:class:`DictionaryCache`).
    Ends when the worker closes its end of the pipe (or dies).
    """
    numba.set_num_threads(1)
    limits = threadpool_limits(1)  # noqa: F841 - kept for the process's life
    cache = DictionaryCache(own=own, store=store)
    conn.send(("ready", os.getpid()))
    while True:
        try:
            body, headers = conn.recv()
        except (EOFError, OSError):
            return
        _run_job(conn, cache, body, headers)

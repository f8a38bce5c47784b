"""What the service and ``oscl worker`` say to each other over RabbitMQ.

A **job** goes to the durable quorum queue ``Settings.broker_queue`` on the default
exchange, persistent, with ``reply_to`` (the posting server's exclusive reply queue),
``correlation_id`` (the job's id) and an ``expiration`` (the server's reply timeout:
a job nobody waits for any more is dropped). It carries one or more **crops** (at most
:data:`MAX_CROPS`: the server groups the crops that wait to be queued, so that a busy
server pays the broker's round trip once for several of them). Its headers name the
dictionaries (``digest``: the SHA-256 of the file's bytes, which identifies them;
``dictionaries``: the server's path, a hint for workers that share it),
``resolution_deg`` and ``crops``: a JSON list with, per crop, its id, its kind
(``rgbd`` or ``lidar``) and its arrays as ``[name, dtype, shape]`` (``rgb``, ``depth``
and ``loc``, or ``points``). The body is the arrays' raw bytes, one after the other in
that order: no pickles, no archive to parse, and only the dtypes in :data:`DTYPES`.

A **reply** per crop goes to ``reply_to`` with the crop's id as ``correlation_id``:
header ``status`` 200 and the float32 feature as the body (with ``extract_ms``, the
crop's extraction, and ``job_extract_ms``, the extraction of its job's crops up to and
including it), or 422 (this object cannot be turned into a feature: its message in
``error``), 500 (this worker has no dictionaries with the job's digest: it will fail the
same way until an operator acts) or 503 (this worker cannot serve it now).

The queue is declared with ``x-delivery-limit: 1``: RabbitMQ delivers a job at most
twice (a worker that dies, or gives the job back after its extraction process
crashed or ran past the time limit, returns it to the queue), then dead-letters it
to ``<queue>.dead``. There a worker splits a job of several crops into one job per
crop, queued again (:func:`split_job`), so that one poison crop does not fail its
neighbours; a job of one crop is answered with a 422. So a poison crop costs at most
four crashes, never an endless loop, whoever crashed on it.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "DTYPES",
    "MAX_CROPS",
    "Crop",
    "Job",
    "crop_ids",
    "dead_queue",
    "decode_job",
    "encode_job",
    "job_queue_arguments",
    "split_job",
]

#: Deliveries of a job after the first before it is dead-lettered (so: two in all).
REDELIVERIES = 1
#: The most crops in one job.
MAX_CROPS = 8
#: The dtypes a job's arrays may have (little-endian, as ``numpy.dtype.str`` spells them).
DTYPES = frozenset({"|u1", "<u2", "<f4", "<f8", "<i8"})
_NEEDS = {"rgbd": ("rgb", "depth"), "lidar": ("points",)}


def dead_queue(queue: str) -> str:
    """The queue that holds the jobs of ``queue`` that crashed workers twice."""
    return f"{queue}.dead"


def job_queue_arguments(queue: str) -> dict[str, Any]:
    """The job queue's arguments; every declarer must use the same (RabbitMQ checks)."""
    return {
        "x-queue-type": "quorum",
        "x-delivery-limit": REDELIVERIES,
        "x-dead-letter-exchange": "",
        "x-dead-letter-routing-key": dead_queue(queue),
    }


@dataclass
class Crop:
    """One object's input in a job."""

    ident: str
    kind: str
    arrays: dict[str, NDArray[Any]]

    @property
    def loc(self) -> tuple[int, int] | None:
        loc = self.arrays.get("loc")
        if loc is None or loc.size == 0:
            return None
        return int(loc[0]), int(loc[1])


@dataclass
class Job:
    """A decoded job: what to extract and with which dictionaries."""

    dictionaries: str
    digest: str
    resolution_deg: float
    crops: list[Crop]


def encode_job(
    crops: Sequence[tuple[str, str, Mapping[str, NDArray[Any]]]],
    dictionaries: str,
    digest: str,
    resolution: float,
) -> tuple[bytes, dict[str, Any]]:
    """(body, headers) of a job of ``(id, kind, arrays)`` crops."""
    manifest: list[dict[str, Any]] = []
    parts: list[bytes] = []
    for ident, kind, arrays in crops:
        described = []
        for name, array in arrays.items():
            a = np.ascontiguousarray(array, dtype=np.dtype(array.dtype).newbyteorder("<"))
            if a.dtype.str not in DTYPES:
                raise ValueError(f"a job cannot carry {name} as {a.dtype.str}")
            described.append([name, a.dtype.str, list(a.shape)])
            parts.append(a.tobytes())
        manifest.append({"id": ident, "kind": kind, "arrays": described})
    headers = {
        "dictionaries": dictionaries,
        "digest": digest,
        "resolution_deg": resolution,
        "crops": json.dumps(manifest, separators=(",", ":")),
    }
    return b"".join(parts), headers


def _manifest(headers: Mapping[str, Any]) -> list[Any]:
    raw = headers.get("crops")
    if isinstance(raw, bytes | bytearray):
        raw = raw.decode(errors="replace")
    if not isinstance(raw, str):
        raise ValueError("a job without its crops header")
    try:
        manifest = json.loads(raw)
    except ValueError as exc:
        raise ValueError(f"the job's crops header is not JSON: {exc}") from exc
    if not isinstance(manifest, list) or not manifest:
        raise ValueError("the job's crops header is not a list of crops")
    return manifest


def crop_ids(headers: Mapping[str, Any]) -> list[str]:
    """The ids of a job's crops (the replies' ``correlation_id``); ``ValueError`` if the
    header cannot be read at all (then nobody can be answered)."""
    ids = []
    for entry in _manifest(headers):
        ident = entry.get("id") if isinstance(entry, dict) else None
        if not isinstance(ident, str) or not ident:
            raise ValueError("a crop without an id in the job's crops header")
        ids.append(ident)
    return ids


def _layout(entry: Any, at: str) -> list[tuple[str, np.dtype[Any], tuple[int, ...], int]]:
    """``(name, dtype, shape, bytes)`` of a crop's arrays, checked."""
    kind = entry.get("kind")
    if kind not in _NEEDS:
        raise ValueError(f"{at}unknown crop kind {kind!r}")
    arrays = entry.get("arrays")
    if not isinstance(arrays, list):
        raise ValueError(f"{at}no list of arrays")
    out = []
    for item in arrays:
        if not (isinstance(item, list) and len(item) == 3):
            raise ValueError(f"{at}an array is not [name, dtype, shape]")
        name, dtype, shape = item
        if not isinstance(name, str) or dtype not in DTYPES:
            raise ValueError(f"{at}array {name!r} has the dtype {dtype!r}")
        if not (
            isinstance(shape, list)
            and len(shape) <= 3
            and all(isinstance(n, int) and 0 <= n < 2**31 for n in shape)
        ):
            raise ValueError(f"{at}array {name!r} has the shape {shape!r}")
        dt = np.dtype(dtype)
        out.append((name, dt, tuple(shape), math.prod(shape) * dt.itemsize))
    missing = [n for n in _NEEDS[kind] if n not in {o[0] for o in out}]
    if missing:
        raise ValueError(f"{at}a {kind} crop without {', '.join(missing)}")
    return out


def decode_job(body: bytes, headers: Mapping[str, Any]) -> Job:
    """The job of a message; ``ValueError`` naming what is wrong with it."""
    manifest = _manifest(headers)
    crops: list[Crop] = []
    offset = 0
    for i, entry in enumerate(manifest):
        at = f"crop {i}: "
        if not isinstance(entry, dict) or not isinstance(entry.get("id"), str):
            raise ValueError(f"{at}not a crop with an id")
        arrays: dict[str, NDArray[Any]] = {}
        for name, dt, shape, size in _layout(entry, at):
            if offset + size > len(body):
                raise ValueError(f"{at}the body ends inside array {name!r}")
            chunk = np.frombuffer(body, dtype=dt, count=size // dt.itemsize, offset=offset)
            arrays[name] = chunk.reshape(shape).copy()
            offset += size
        crops.append(Crop(entry["id"], entry["kind"], arrays))
    if offset != len(body):
        raise ValueError(f"the job's body has {len(body) - offset} bytes beyond its arrays")
    return Job(
        dictionaries=str(headers.get("dictionaries", "")),
        digest=str(headers.get("digest", "")),
        resolution_deg=float(headers.get("resolution_deg", 0.2)),
        crops=crops,
    )


def split_job(body: bytes, headers: Mapping[str, Any]) -> list[tuple[bytes, dict[str, Any]]]:
    """A job of several crops as one job per crop, (body, headers) each, the bytes as
    they were; ``ValueError`` if the job cannot be read."""
    manifest = _manifest(headers)
    keep = {k: headers[k] for k in ("dictionaries", "digest", "resolution_deg") if k in headers}
    out = []
    offset = 0
    for i, entry in enumerate(manifest):
        if not isinstance(entry, dict):
            raise ValueError(f"crop {i}: not a crop")
        size = sum(s for *_, s in _layout(entry, f"crop {i}: "))
        part = body[offset : offset + size]
        offset += size
        out.append((part, {**keep, "crops": json.dumps([entry], separators=(",", ":"))}))
    if offset != len(body):
        raise ValueError("the job's body does not match its crops")
    return out

"""What the service and ``oscl worker`` say to each other over RabbitMQ.

A **job** goes to the durable quorum queue ``Settings.broker_queue`` on the default
exchange, persistent, with ``reply_to`` (the posting server's exclusive reply queue),
``correlation_id`` (the job's id) and an ``expiration`` (the server's reply timeout:
a job nobody waits for any more is dropped). Its headers name the kind (``rgbd`` or
``lidar``), the dictionaries (``digest``: the SHA-256 of the file's bytes, which
identifies them; ``dictionaries``: the server's path, a hint for workers that share
it) and ``resolution_deg``; its body is an ``.npz`` without pickles (``rgb``,
``depth`` and ``loc``, or ``points``).

A **reply** goes to ``reply_to`` with the job's ``correlation_id``: header ``status``
200 and the float32 feature as the body, or 422 (this object cannot be turned into a
feature: its message in ``error``), 500 (this worker has no dictionaries with the job's
digest: it will fail the same way until an operator acts) or 503 (this worker cannot
serve it now).

The queue is declared with ``x-delivery-limit: 1``: RabbitMQ delivers a job at most
twice (a worker that dies, or gives the job back after its extraction process
crashed or ran past the time limit, returns it to the queue), then dead-letters it
to ``<queue>.dead``, where any worker answers it with a 422. So a poison job costs
two crashes, never an endless loop, whoever crashed on it.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "Job",
    "dead_queue",
    "decode_job",
    "encode_job",
    "job_queue_arguments",
]

#: Deliveries of a job after the first before it is dead-lettered (so: two in all).
REDELIVERIES = 1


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
class Job:
    """A decoded job: what to extract and with which dictionaries."""

    kind: str
    dictionaries: str
    digest: str
    resolution_deg: float
    arrays: dict[str, NDArray[Any]]

    @property
    def loc(self) -> tuple[int, int] | None:
        loc = self.arrays.get("loc")
        if loc is None or loc.size == 0:
            return None
        return int(loc[0]), int(loc[1])


def encode_job(
    kind: str, arrays: dict[str, NDArray[Any]], dictionaries: str, digest: str, resolution: float
) -> tuple[bytes, dict[str, Any]]:
    """(body, headers) of a job."""
    buf = io.BytesIO()
    np.savez(buf, allow_pickle=False, **arrays)
    headers = {
        "kind": kind,
        "dictionaries": dictionaries,
        "digest": digest,
        "resolution_deg": resolution,
    }
    return buf.getvalue(), headers


def decode_job(body: bytes, headers: dict[str, Any]) -> Job:
    """The job of a message; ``ValueError`` naming what is wrong with it."""
    kind = headers.get("kind")
    if kind not in ("rgbd", "lidar"):
        raise ValueError(f"unknown job kind {kind!r}")
    try:
        with np.load(io.BytesIO(body), allow_pickle=False) as z:
            arrays = {name: z[name] for name in z.files}
    except (OSError, ValueError) as exc:
        raise ValueError(f"the job's body is not an .npz without pickles: {exc}") from exc
    need = ("rgb", "depth") if kind == "rgbd" else ("points",)
    missing = [n for n in need if n not in arrays]
    if missing:
        raise ValueError(f"a {kind} job without {', '.join(missing)}")
    return Job(
        kind=str(kind),
        dictionaries=str(headers.get("dictionaries", "")),
        digest=str(headers.get("digest", "")),
        resolution_deg=float(headers.get("resolution_deg", 0.2)),
        arrays=arrays,
    )

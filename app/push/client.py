"""``push_dataset``: a dataset streamed to a running server in order, counted as it answers.

Requests are strictly sequential: the clusterer's result depends on insertion
order, and two requests in flight on two connections may reach the server in
either order. What overlaps with a request in flight is the reading and encoding
of the next batches (:mod:`app.push.payloads`), on a background thread.
"""

from __future__ import annotations

import queue
import sys
import threading
import time
from collections.abc import Callable, Generator, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx

from oscl_core.exceptions import InvalidInputError

from .payloads import open_dataset, to_requests, with_fields
from .transport import Sender

__all__ = ["MAX_BATCH", "PushSummary", "format_summary", "push_dataset"]

MAX_BATCH = 256
"""The server's largest ``/objects/batch`` request."""

# Batches read and encoded ahead of the request in flight; bounds memory.
_PREFETCH = 2


@dataclass(frozen=True)
class PushSummary:
    """What a push did, counted from the server's acknowledgements.

    Attributes
    ----------
    kind
        ``features``, ``rgbd`` or ``lidar``.
    stream
        The stream the objects went to.
    sent
        Objects acknowledged (201) by the server.
    centers
        Of those, objects that became a cluster center.
    queries
        Label queries raised by these objects (``query_id`` set).
    labelled
        Objects whose label was already known at acknowledgement
        (``label_source`` ``human`` or ``propagated``).
    requests
        HTTP requests that got a 201.
    retries
        Requests sent again after a 5xx or a connection failure.
    elapsed_s
        Wall time from the first read to the last acknowledgement.
    """

    kind: str
    stream: str
    sent: int
    centers: int
    queries: int
    labelled: int
    requests: int
    retries: int
    elapsed_s: float

    @property
    def objects_per_s(self) -> float:
        """Acknowledged objects per second of wall time (0 for an empty push)."""
        return self.sent / self.elapsed_s if self.elapsed_s > 0 else 0.0


def format_summary(summary: PushSummary) -> str:
    """One line of text for a :class:`PushSummary`, as ``oscl push`` prints it.

    >>> format_summary(PushSummary("features", "default", 10, 4, 4, 6, 1, 0, 2.0))
    'pushed 10 features objects to stream default in 1 request: 4 centers, 4 label queries, 6 labelled at acknowledgement (60.0%), 2.00 s (5.0 objects/s)'
    """  # noqa: E501
    s = summary
    share = f" ({s.labelled / s.sent:.1%})" if s.sent else ""
    retries = f", {s.retries} retried" if s.retries else ""
    plural = "" if s.requests == 1 else "s"
    return (
        f"pushed {s.sent} {s.kind} objects to stream {s.stream} in {s.requests} request{plural}"
        f"{retries}: {s.centers} centers, {s.queries} label queries, {s.labelled} labelled at "
        f"acknowledgement{share}, {s.elapsed_s:.2f} s ({s.objects_per_s:.1f} objects/s)"
    )


_DONE = object()


def _prefetch(source: Iterator[Any], depth: int) -> Generator[Any, None, None]:
    """``source``'s items in order, produced ``depth`` ahead on a daemon thread.

    An exception raised by ``source`` is re-raised here, at its place in the
    sequence. Closing the returned generator stops the thread.
    """
    q: queue.Queue[tuple[bool, Any]] = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def put(entry: tuple[bool, Any]) -> bool:
        while not stop.is_set():
            try:
                q.put(entry, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        try:
            for item in source:
                if not put((True, item)):
                    return
            put((True, _DONE))
        except BaseException as exc:  # handed to the consumer, raised there
            put((False, exc))

    thread = threading.Thread(target=produce, name="oscl-push-reader", daemon=True)
    thread.start()
    try:
        while True:
            ok, value = q.get()
            if not ok:
                raise value
            if value is _DONE:
                return
            yield value
    finally:
        stop.set()
        thread.join()


def _base_url(url: str) -> str:
    base = url.strip().rstrip("/")
    # A robot's config may hold the API root rather than the server's address.
    if base.endswith("/api/v1"):
        base = base[: -len("/api/v1")]
    if not base.startswith(("http://", "https://")):
        raise InvalidInputError(f"--url must start with http:// or https://, got {url!r}")
    return base


def push_dataset(
    url: str,
    api_key: str,
    path: str | Path,
    *,
    stream: str = "default",
    batch: int = 32,
    limit: int | None = None,
    timeout: float = 60.0,
    progress: bool = True,
    transport: httpx.BaseTransport | None = None,
    sleep: Callable[[float], None] = time.sleep,
    notice: Callable[[str], None] | None = None,
) -> PushSummary:
    """Stream a dataset to the server at ``url`` in order and count what it answered.

    Parameters
    ----------
    url
        The server's base address, e.g. ``http://127.0.0.1:8000``.
    api_key
        A robot key (``oscl keys add``), sent as ``X-API-Key``.
    path
        An ``.npz`` (``X``, ``y``), a Washington RGB-D Object tree or a KITTI
        crop folder (see :func:`iter_payloads`).
    stream
        Stream name on the server.
    batch
        Objects per request, 1 to :data:`MAX_BATCH`; 1 posts to
        ``/api/v1/objects``, more to ``/api/v1/objects/batch``.
    limit
        Push only the first ``limit`` objects.
    timeout
        Seconds to wait for each answer.
    progress
        Show a tqdm bar on stderr when stderr is a terminal.
    transport, sleep
        For tests: an ``httpx.MockTransport`` and a fake sleep for the backoff.
    notice
        Gets a line of text for each retry (what failed, the wait, n of N) and
        each file of a folder left out (an RGB crop without its depth crop).

    Returns
    -------
    PushSummary

    Raises
    ------
    PushError
        The server could not be reached, refused the key or refused an object
        (the message names it), or answered something unexpected.
    InvalidInputError
        A bad argument or dataset path; :class:`MalformedFileError` for a crop
        that cannot be read, when the stream reaches it.
    """
    if not 1 <= batch <= MAX_BATCH:
        raise InvalidInputError(f"batch must be between 1 and {MAX_BATCH}, got {batch}")
    if not timeout > 0:
        raise InvalidInputError(f"timeout must be positive, got {timeout}")
    if not api_key:
        raise InvalidInputError("an API key is needed (--api-key or $OSCL_API_KEY)")
    base = _base_url(url)
    t0 = time.perf_counter()
    kind, total, items = open_dataset(Path(path), limit, notice)
    centers = queries = labelled = requests = 0
    client = httpx.Client(
        base_url=base,
        headers={"X-API-Key": api_key, "User-Agent": "oscl-push"},
        timeout=httpx.Timeout(timeout, connect=min(timeout, 10.0)),
        transport=transport,
    )
    bar = _bar(total, kind, progress)
    sender = Sender(client, base, sleep, notice)
    batches = _prefetch(to_requests(with_fields(items, stream), batch), _PREFETCH)
    try:
        for request in batches:
            for ack in sender.post(request):
                centers += ack.get("role") == "center"
                queries += ack.get("query_id") is not None
                labelled += ack.get("label_source") in ("human", "propagated")
            requests += 1
            if bar is not None:
                bar.update(len(request.items))
    finally:
        batches.close()
        client.close()
        if bar is not None:
            bar.close()
    return PushSummary(
        kind=kind,
        stream=stream,
        sent=sender.acknowledged,
        centers=centers,
        queries=queries,
        labelled=labelled,
        requests=requests,
        retries=sender.retries,
        elapsed_s=time.perf_counter() - t0,
    )


def _bar(total: int, kind: str, enabled: bool) -> Any:
    if not enabled or not sys.stderr.isatty():
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=f"push ({kind})", unit="obj", dynamic_ncols=True, file=sys.stderr)

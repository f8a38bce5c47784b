"""``oscl push``: stream a dataset to a running server, as a robot would.

A dataset is an ``.npz`` of feature vectors (``X``, ``y``), a Washington RGB-D
Object tree (or any folder with such crops below it, such as the shipped samples:
an RGB crop without its depth crop is skipped and said so) or a folder of KITTI
object crops with an ``index.csv`` (README.md,
"Features from RGB-D and LiDAR crops"); each object becomes one ``ObjectCreate``
payload (``features``, ``rgb`` + ``depth`` PNGs, or ``points_f32``) carrying its
ground truth and a ``source_ref`` the robot can recognise it by. Objects are read
lazily and posted in batches (``POST /api/v1/objects/batch``; one at a time with
``batch=1``).

Requests are strictly sequential: the clusterer's result depends on insertion
order, and two requests in flight on two connections may reach the server in
either order. What overlaps with a request in flight is the reading and
encoding of the next batches, on a background thread.

A 503, a 502/504 from a proxy and a connection that failed before an answer
are retried with exponential backoff; any other error stops the push with a
:class:`PushError` that names the object (stream index and ``source_ref``) and
how many objects the server had acknowledged before it.

Example
-------
A server that makes every object a center and asks about it:

>>> import httpx, numpy as np, tempfile
>>> def server(request: httpx.Request) -> httpx.Response:
...     objs = json.loads(request.content)["objects"]
...     data = [{"id": i, "role": "center", "label": None, "label_source": "pending",
...              "query_id": i} for i, _ in enumerate(objs)]
...     return httpx.Response(201, json={"data": data, "count": len(data)})
>>> with tempfile.TemporaryDirectory() as tmp:
...     np.savez(f"{tmp}/s.npz", X=np.eye(3), y=np.array(["a", "b", "c"]))
...     s = push_dataset("http://oscl", "key", f"{tmp}/s.npz", progress=False,
...                      transport=httpx.MockTransport(server))
>>> (s.sent, s.centers, s.queries, s.labelled, s.requests)
(3, 3, 3, 0, 1)
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import io
import itertools
import json
import os
import queue
import re
import sys
import threading
import time
from collections.abc import Callable, Generator, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from numpy.typing import NDArray
from PIL import Image

from oscl_core.exceptions import InvalidInputError, OsclError

__all__ = [
    "MAX_BATCH",
    "PushError",
    "PushSummary",
    "add_push_arguments",
    "format_summary",
    "iter_payloads",
    "push_dataset",
    "run_push",
]

MAX_BATCH = 256
"""The server's largest ``/objects/batch`` request."""

API_KEY_ENV = "OSCL_API_KEY"

# Waits before the 1st, 2nd, … retry of one request (seconds): about 30 s in all,
# long enough to ride out a server restart, short enough to fail visibly.
_BACKOFF_S = (0.5, 1.0, 2.0, 4.0, 8.0, 15.0)
_RETRY_STATUS = frozenset({502, 503, 504})
# Failures where the request most likely never reached the server's handler. A
# read *timeout* is not among them: the server may still be storing the batch,
# and posting it again would insert its objects twice.
_RETRY_ERRORS: tuple[type[Exception], ...] = (
    httpx.ConnectError,
    httpx.ConnectTimeout,
    httpx.PoolTimeout,
    httpx.WriteTimeout,
    httpx.WriteError,
    httpx.ReadError,
    httpx.RemoteProtocolError,
)
# Batches read and encoded ahead of the request in flight; bounds memory.
_PREFETCH = 2
# "objects[3]", "objects.3", "object 3", "object #3", "index 3": how a message may name it.
_INDEX_IN_DETAIL = re.compile(r"\b(?:objects?\s*(?:\[|\.|#|index)?|index)\s*(\d+)", re.I)


class PushError(Exception):
    """A push that stopped: the message says why, and which object it stopped at.

    Attributes
    ----------
    acknowledged
        Objects the server acknowledged before the failure; they are stored,
        so a resumed push should start after them.
    status
        The HTTP status of the refusal, or None for a connection failure.
    """

    def __init__(self, message: str, *, acknowledged: int = 0, status: int | None = None) -> None:
        super().__init__(message)
        self.acknowledged = acknowledged
        self.status = status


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


# --------------------------------------------------------------------------- payloads


@dataclass(frozen=True)
class _Item:
    """One object ready to post: its stream index, its ``source_ref`` and its payload."""

    index: int
    ref: str | None
    payload: dict[str, Any]


def _png_b64(image: Image.Image) -> str:
    buf = io.BytesIO()
    image.save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _rgbd_payload(
    rgb: NDArray[np.uint8],
    depth: NDArray[np.uint16],
    mask: NDArray[np.bool_] | None,
    loc: tuple[int, int] | None,
) -> dict[str, Any]:
    # Modes follow from dtype and shape (Pillow refuses some explicit ones for some
    # dtypes): H × W × 3 uint8 is RGB, H × W uint8 is L, little-endian uint16 is
    # I;16, which PNG stores as 16-bit greyscale, so millimetres are kept exactly.
    payload: dict[str, Any] = {
        "rgb": _png_b64(Image.fromarray(np.ascontiguousarray(rgb, dtype=np.uint8))),
        "depth": _png_b64(Image.fromarray(np.ascontiguousarray(depth, dtype="<u2"))),
    }
    if mask is not None:
        payload["mask"] = _png_b64(Image.fromarray(np.where(mask, 255, 0).astype(np.uint8)))
    if loc is not None:
        payload["loc"] = [int(loc[0]), int(loc[1])]
    return payload


def _points_payload(points: NDArray[np.floating[Any]]) -> dict[str, Any]:
    # float32 bytes: exact, a third of the JSON size, and no number parsing on the server
    pts = np.ascontiguousarray(points, dtype="<f4")
    return {
        "points_f32": base64.b64encode(pts.tobytes()).decode("ascii"),
        "point_fields": int(pts.shape[1]),
    }


def _features_items(path: Path) -> tuple[int, Iterator[tuple[str | None, str, dict[str, Any]]]]:
    from oscl_core.datasets import load_dataset

    # dtype=None keeps the file's precision: float64 vectors are sent as float64.
    data = load_dataset(path, dtype=None)
    refs: list[str | None] = [None] * len(data)
    # `oscl features` also stores where each row came from: the crop's file name
    # is what the folder form sends as source_ref, so the two forms agree.
    with np.load(path, allow_pickle=False) as z:
        if "source" in z.files and z["source"].shape == (len(data),):
            refs = [Path(str(s)).name for s in z["source"]]

    def items() -> Iterator[tuple[str | None, str, dict[str, Any]]]:
        for x, y, ref in zip(data.X, data.y, refs, strict=True):
            yield ref, str(y), {"features": x.tolist()}

    return len(data), items()


def _folder_items(
    path: Path, notice: Callable[[str], None] | None = None
) -> tuple[str, int, Iterator[tuple[str | None, str, dict[str, Any]]]]:
    from oscl_core.extraction import open_folder

    folder = open_folder(path)
    if notice is not None:
        for file, why in folder.skipped:
            notice(f"skipped {file}: {why}")

    def items() -> Iterator[tuple[str | None, str, dict[str, Any]]]:
        for obj in folder.images():
            if folder.kind == "rgbd":
                payload = _rgbd_payload(obj.rgb, obj.depth, obj.mask, obj.loc)
                yield Path(obj.source).name, obj.label, payload
            else:
                ref = f"{obj.frame}/{obj.track_id}"
                yield ref, obj.label, _points_payload(obj.points)

    return folder.kind, len(folder), items()


def iter_payloads(
    path: str | Path, *, stream: str = "default", limit: int | None = None
) -> tuple[str, int, Iterator[dict[str, Any]]]:
    """The ``ObjectCreate`` payloads of a dataset, in stream order, read lazily.

    Parameters
    ----------
    path
        An ``.npz`` with ``X`` (n × d) and ``y`` (n labels), a Washington RGB-D
        Object tree or a KITTI crop folder (``index.csv``).
    stream
        The ``stream`` field of every payload.
    limit
        Only the first ``limit`` objects.

    Returns
    -------
    (kind, total, payloads)
        ``kind`` is ``features``, ``rgbd`` or ``lidar``; ``total`` the number
        of payloads the iterator will yield; ``payloads`` yields JSON-ready
        dicts with one payload kind, ``stream``, ``ground_truth`` and (for
        folders) ``source_ref``. A folder's files are read as it advances.

    Raises
    ------
    InvalidInputError
        When ``path`` is none of the three forms (the message says what it
        lacks); a malformed crop raises :class:`MalformedFileError` when the
        iterator reaches it.
    """
    kind, total, items = _open(Path(path), limit)

    def payloads() -> Iterator[dict[str, Any]]:
        for item in _with_fields(items, stream):
            yield item.payload

    return kind, total, payloads()


def _open(
    path: Path, limit: int | None, notice: Callable[[str], None] | None = None
) -> tuple[str, int, Iterator[tuple[str | None, str, dict[str, Any]]]]:
    if limit is not None and limit < 1:
        raise InvalidInputError(f"limit must be at least 1, got {limit}")
    if path.is_dir():
        kind, total, items = _folder_items(path, notice)
    elif path.suffix == ".npz" or path.is_file():
        kind = "features"
        total, items = _features_items(path)
    else:
        raise InvalidInputError(f"{path}: no such file or folder")
    if limit is not None and limit < total:
        total = limit
    return kind, total, _take(items, total)


def _take(it: Iterator[Any], n: int) -> Iterator[Any]:
    # Stops before asking for item n + 1, so a --limit never reads a file beyond it.
    if n <= 0:
        return
    for k, item in enumerate(it):
        yield item
        if k + 1 >= n:
            return


def _with_fields(
    items: Iterator[tuple[str | None, str, dict[str, Any]]], stream: str
) -> Iterator[_Item]:
    for index, (ref, truth, payload) in enumerate(items):
        payload["stream"] = stream
        payload["ground_truth"] = truth
        if ref is not None:
            payload["source_ref"] = ref
        yield _Item(index, ref, payload)


@dataclass(frozen=True)
class _Request:
    """One request: its objects, its route and its JSON body."""

    items: list[_Item]
    route: str
    body: bytes


def _batches(items: Iterator[_Item], size: int) -> Iterator[_Request]:
    """Requests of ``size`` objects each, serialised here (ahead of the sender)."""
    group: list[_Item] = []
    for item in items:
        group.append(item)
        if len(group) == size:
            yield _request(group, size)
            group = []
    if group:
        yield _request(group, size)


def _request(group: list[_Item], size: int) -> _Request:
    doc: Any
    if size == 1:
        route, doc = "/api/v1/objects", group[0].payload
    else:
        route, doc = "/api/v1/objects/batch", {"objects": [i.payload for i in group]}
    return _Request(group, route, json.dumps(doc, separators=(",", ":"), allow_nan=False).encode())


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


# --------------------------------------------------------------------------- sending


def _detail(response: httpx.Response) -> Any:
    try:
        return response.json().get("detail", response.text)
    except (ValueError, AttributeError):
        return response.text.strip() or response.reason_phrase


def _detail_text(detail: Any) -> str:
    if isinstance(detail, list):  # FastAPI's validation form: [{"loc": [...], "msg": ...}]
        parts = []
        for err in detail[:3]:
            if isinstance(err, dict):
                loc = ".".join(str(p) for p in err.get("loc", []))
                parts.append(f"{loc}: {err.get('msg', err)}" if loc else str(err.get("msg", err)))
            else:
                parts.append(str(err))
        more = f" (and {len(detail) - 3} more)" if len(detail) > 3 else ""
        return "; ".join(parts) + more
    return str(detail)


def _bad_index(detail: Any, size: int) -> int | None:
    """Which object of a batch the server refused, when its answer says so."""
    if isinstance(detail, list):
        for err in detail:
            loc = err.get("loc", []) if isinstance(err, dict) else []
            for a, b in itertools.pairwise(loc):
                if a == "objects" and isinstance(b, int) and 0 <= b < size:
                    return b
        return None
    m = _INDEX_IN_DETAIL.search(str(detail))
    if m and int(m.group(1)) < size:
        return int(m.group(1))
    return None


def _describe(item: _Item) -> str:
    ref = f" (source_ref {item.ref!r})" if item.ref is not None else ""
    return f"object {item.index}{ref}"


class _Sender:
    """Posts batches in order, retrying what is safe to retry."""

    def __init__(
        self,
        client: httpx.Client,
        url: str,
        sleep: Callable[[float], None] = time.sleep,
        notice: Callable[[str], None] | None = None,
    ) -> None:
        self.client = client
        self.url = url
        self.sleep = sleep
        self.notice = notice
        self.acknowledged = 0
        self.retries = 0
        self.waited_s = 0.0  # backoff slept for the request in flight

    def post(self, request: _Request) -> list[dict[str, Any]]:
        group = request.items
        single = request.route == "/api/v1/objects"
        self.waited_s = 0.0
        for attempt in range(len(_BACKOFF_S) + 1):
            try:
                response = self.client.post(
                    request.route,
                    content=request.body,
                    headers={"Content-Type": "application/json"},
                )
            except _RETRY_ERRORS as exc:
                if attempt == len(_BACKOFF_S):
                    raise PushError(
                        f"cannot reach the server at {self.url} ({type(exc).__name__}: {exc}); "
                        f"gave up after {attempt + 1} tries at {_describe(group[0])} "
                        f"({self.waited_s:.0f} s of retries); {self.acknowledged} objects "
                        "were stored before it",
                        acknowledged=self.acknowledged,
                    ) from None
                self._wait(attempt, None, f"server not reachable at {self.url} ({exc})")
                continue
            except httpx.TimeoutException as exc:
                raise PushError(
                    f"the server at {self.url} did not answer in time ({exc}) for the batch "
                    f"starting at {_describe(group[0])}; those objects may or may not be "
                    "stored (raise --timeout, or lower --batch)",
                    acknowledged=self.acknowledged,
                ) from None
            if response.status_code in _RETRY_STATUS and attempt < len(_BACKOFF_S):
                self._wait(
                    attempt,
                    response.headers.get("Retry-After"),
                    f"server at {self.url} answered {response.status_code}",
                )
                continue
            return self._accept(response, group, single)
        raise AssertionError("unreachable")  # pragma: no cover

    def _wait(self, attempt: int, retry_after: str | None, why: str) -> None:
        delay = _BACKOFF_S[attempt]
        if retry_after is not None:
            # An HTTP-date Retry-After fails to parse: our own backoff stands.
            with contextlib.suppress(ValueError):
                delay = min(max(float(retry_after), 0.0), 60.0)
        self.retries += 1
        if self.notice is not None:
            self.notice(f"{why}, retrying in {delay:g} s ({attempt + 1}/{len(_BACKOFF_S)})")
        self.waited_s += delay
        self.sleep(delay)

    def _accept(
        self, response: httpx.Response, group: list[_Item], single: bool
    ) -> list[dict[str, Any]]:
        status = response.status_code
        if status == 201 or status == 200:
            try:
                doc = response.json()
                data = [doc] if single else doc["data"]
            except (ValueError, KeyError, TypeError):
                data = None
            if not isinstance(data, list) or len(data) != len(group):
                raise PushError(
                    f"unexpected answer from {self.url} to the batch starting at "
                    f"{_describe(group[0])}: {response.text[:200]!r}",
                    acknowledged=self.acknowledged,
                    status=status,
                )
            self.acknowledged += len(group)
            return [d if isinstance(d, dict) else {} for d in data]
        raise self._refusal(response, group)

    def _refusal(self, response: httpx.Response, group: list[_Item]) -> PushError:
        status = response.status_code
        detail = _detail(response)
        text = _detail_text(detail)
        done = self.acknowledged
        if status in (401, 403):
            what = "rejected the API key" if status == 401 else "refused this API key"
            return PushError(
                f"the server at {self.url} {what} ({status}: {text})",
                acknowledged=done,
                status=status,
            )
        first, last = group[0], group[-1]
        bad = 0 if len(group) == 1 else _bad_index(detail, len(group))
        if status == 413 and bad is None:
            return PushError(
                f"the server refused the request for objects {first.index}–{last.index} as too "
                f"large (413: {text}); use a smaller --batch",
                acknowledged=done,
                status=status,
            )
        if status == 404:
            return PushError(
                f"{self.url} has no oscl objects route (404: {text}); is --url the server's "
                "base address (e.g. http://127.0.0.1:8000)?",
                acknowledged=done,
                status=status,
            )
        where = (
            _describe(group[bad])
            if bad is not None
            else f"the batch of objects {first.index}–{last.index}"
        )
        return PushError(
            f"the server refused {where} ({status}: {text}); {done} objects were stored "
            "before it, nothing of this batch was",
            acknowledged=done,
            status=status,
        )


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
    kind, total, items = _open(Path(path), limit, notice)
    centers = queries = labelled = requests = 0
    client = httpx.Client(
        base_url=base,
        headers={"X-API-Key": api_key, "User-Agent": "oscl-push"},
        timeout=httpx.Timeout(timeout, connect=min(timeout, 10.0)),
        transport=transport,
    )
    bar = _bar(total, kind, progress)
    sender = _Sender(client, base, sleep, notice)
    batches = _prefetch(_batches(_with_fields(items, stream), batch), _PREFETCH)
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


# --------------------------------------------------------------------------- command line


def add_push_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``oscl push``'s arguments to ``parser`` (its ``run_push`` reads them)."""
    parser.add_argument("path", metavar="PATH", help=".npz (X, y), RGB-D tree or KITTI crops")
    parser.add_argument(
        "--url", required=True, help="the server's base address, e.g. http://127.0.0.1:8000"
    )
    parser.add_argument(
        "--api-key",
        default=None,
        help=f"robot API key (oscl keys add); default: ${API_KEY_ENV}",
    )
    parser.add_argument("--stream", default="default", help="stream name (default: default)")
    parser.add_argument(
        "--batch",
        type=int,
        default=32,
        help=f"objects per request, 1–{MAX_BATCH} (default 32; 1 posts one object at a time)",
    )
    parser.add_argument("--limit", type=int, default=None, help="push only the first N objects")
    parser.add_argument(
        "--timeout", type=float, default=60.0, help="seconds to wait for each answer (default 60)"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run_push(args: argparse.Namespace) -> int:
    """Run ``oscl push`` from parsed arguments; print the summary or a one-line error.

    Returns
    -------
    int
        0 when every object was acknowledged, 1 when the server could not be
        reached or refused something, 2 for a bad argument or dataset, 130 on
        Ctrl-C.
    """
    api_key = args.api_key or os.environ.get(API_KEY_ENV, "")
    if not api_key:
        print(
            f"oscl push: error: no API key (pass --api-key or set ${API_KEY_ENV}; "
            "create one with `oscl keys add NAME`)",
            file=sys.stderr,
        )
        return 2
    try:
        summary = push_dataset(
            args.url,
            api_key,
            args.path,
            stream=args.stream,
            batch=args.batch,
            limit=args.limit,
            timeout=args.timeout,
            progress=not args.quiet,
            notice=lambda line: print(f"oscl push: {line}", file=sys.stderr),
        )
    except PushError as exc:
        print(f"oscl push: error: {exc}", file=sys.stderr)
        return 1
    except OsclError as exc:
        print(f"oscl push: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("oscl push: interrupted", file=sys.stderr)
        return 130
    print(format_summary(summary))
    return 0

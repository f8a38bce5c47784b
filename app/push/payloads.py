"""What a push sends: a dataset read lazily as ``ObjectCreate`` payloads, then requests.

A dataset is an ``.npz`` of feature vectors (``X``, ``y``), a Washington RGB-D
Object tree or a folder of KITTI object crops with an ``index.csv``; each object
becomes one payload (``features``, ``rgb`` + ``depth`` PNGs, or ``points_f32``)
carrying its ground truth and a ``source_ref``. Requests are serialised here, ahead
of the sender (:mod:`app.push.transport`).
"""

from __future__ import annotations

import base64
import io
import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from PIL import Image

from oscl_core.exceptions import InvalidInputError

__all__ = ["iter_payloads"]


@dataclass(frozen=True)
class Item:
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
    from oscl_core.evaluation.datasets import load_dataset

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
    from oscl_core.features.extraction import open_folder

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
    kind, total, items = open_dataset(Path(path), limit)

    def payloads() -> Iterator[dict[str, Any]]:
        for item in with_fields(items, stream):
            yield item.payload

    return kind, total, payloads()


def open_dataset(
    path: Path, limit: int | None, notice: Callable[[str], None] | None = None
) -> tuple[str, int, Iterator[tuple[str | None, str, dict[str, Any]]]]:
    """``(kind, total, items)`` of the dataset at ``path``, each item ``(ref, truth, payload)``.

    ``notice`` is told of each file a folder leaves out.
    """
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


def with_fields(
    items: Iterator[tuple[str | None, str, dict[str, Any]]], stream: str
) -> Iterator[Item]:
    """The items numbered in stream order, their payloads given ``stream`` and ``ground_truth``."""
    for index, (ref, truth, payload) in enumerate(items):
        payload["stream"] = stream
        payload["ground_truth"] = truth
        if ref is not None:
            payload["source_ref"] = ref
        yield Item(index, ref, payload)


@dataclass(frozen=True)
class Request:
    """One request: its objects, its route and its JSON body."""

    items: list[Item]
    route: str
    body: bytes


def to_requests(items: Iterator[Item], size: int) -> Iterator[Request]:
    """Requests of ``size`` objects each, serialised here (ahead of the sender)."""
    group: list[Item] = []
    for item in items:
        group.append(item)
        if len(group) == size:
            yield _request(group, size)
            group = []
    if group:
        yield _request(group, size)


def _request(group: list[Item], size: int) -> Request:
    doc: Any
    if size == 1:
        route, doc = "/api/v1/objects", group[0].payload
    else:
        route, doc = "/api/v1/objects/batch", {"objects": [i.payload for i in group]}
    return Request(group, route, json.dumps(doc, separators=(",", ":"), allow_nan=False).encode())

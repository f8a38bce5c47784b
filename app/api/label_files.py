"""Labels out and in: the rows of an export (CSV, JSON Lines, KITTI) and an import's checks.

An export row is one object as the store holds it: its label, where the label comes
from (``source``: human, propagated, predicted, pending), how sure the learner is,
who gave a human label and when, its cluster, and what the robot said about it
(``source_ref``, ``ground_truth``). :func:`export_row` builds it from a row of
:meth:`~app.db.reads.StreamReads.export_page`; :func:`csv_chunks` and
:func:`jsonl_chunks` encode pages of rows as they come, so an export of any size
holds one page in memory.

The KITTI form (:func:`kitti_line`) is for LiDAR streams pushed from KITTI crops
(``source_ref`` ``"<frame>/<track>"``, the crop's points stored as ``points``): one
line per labelled object in the layout of the KITTI tracking benchmark's label files,
``frame track type truncated occluded alpha left top right bottom h w l x y z ry
score``, i.e. a ``label_2`` line after the frame and the track. The store keeps
neither the tracklet's box nor the calibration, so the box is fitted to the stored
points (yaw from their principal axis in the ground plane, extents and bottom from
their range) and expressed in camera axes by the nominal Velodyne → camera axis
permutation (x_cam = −y, y_cam = −z, z_cam = x; no extrinsic offset or rotation).
Truncation, occlusion and the 2D box are unknown and written as −1. ``score`` is the
label's confidence, 1 where the learner gives none (a human label, the paper's
propagation).

An import (:func:`parse_import`) is CSV with a header or JSON Lines; each row names an
object by ``object_id`` (or ``id``, as exported) or ``source_ref`` and gives a
``label`` and a ``kind``: ``human`` (a known label) or ``suggestion`` (a
pre-annotation). A row without ``kind`` but with an exported ``source`` is a known
label when that source is ``human`` and is skipped otherwise (the learner derives
propagated and predicted labels from the human ones), so an export imports as it is.

>>> body = b"object_id,label,kind\\n3,car,human\\n,van,human\\n"
>>> rows, bad, skipped = parse_import(body, "csv")
>>> [(r.line, r.object_id, r.label, r.kind) for r in rows]
[(2, 3, 'car', 'human')]
>>> bad
[{'row': 3, 'problem': 'needs object_id or source_ref'}]
"""

from __future__ import annotations

import csv
import io
import json
import math
import re
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import TypeAdapter, ValidationError

from oscl_core.exceptions import InvalidInputError

from ..clock import iso
from ..errors import PayloadTooLarge
from .schemas import LabelText

__all__ = [
    "EXPORT_COLUMNS",
    "IMPORT_KINDS",
    "MAX_IMPORT_ROWS",
    "ImportRow",
    "csv_chunks",
    "export_row",
    "fit_box",
    "jsonl_chunks",
    "kitti_line",
    "parse_import",
]

EXPORT_COLUMNS = (
    "id",
    "stream",
    "vertex",
    "object_kind",
    "role",
    "cluster",
    "cluster_ref",
    "similarity",
    "label",
    "source",
    "confidence",
    "labelled_by",
    "labelled_at",
    "suggestion",
    "source_ref",
    "ground_truth",
    "created_at",
)
IMPORT_KINDS = ("human", "suggestion")
MAX_IMPORT_ROWS = 100_000
_LABEL: TypeAdapter[str] = TypeAdapter(LabelText)
# What a source_ref may not hold (as the objects route refuses it: PostgreSQL cannot
# even bind a NUL).
_CONTROL_RE = re.compile(r"[\x00-\x1f\x7f-\x9f]")


def export_row(r: Mapping[str, Any]) -> dict[str, Any]:
    """One object of an export: the columns of :data:`EXPORT_COLUMNS`."""
    delta = r["stored_delta"]
    human = r["label_source"] == "human"
    return {
        "id": int(r["id"]),
        "stream": r["stream"],
        "vertex": int(r["vertex"]),
        "object_kind": r["kind"],
        "role": "center" if r["role"] == 1 else "satellite",
        "cluster": int(r["center_id"]),
        "cluster_ref": r["center_ref"],
        # δ = 1/s as the clusterer stored it; a center has none (it is its own).
        "similarity": None if delta is None or delta <= 0 else 1.0 / float(delta),
        "label": r["label"],
        "source": r["label_source"],
        "confidence": r["label_confidence"],
        "labelled_by": r["labelled_by_name"] if human else None,
        "labelled_at": iso(r["labelled_at"]) if human else None,
        "suggestion": r["preannotation"],
        "source_ref": r["source_ref"],
        "ground_truth": r["ground_truth"],
        "created_at": iso(r["created_at"]),
    }


def _cell(v: Any) -> Any:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)  # round-trips exactly
    return v


def csv_chunks(pages: Iterable[list[dict[str, Any]]]) -> Iterator[str]:
    """The CSV text (a header, then one line per row), one chunk per page."""
    buf = io.StringIO()
    out = csv.writer(buf, lineterminator="\n")
    out.writerow(EXPORT_COLUMNS)
    yield buf.getvalue()
    for page in pages:
        buf.seek(0)
        buf.truncate()
        out.writerows([_cell(row[c]) for c in EXPORT_COLUMNS] for row in page)
        yield buf.getvalue()


def jsonl_chunks(pages: Iterable[list[dict[str, Any]]]) -> Iterator[str]:
    """One JSON object per line, one chunk per page."""
    for page in pages:
        yield "".join(json.dumps(row, ensure_ascii=False) + "\n" for row in page)


# ----------------------------------------------------------------------------- KITTI
@dataclass(frozen=True)
class Box:
    """A box fitted to points in Velodyne coordinates (x forward, y left, z up).

    ``(cx, cy, bottom)`` is the bottom face's centre, ``yaw`` the heading of its
    length ``l`` about z (radians, from x towards y), ``w`` its width, ``h`` its height.
    """

    cx: float
    cy: float
    bottom: float
    l: float  # noqa: E741  # the devkit's name for the box length
    w: float
    h: float
    yaw: float


def fit_box(points: np.ndarray[Any, Any]) -> Box:
    """The box around ``points`` (n × 3 or more, Velodyne) whose length follows their
    principal axis in the ground plane.

    >>> pts = np.array([[0, 0, 0], [4, 0, 0], [4, 2, 1.5], [0, 2, 1.5]], np.float32)
    >>> b = fit_box(pts)
    >>> [round(v, 3) for v in (b.cx, b.cy, b.bottom, b.l, b.w, b.h, abs(b.yaw))]
    [2.0, 1.0, 0.0, 4.0, 2.0, 1.5, 0.0]
    """
    xyz = np.asarray(points, dtype=np.float64)[:, :3]
    if not len(xyz):
        raise InvalidInputError("no points to fit a box to")
    xy = xyz[:, :2]
    mid = xy.mean(axis=0)
    yaw = 0.0
    if len(xy) >= 2:
        cov = np.cov((xy - mid).T)
        vals, vecs = np.linalg.eigh(cov)  # ascending: the last is the principal axis
        if vals[-1] > 0:
            yaw = math.atan2(float(vecs[1, -1]), float(vecs[0, -1]))
    # Fold to (−π/2, π/2]: a box's length has no front or back here.
    if yaw > math.pi / 2:
        yaw -= math.pi
    elif yaw <= -math.pi / 2:
        yaw += math.pi
    c, s = math.cos(yaw), math.sin(yaw)
    # Points in the box frame: u along the length, v across it.
    u = xy[:, 0] * c + xy[:, 1] * s
    v = -xy[:, 0] * s + xy[:, 1] * c
    um, vm = (u.min() + u.max()) / 2, (v.min() + v.max()) / 2
    z = xyz[:, 2]
    return Box(
        cx=float(um * c - vm * s),
        cy=float(um * s + vm * c),
        bottom=float(z.min()),
        l=float(u.max() - u.min()),
        w=float(v.max() - v.min()),
        h=float(z.max() - z.min()),
        yaw=yaw,
    )


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _frame_track(ref: str | None) -> tuple[int, int]:
    """``"<frame>/<track>"`` (what ``oscl push`` sends for KITTI crops), else (−1, −1)."""
    head, _, tail = (ref or "").partition("/")
    if head.isdigit() and tail.isdigit():
        return int(head), int(tail)
    return -1, -1


def kitti_line(row: Mapping[str, Any], points: np.ndarray[Any, Any]) -> str:
    """One KITTI tracking label line (``frame track`` + a label_2 line + score).

    ``row`` is an :func:`export_row` with a label; ``points`` the object's points.
    """
    frame, track = _frame_track(row["source_ref"])
    b = fit_box(points)
    # Nominal Velodyne → camera axes: x_cam = −y, y_cam = −z (down), z_cam = x.
    x, y, z = -b.cy, -b.bottom, b.cx
    # A heading yaw about Velodyne z is ry = −yaw − π/2 about camera y (KITTI: ry = 0
    # faces camera x); alpha is ry less the ray's azimuth, atan2(x, z).
    ry = _wrap(-b.yaw - math.pi / 2)
    alpha = _wrap(ry - math.atan2(x, z))
    kind = str(row["label"]).replace(" ", "_")
    conf = row["confidence"]
    score = 1.0 if conf is None else float(conf)
    fields = [
        str(frame),
        str(track),
        kind,
        "-1",
        "-1",
        f"{alpha:.2f}",
        "-1",
        "-1",
        "-1",
        "-1",
        f"{b.h:.2f}",
        f"{b.w:.2f}",
        f"{b.l:.2f}",
        f"{x:.2f}",
        f"{y:.2f}",
        f"{z:.2f}",
        f"{ry:.2f}",
        f"{score:.4f}",
    ]
    return " ".join(fields)


# ----------------------------------------------------------------------------- import
@dataclass(frozen=True)
class ImportRow:
    """One checked row of an import (``line``: its line in the file, 1 = the first)."""

    line: int
    label: str
    kind: str
    object_id: int | None = None
    source_ref: str | None = None


def _records(body: bytes, fmt: str) -> Iterator[tuple[int, dict[str, Any] | str]]:
    """``(line, record)``, or ``(line, problem)`` for a line that is not a record."""
    try:
        text = body.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InvalidInputError(f"the body is not UTF-8 text: {exc}") from exc
    if fmt == "jsonl":
        for n, line in enumerate(text.splitlines(), start=1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError as exc:
                yield n, f"not JSON: {exc.msg} at column {exc.colno}"
                continue
            except RecursionError:
                yield n, "JSON nested too deep"
                continue
            yield (n, rec) if isinstance(rec, dict) else (n, "not a JSON object")
        return
    reader = csv.DictReader(io.StringIO(text, newline=""), restkey="\0extra")
    try:
        yield from _csv_records(reader)
    except csv.Error as exc:  # a NUL, a cell beyond csv.field_size_limit()
        raise InvalidInputError(f"not CSV at line {reader.line_num}: {exc}") from exc


def _csv_records(reader: csv.DictReader[str]) -> Iterator[tuple[int, dict[str, Any] | str]]:
    if not reader.fieldnames:
        raise InvalidInputError("the CSV is empty: it needs a header line")
    names = {f.strip() for f in reader.fieldnames}
    if "label" not in names or not names & {"object_id", "id", "source_ref"}:
        raise InvalidInputError(
            "the CSV header needs a 'label' column and 'object_id' (or 'id') or 'source_ref'"
        )
    for rec in reader:
        n = reader.line_num
        if "\0extra" in rec:
            yield n, "more cells than the header has columns"
            continue
        yield n, {k.strip(): v for k, v in rec.items() if k is not None}


def _text(rec: Mapping[str, Any], key: str) -> str | None:
    """A field as text, ``None`` if absent or empty (CSV has no null but the empty cell)."""
    v = rec.get(key)
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, str | int):
        raise ValueError(f"'{key}' must be text")
    v = str(v).strip()
    return v or None


def _check(rec: Mapping[str, Any], default_kind: str) -> ImportRow | str | None:
    """The row, a problem, or ``None`` for a row to skip (a derived label of an export)."""
    try:
        raw_id = _text(rec, "object_id")
        if raw_id is None:
            raw_id = _text(rec, "id")
        ref = _text(rec, "source_ref")
        kind = _text(rec, "kind")
        source = _text(rec, "source")
        label = _text(rec, "label")
    except ValueError as exc:
        return str(exc)
    if kind is None and source is not None:
        if source != "human":
            return None
        kind = "human"
    kind = kind or default_kind
    if kind not in IMPORT_KINDS:
        return f"kind {kind!r} is not one of {', '.join(IMPORT_KINDS)}"
    object_id = None
    if raw_id is not None:
        if not raw_id.lstrip("-").isdigit() or abs(int(raw_id)) >= 2**63:
            return f"object_id {raw_id!r} is not an id"
        object_id = int(raw_id)
    if object_id is None and ref is None:
        return "needs object_id or source_ref"
    if ref is not None and (len(ref) > 200 or _CONTROL_RE.search(ref)):
        return "source_ref: at most 200 characters, no control characters"
    if label is None:
        return "needs a label"
    try:
        label = _LABEL.validate_python(label)
    except ValidationError as exc:
        return f"label: {exc.errors()[0]['msg']}"
    return ImportRow(0, label, kind, object_id, ref)


def parse_import(
    body: bytes, fmt: str, default_kind: str = "human"
) -> tuple[list[ImportRow], list[dict[str, Any]], int]:
    """The rows of an import, the problems of the others (``{"row", "problem"}``) and
    how many rows were skipped (an export's derived or missing labels).

    ``fmt`` is ``csv`` or ``jsonl``. Rows are checked on their own here; whether
    their objects exist is the caller's question. More than :data:`MAX_IMPORT_ROWS`
    rows is refused whole.
    """
    rows: list[ImportRow] = []
    bad: list[dict[str, Any]] = []
    skipped = 0
    for count, (line, rec) in enumerate(_records(body, fmt), start=1):
        if count > MAX_IMPORT_ROWS:
            raise PayloadTooLarge(f"more than {MAX_IMPORT_ROWS} rows; split the file")
        checked = rec if isinstance(rec, str) else _check(rec, default_kind)
        if isinstance(checked, str):
            bad.append({"row": line, "problem": checked})
        elif checked is None:
            skipped += 1
        else:
            rows.append(
                ImportRow(line, checked.label, checked.kind, checked.object_id, checked.source_ref)
            )
    return rows, bad, skipped

"""A stream's labels out (export: CSV, JSON Lines, KITTI) and in (import: known labels,
pre-annotations). The file formats are :mod:`app.api.label_files`'.

An export is streamed: the objects are read from the store a page at a time (keyset
paging on the id) and each page is encoded and sent before the next is read, so its
memory does not grow with the stream. Anyone signed in reads it, as they read the
objects themselves (``GET /api/v1/objects``).

An import is a supervisor's (or an admin's): its known labels are applied by the
writer as that person's relabels — they propagate and are pushed as
``labels.changed`` like an answer given on the labelling page — and its
pre-annotations become the guess (``suggested``) of the object's label query. The
file is checked row by row before anything is applied: with a bad row nothing is
(422 listing the rows), unless ``partial=true`` asks to apply the others.

The rows that pass are applied by the writer in commands, one after the other, and
not in one: under the default learner a known label is an answer, one pass over the
stream, and 100,000 of them in one command would hold every post and answer of the
stream's writer (and time out a forwarded write) for as long as they take. A command
carries ``import_chunk_rows`` rows at most and applies them for ``import_slice_s`` (at
least one row); the next command starts where it stopped, after whatever was queued
meanwhile. Each command checks its objects and leases before it changes any.
So a lease met in the first chunk applies nothing (409 naming it); one met later,
taken meanwhile, stops the import there: the 409 says how many rows were applied,
and importing the same file again applies the rest (applied rows are unchanged).
"""

from __future__ import annotations

import asyncio
import io
from collections import defaultdict
from collections.abc import Iterator
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, Path, Query, Request
from fastapi.responses import JSONResponse, StreamingResponse
from pydantic import BaseModel, Field
from starlette.concurrency import run_in_threadpool

from oscl_core.exceptions import InvalidInputError

from ...errors import PayloadTooLarge, ServiceError
from ...services.labelset import LabelSet
from ..bodies import large_body
from ..deps import Services, ServiceState, SignedIn, Supervisor, known_stream, visible_stream
from ..errors import status_of
from ..label_files import (
    ImportRow,
    csv_chunks,
    export_row,
    jsonl_chunks,
    kitti_line,
    parse_import,
)
from ..schemas import STREAM_PATTERN

__all__ = ["IMPORT_MAX_BYTES", "router"]

router = APIRouter(prefix="/api/v1/streams", tags=["labels"])
StreamPath = Annotated[str, Path(pattern=STREAM_PATTERN)]
PAGE = 1000
# The most an import body may hold (and at most OSCL_MAX_BODY_BYTES): 100,000 rows of
# a typical export fit in a tenth of it.
IMPORT_MAX_BYTES = 16 * 2**20
_MEDIA = {
    "csv": "text/csv; charset=utf-8",
    "jsonl": "application/x-ndjson",
    "kitti": "text/plain; charset=utf-8",
}
_SUFFIX = {"csv": "csv", "jsonl": "jsonl", "kitti": "txt"}


class LabelsImported(BaseModel):
    """What an import did."""

    human: int = Field(description="known labels applied (as relabels)")
    suggestions: int = Field(description="pre-annotations stored")
    unchanged: int = Field(description="known labels the object already had")
    changed: int = Field(description="objects whose label changed (with propagation)")
    skipped: int = Field(description="rows of an export with a derived or no label")
    refused: int = Field(description="rows refused (with partial=true; else the 422)")
    errors: list[dict[str, Any]] = Field(description="the refused rows: {row, problem}")


def _pages(svc: ServiceState, name: str) -> Iterator[list[dict[str, Any]]]:
    after = 0
    while True:
        rows = svc.reads.streams.export_page(name, after, PAGE)
        if not rows:
            return
        yield [export_row({**r, "stream": name}) for r in rows]
        after = int(rows[-1]["id"])


def _kitti(pages: Iterator[list[dict[str, Any]]], svc: ServiceState) -> Iterator[str]:
    for page in pages:
        wanted = [r["id"] for r in page if r["object_kind"] == "points" and r["label"] is not None]
        points = svc.reads.objects.media_of(wanted, "points")
        lines = []
        for r in page:
            if r["id"] in points:
                arr = np.load(io.BytesIO(points[r["id"]]), allow_pickle=False)
                if len(arr):
                    lines.append(kitti_line(r, arr) + "\n")
        yield "".join(lines)


@router.get(
    "/{name}/export",
    response_class=StreamingResponse,
    responses={200: {"content": {m: {} for m in _MEDIA.values()}}},
)
def export_labels(
    name: StreamPath,
    svc: Services,
    who: SignedIn,
    format: Annotated[
        Literal["csv", "jsonl", "kitti"], Query(description="csv, jsonl or kitti")
    ] = "csv",
) -> StreamingResponse:
    """Every object of the stream with its label, source, confidence, who labelled it
    and when, its cluster and its source_ref; streamed in id order.

    ``kitti``: the labelled LiDAR objects only, one KITTI tracking label line each
    (``frame track`` + label_2 fields + score), the box fitted to the stored points.
    """
    visible_stream(who, name)
    known_stream(svc, name)
    pages = _pages(svc, name)
    chunks = {"csv": csv_chunks, "jsonl": jsonl_chunks}.get(format)
    body = chunks(pages) if chunks is not None else _kitti(pages, svc)
    headers = {"Content-Disposition": f'attachment; filename="{name}-labels.{_SUFFIX[format]}"'}
    return StreamingResponse(body, media_type=_MEDIA[format], headers=headers)


async def _read(request: Request, limit: int) -> bytes:
    body = bytearray()
    async for chunk in request.stream():
        body += chunk
        if len(body) > limit:
            raise PayloadTooLarge(f"an import body is at most {limit} bytes; split the file")
    return bytes(body)


def _sniff(content_type: str, body: bytes) -> str:
    if "json" in content_type:
        return "jsonl"
    if "csv" in content_type:
        return "csv"
    return "jsonl" if body.lstrip()[:1] == b"{" else "csv"


def _resolve(
    svc: ServiceState, name: str, rows: list[ImportRow], bad: list[dict[str, Any]]
) -> list[tuple[int, str, str]]:
    """The ``(object id, label, kind)`` of each row; the rows that name no one object,
    or a label the stream's closed label set lacks, go to ``bad``."""
    row = next((r for r in svc.repo.streams() if r["name"] == name), None)
    labels = LabelSet.from_json(row.get("label_set") if row else None)
    ids = sorted({r.object_id for r in rows if r.object_id is not None})
    refs = sorted({r.source_ref for r in rows if r.source_ref is not None})
    found = svc.reads.streams.stream_objects(name, ids=ids, refs=refs)
    by_id = {int(f["id"]): f for f in found}
    by_ref: dict[str, set[int]] = defaultdict(set)
    for f in found:
        if f["source_ref"] is not None:
            by_ref[f["source_ref"]].add(int(f["id"]))
    items: list[tuple[int, str, str]] = []
    first: dict[int, int] = {}  # object id → the row that named it first
    for r in rows:
        if r.object_id is not None:
            o = by_id.get(r.object_id)
            if o is None:
                bad.append({"row": r.line, "problem": f"no object {r.object_id} in {name!r}"})
                continue
            if r.source_ref is not None and o["source_ref"] != r.source_ref:
                has = o["source_ref"]
                bad.append(
                    {
                        "row": r.line,
                        "problem": f"object {r.object_id} has source_ref {has!r}, "
                        f"not {r.source_ref!r}",
                    }
                )
                continue
            oid = r.object_id
        else:
            assert r.source_ref is not None
            match = by_ref.get(r.source_ref, set())
            if len(match) != 1:
                problem = (
                    f"no object with source_ref {r.source_ref!r} in {name!r}"
                    if not match
                    else f"source_ref {r.source_ref!r} names {len(match)} objects "
                    f"({', '.join(map(str, sorted(match)[:5]))}…): give object_id"
                )
                bad.append({"row": r.line, "problem": problem})
                continue
            (oid,) = match
        if oid in first:
            bad.append({"row": r.line, "problem": f"object {oid} is also in row {first[oid]}"})
            continue
        try:
            labels.canonical(r.label)  # a closed set refuses a label it lacks
        except InvalidInputError as exc:
            bad.append({"row": r.line, "problem": str(exc)})
            continue
        first[oid] = r.line
        items.append((oid, r.label, r.kind))
    bad.sort(key=lambda b: int(b["row"]))
    return items


@router.post(
    "/{name}/labels:import",
    openapi_extra={
        "requestBody": {
            "required": True,
            "description": "CSV with a header, or JSON Lines (application/x-ndjson, or "
            "any body whose first byte is '{')",
            "content": {"text/csv": {"schema": {"type": "string"}}},
        }
    },
    response_model=LabelsImported,
    responses={422: {"description": "bad rows (nothing applied): detail, errors"}},
)
@large_body
async def import_labels(
    name: StreamPath,
    request: Request,
    svc: Services,
    who: Supervisor,
    format: Annotated[
        Literal["csv", "jsonl"] | None,
        Query(description="default: from Content-Type, else the first byte"),
    ] = None,
    kind: Annotated[
        Literal["human", "suggestion"], Query(description="for rows without a kind")
    ] = "human",
    partial: Annotated[bool, Query(description="apply the good rows despite bad ones")] = False,
) -> Any:
    """Known labels (``kind: human``) and pre-annotations (``kind: suggestion``), by
    ``object_id`` or ``source_ref``, as CSV (with a header) or JSON Lines."""
    known_stream(svc, name)
    body = await _read(request, min(IMPORT_MAX_BYTES, svc.settings.max_body_bytes))
    fmt = format or _sniff(request.headers.get("content-type", ""), body)
    rows, bad, skipped = await run_in_threadpool(parse_import, body, fmt, kind)
    items = await run_in_threadpool(_resolve, svc, name, rows, bad)
    if bad and not partial:
        return JSONResponse(
            {
                "detail": f"{len(bad)} row(s) refused, the first: row {bad[0]['row']}: "
                f"{bad[0]['problem']}; nothing was applied (partial=true applies the others)",
                "errors": bad[:1000],
                "refused": len(bad),
            },
            status_code=422,
        )
    if not items and not bad and not skipped:
        return JSONResponse({"detail": "the file holds no rows"}, status_code=422)
    done = {"human": 0, "suggestions": 0, "unchanged": 0, "changed": 0}
    chunk, start = svc.settings.import_chunk_rows, 0
    while start < len(items):
        part = items[start : start + chunk]
        try:
            got = await asyncio.wrap_future(svc.writer.import_labels(part, who.id))
        except ServiceError as exc:
            if start == 0:
                raise  # nothing applied: the refusal as it is
            return JSONResponse(
                {
                    "detail": f"{exc}; the first {start} of {len(items)} rows were applied "
                    "(import the file again to apply the rest: applied rows count as "
                    "unchanged)",
                    "applied": start,
                    **done,
                },
                status_code=status_of(exc),
            )
        start += int(got.pop("applied", len(part)))  # as many as the writer's slice allowed
        for key in done:
            done[key] += got[key]
    return LabelsImported(**done, skipped=skipped, refused=len(bad), errors=bad[:1000])

"""Streams: list, set up with a learner, budget and label set, archive; edit the label set.

A robot's first post creates its stream with the server's defaults (``OSCL_LEARNER``,
``OSCL_BUDGET``); an admin can create it beforehand with others. A stream keeps the
learner it was created with; the budget of an active stream can change at any time.
An archived stream refuses new objects (409) and is left out of lists unless asked for.

Each stream has a label set (``app.services.labelset``): answers are stored under the
name of the label they name (case-insensitively, or through an alias), an open set
grows from the answers, and a rename or merge relabels every object that carries the
label, pushed as one ``labels.changed`` event.
"""

from __future__ import annotations

import asyncio
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Path, Query

from ...errors import NotFound
from ...services.labelset import LabelSet
from ..bodies import json_body, request_body
from ..deps import Admin, Services, SignedIn, StreamsDB, known_stream, visible_stream
from ..public import stream_public
from ..schemas import (
    STREAM_PATTERN,
    LabelRename,
    LabelRenamed,
    LabelSetPublic,
    LabelSetUpdate,
    StreamCreate,
    StreamPublic,
    StreamsPublic,
    StreamUpdate,
)

__all__ = ["router"]

router = APIRouter(prefix="/api/v1", tags=["streams"])
StreamPath = Annotated[str, Path(pattern=STREAM_PATTERN)]


def _one(svc: Any, name: str) -> StreamPublic:
    streams = svc.reads.streams
    for row in streams.stream_summaries():
        if row["name"] == name:
            return stream_public(row, streams.label_counts(name))
    raise NotFound(f"no stream {name!r}")


def _label_set(body: LabelSetUpdate) -> LabelSet:
    """The body as a set; conflicts (one name for two labels, one key twice) are 422."""
    return LabelSet.parse([d.model_dump() for d in body.labels], body.closed)


@router.get("/streams")
def list_streams(
    streams: StreamsDB,
    who: SignedIn,
    include_archived: Annotated[bool, Query(description="list archived streams too")] = False,
) -> StreamsPublic:
    """Streams by name with their settings, label sets and counts (not archived ones,
    unless ``include_archived``)."""
    rows = [
        stream_public(r)
        for r in streams.stream_summaries()
        if (include_archived or r["archived_at"] is None)
        and (who.streams is None or r["name"] in who.streams)
    ]
    return StreamsPublic(data=rows, count=len(rows))


@router.get("/streams/{name}")
def get_stream(name: StreamPath, svc: Services, who: SignedIn) -> StreamPublic:
    """One stream (archived or not), its label set with the objects of each label."""
    visible_stream(who, name)
    return _one(svc, name)


@router.post("/streams", status_code=201, openapi_extra=request_body(StreamCreate))
async def create_stream(
    svc: Services, who: Admin, body: Annotated[StreamCreate, Depends(json_body(StreamCreate))]
) -> StreamPublic:
    """Create a stream with its settings. For an existing stream: 409 if it has another
    learner, else its budget (and label set, if given) is set (so the same request twice
    is harmless)."""
    labels = None if body.label_set is None else _label_set(body.label_set)
    await asyncio.wrap_future(svc.writer.configure(body.name, body.learner, body.budget, labels))
    return _one(svc, body.name)


@router.patch("/streams/{name}", openapi_extra=request_body(StreamUpdate))
async def update_stream(
    name: StreamPath,
    svc: Services,
    who: Admin,
    body: Annotated[StreamUpdate, Depends(json_body(StreamUpdate))],
) -> StreamPublic:
    """Change the budget, archive or un-archive (``archived``), replace the label set."""
    known_stream(svc, name)
    labels = None if body.label_set is None else _label_set(body.label_set)
    await asyncio.wrap_future(
        svc.writer.configure(name, None, body.budget, labels, archived=body.archived)
    )
    return _one(svc, name)


@router.get("/streams/{name}/labels")
def get_labels(name: StreamPath, svc: Services, who: SignedIn) -> LabelSetPublic:
    """The stream's label set, with the objects of each label."""
    visible_stream(who, name)
    return _one(svc, name).label_set


@router.put("/streams/{name}/labels", openapi_extra=request_body(LabelSetUpdate))
async def put_labels(
    name: StreamPath,
    svc: Services,
    who: Admin,
    body: Annotated[LabelSetUpdate, Depends(json_body(LabelSetUpdate))],
) -> LabelSetPublic:
    """Replace the label set. A label that objects carry cannot be left out (409: merge
    it instead); objects whose label the new set names otherwise (an added alias, a new
    case) are relabelled to its name, and the change pushed as ``labels.changed``."""
    known_stream(svc, name)
    await asyncio.wrap_future(svc.writer.configure(name, labels=_label_set(body)))
    return _one(svc, name).label_set


async def _rename(svc: Any, name: str, body: LabelRename, merge: bool, user: int) -> LabelRenamed:
    known_stream(svc, name)
    done = await asyncio.wrap_future(
        svc.writer.rename_label(name, body.label, body.to, merge, user)
    )
    return LabelRenamed(changed=done["changed"], label_set=_one(svc, name).label_set)


@router.post("/streams/{name}/labels:rename", openapi_extra=request_body(LabelRename))
async def rename_label(
    name: StreamPath,
    svc: Services,
    who: Admin,
    body: Annotated[LabelRename, Depends(json_body(LabelRename))],
) -> LabelRenamed:
    """Rename ``label`` to ``to`` (key and colour kept, the old name stays as an alias);
    every object that carries it, human, propagated or predicted, is relabelled.
    409 if ``to`` is another label already (merge instead), 404 if ``label`` is none."""
    return await _rename(svc, name, body, False, who.id)


@router.post("/streams/{name}/labels:merge", openapi_extra=request_body(LabelRename))
async def merge_label(
    name: StreamPath,
    svc: Services,
    who: Admin,
    body: Annotated[LabelRename, Depends(json_body(LabelRename))],
) -> LabelRenamed:
    """Merge ``label`` into the label ``to``: its objects take ``to``'s name, its name
    and aliases become aliases of ``to``. 404 if either is not in the set."""
    return await _rename(svc, name, body, True, who.id)

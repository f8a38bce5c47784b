"""Streams: list them, set one up with its own learner and budget, change its budget.

A robot's first post creates its stream with the server's defaults (``OSCL_LEARNER``,
``OSCL_BUDGET``); an admin can create it beforehand with others. A stream keeps the
learner it was created with; the budget of an active stream can change at any time.
"""

from __future__ import annotations

import asyncio
import json
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Path

from ...db.repository import aware
from ...errors import NotFound
from ..bodies import json_body, request_body
from ..deps import Admin, Services, SignedIn
from ..schemas import STREAM_PATTERN, StreamCreate, StreamPublic, StreamsPublic, StreamUpdate

__all__ = ["router"]

router = APIRouter(prefix="/api/v1", tags=["streams"])
StreamPath = Annotated[str, Path(pattern=STREAM_PATTERN)]


def _public(row: dict[str, Any]) -> StreamPublic:
    learner = json.loads(row["params"]).get("learner")
    created = aware(row["created_at"])
    return StreamPublic(
        name=row["name"],
        learner="exemplar" if learner is None else learner["kind"],
        budget=None if learner is None else learner["budget"],
        objects=row["objects"],
        pending_queries=row["pending_queries"],
        created_at=None if created is None else created.isoformat(),
    )


def _one(svc: Any, name: str) -> StreamPublic:
    for row in svc.repo.stream_summaries():
        if row["name"] == name:
            return _public(row)
    raise NotFound(f"no stream {name!r}")


@router.get("/streams")
def list_streams(svc: Services, who: SignedIn) -> StreamsPublic:
    rows = [_public(r) for r in svc.repo.stream_summaries()]
    return StreamsPublic(data=rows, count=len(rows))


@router.get("/streams/{name}")
def get_stream(name: StreamPath, svc: Services, who: SignedIn) -> StreamPublic:
    return _one(svc, name)


@router.post("/streams", status_code=201, openapi_extra=request_body(StreamCreate))
async def create_stream(
    svc: Services, who: Admin, body: Annotated[StreamCreate, Depends(json_body(StreamCreate))]
) -> StreamPublic:
    """Create a stream with its settings. For an existing stream: 409 if it has another
    learner, else its budget is set (so the same request twice is harmless)."""
    await asyncio.wrap_future(svc.writer.configure(body.name, body.learner, body.budget))
    return _one(svc, body.name)


@router.patch("/streams/{name}", openapi_extra=request_body(StreamUpdate))
async def update_stream(
    name: StreamPath,
    svc: Services,
    who: Admin,
    body: Annotated[StreamUpdate, Depends(json_body(StreamUpdate))],
) -> StreamPublic:
    if name not in svc.writer.stream_names():
        raise NotFound(f"no stream {name!r}")
    await asyncio.wrap_future(svc.writer.configure(name, None, body.budget))
    return _one(svc, name)

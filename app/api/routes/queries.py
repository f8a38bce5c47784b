"""The label query queue: most valuable first, leased to one supervisor at a time."""

from __future__ import annotations

import asyncio
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, Query, Response

from ...db.repository import aware, utcnow
from ...errors import NotFound
from ..bodies import json_body, request_body
from ..deps import INT64_MAX, PathId, Services, StreamFilter, Supervisor
from ..schemas import AnswerCreate, AnswerPublic, QueriesPublic, QueryPublic

__all__ = ["query_public", "router"]

router = APIRouter(prefix="/api/v1/queries", tags=["queries"])


def _iso(t: Any) -> str | None:
    return None if t is None else aware(t).isoformat()  # type: ignore[union-attr]


def query_public(row: dict[str, Any]) -> QueryPublic:
    suggested = None
    if row["status"] == "pending" and row["suggested_label"] is not None:
        suggested = {
            "label": row["suggested_label"],
            "similarity": row["suggested_similarity"],
            "from_object": row["suggested_from"],
        }
    leased = row["lease_expires_at"] is not None and aware(row["lease_expires_at"]) > utcnow()  # type: ignore[operator]
    return QueryPublic(
        id=row["id"],
        stream=row["stream"],
        object_id=row["object_id"],
        status=row["status"],
        cluster_size=row["cluster_size"],
        priority=row["priority"] if row.get("priority") is not None else row["cluster_size"],
        suggested=suggested,
        leased_by=row["leased_by_name"] if leased else None,
        lease_expires_at=_iso(row["lease_expires_at"]) if leased else None,
        answer=row["answer"],
        answered_by=row["answered_by_name"],
        answered_at=_iso(row["answered_at"]),
        created_at=_iso(row["created_at"]),
    )


def _query(svc: Any, query_id: int) -> QueryPublic:
    row = svc.repo.get_query(query_id)
    if row is None:
        raise NotFound(f"no query {query_id}")
    return query_public(row)


@router.get("")
def list_queries(
    svc: Services,
    who: Supervisor,
    status: Literal["pending", "answered", "withdrawn"] | None = "pending",
    stream: StreamFilter = None,
    limit: int = Query(50, ge=1, le=1000),
    offset: int = Query(0, ge=0, le=INT64_MAX),
) -> QueriesPublic:
    """Queries, most valuable first: the largest cluster of unlabelled objects, then the oldest."""
    rows, total = svc.repo.list_queries(status=status, stream=stream, limit=limit, offset=offset)
    return QueriesPublic(data=[query_public(r) for r in rows], count=len(rows), total=total)


@router.get("/{query_id}")
def get_query(query_id: PathId, svc: Services, who: Supervisor) -> QueryPublic:
    return _query(svc, query_id)


@router.post("/next", responses={204: {"description": "no pending query is free"}})
async def next_query(
    svc: Services,
    who: Supervisor,
    stream: StreamFilter = None,
    skip: Annotated[list[int] | None, Query(description="query ids to pass over")] = None,
) -> Any:
    """Lease the most valuable free query to the caller (``OSCL_LEASE_S`` seconds)."""
    q = await asyncio.wrap_future(svc.writer.claim(stream, who.id, skip or ()))
    if q is None:
        return Response(status_code=204)
    return _query(svc, q["id"])


@router.post("/{query_id}/lease")
async def lease_query(query_id: PathId, svc: Services, who: Supervisor) -> QueryPublic:
    """Lease this query to the caller (409 if it is not pending or another supervisor holds it)."""
    await asyncio.wrap_future(svc.writer.lease(query_id, who.id))
    return _query(svc, query_id)


@router.delete("/{query_id}/lease")
async def release_query(query_id: PathId, svc: Services, who: Supervisor) -> QueryPublic:
    """Give a leased query back to the queue."""
    await asyncio.wrap_future(svc.writer.release(query_id, who.id))
    return _query(svc, query_id)


@router.post("/{query_id}/answer", openapi_extra=request_body(AnswerCreate))
async def answer_query(
    query_id: PathId,
    svc: Services,
    who: Supervisor,
    body: Annotated[AnswerCreate, Depends(json_body(AnswerCreate))],
) -> AnswerPublic:
    """Label the query's center; the label propagates to its satellites at once."""
    result = await asyncio.wrap_future(svc.writer.answer(query_id, body.label, who.id))
    return AnswerPublic(query=_query(svc, query_id), changed=result["changed"])

"""The label query queue: most valuable first, leased to one supervisor at a time;
and a query's card, everything the labelling page shows for it in one round trip."""

from __future__ import annotations

import asyncio
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, Query, Response

from ...db.reads import QueryReads
from ...errors import NotFound
from ..bodies import json_body, request_body
from ..cards import query_card as build_card
from ..deps import INT64_MAX, PathId, QueriesDB, Services, StreamFilter, Supervisor
from ..public import query_public
from ..schemas import AnswerCreate, AnswerPublic, QueriesPublic, QueryCard, QueryPublic

__all__ = ["router"]

router = APIRouter(prefix="/api/v1/queries", tags=["queries"])


def _query(queries: QueryReads, query_id: int) -> QueryPublic:
    row = queries.get_query(query_id)
    if row is None:
        raise NotFound(f"no query {query_id}")
    return query_public(row)


@router.get("")
def list_queries(
    queries: QueriesDB,
    who: Supervisor,
    status: Literal["pending", "answered", "withdrawn"] | None = "pending",
    stream: StreamFilter = None,
    limit: int = Query(50, ge=1, le=1000),
    offset: int = Query(0, ge=0, le=INT64_MAX),
) -> QueriesPublic:
    """Queries, most valuable first: the largest cluster of unlabelled objects, then the oldest."""
    rows, total = queries.list_queries(status=status, stream=stream, limit=limit, offset=offset)
    return QueriesPublic(data=[query_public(r) for r in rows], count=len(rows), total=total)


@router.get("/{query_id}")
def get_query(query_id: PathId, queries: QueriesDB, who: Supervisor) -> QueryPublic:
    return _query(queries, query_id)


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
    return _query(svc.reads.queries, q["id"])


@router.post("/{query_id}/lease")
async def lease_query(query_id: PathId, svc: Services, who: Supervisor) -> QueryPublic:
    """Lease this query to the caller (409 if it is not pending or another supervisor holds it)."""
    await asyncio.wrap_future(svc.writer.lease(query_id, who.id))
    return _query(svc.reads.queries, query_id)


@router.delete("/{query_id}/lease")
async def release_query(query_id: PathId, svc: Services, who: Supervisor) -> QueryPublic:
    """Give a leased query back to the queue."""
    await asyncio.wrap_future(svc.writer.release(query_id, who.id))
    return _query(svc.reads.queries, query_id)


@router.post("/{query_id}/answer", openapi_extra=request_body(AnswerCreate))
async def answer_query(
    query_id: PathId,
    svc: Services,
    who: Supervisor,
    body: Annotated[AnswerCreate, Depends(json_body(AnswerCreate))],
) -> AnswerPublic:
    """Label the query's center; the label propagates to its satellites at once."""
    result = await asyncio.wrap_future(svc.writer.answer(query_id, body.label, who.id))
    return AnswerPublic(query=_query(svc.reads.queries, query_id), changed=result["changed"])


@router.get("/{query_id}/card")
def query_card(
    query_id: PathId,
    svc: Services,
    who: Supervisor,
    sample: Annotated[int, Query(ge=0, le=60, description="satellites to include")] = 12,
) -> QueryCard:
    """A query with its center, the center's pictures, the cluster's most informative
    member and a sample of its satellites (nearest first, far ones flagged)."""
    q = svc.reads.queries.get_query(query_id)
    if q is None:
        raise NotFound(f"no query {query_id}")
    return build_card(svc.reads, q, sample)

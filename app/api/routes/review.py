"""The review queue: a second look at the labels no human gave (issue 16).

``GET /review/next?stream=`` shows one object of one stream whose label is
``propagated`` or ``predicted``: most uncertain first, and every fifth verdict one drawn
at random among the rest (:mod:`app.db.reads.review` says the rule).
``POST /review/{object_id}`` gives a verdict:

* ``agree``: the label stays, and becomes a human label (as Prodigy's *accept* makes an
  annotation gold): a person has looked and said so. It goes to the writer as a relabel
  with the same label, so a center's satellites follow and the change is pushed; the
  object leaves the queue.
* ``correct``: the right label, stored by the writer as any relabel (it propagates from
  a center and is pushed live); the object leaves the queue.
* ``skip``: nothing changes; the reviewer is not shown that label again.

The verdict is recorded (:class:`app.db.reviews.ReviewStore`) once the writer has stored
what it changed. ``GET /review/stats`` gives the agreement rate per stream, overall, by
the label source shown and by why it was shown (uncertain or sampled), each with its
number of reviews and a 95 % interval, and ``GET /review`` the newest verdicts.
"""

from __future__ import annotations

import asyncio
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, Query
from sqlalchemy.exc import SQLAlchemyError

from oscl_core.exceptions import InvalidInputError

from ...clock import iso
from ...db.reads.review import MACHINE, ReviewReads
from ...db.reviews import ReviewStore, Verdict
from ...errors import Conflict, NotFound, Unavailable
from ...services.labelset import LabelSet, fold
from ...web.pictures import points_in
from ..bodies import json_body, request_body
from ..cards import similarity
from ..deps import INT64_MAX, PathId, Services, ServiceState, StreamFilter, Supervisor
from ..public import cloud_url, label_set_public, object_public, object_views, picture_url
from ..schemas import STREAM_PATTERN, CenterCard
from ..schemas.review import (
    ReviewCluster,
    ReviewCreate,
    ReviewItem,
    ReviewNext,
    ReviewPublic,
    ReviewStatsPublic,
    ReviewStreamStats,
)

__all__ = ["router"]

router = APIRouter(prefix="/api/v1/review", tags=["review"])

StreamName = Annotated[
    str, Query(pattern=STREAM_PATTERN, description="the stream to review (one at a time)")
]


def _reads(svc: ServiceState) -> ReviewReads:
    return ReviewReads(svc.reads.objects.engine)


def _stream(reads: ReviewReads, name: str) -> tuple[int, LabelSet]:
    found = reads.stream(name)
    if found is None:
        raise NotFound(f"no stream {name!r}")
    return found[0], LabelSet.from_json(found[1])


def _item(svc: ServiceState, object_id: int, reason: str) -> ReviewItem:
    objects, clusters = svc.reads.objects, svc.reads.clusters
    row = objects.get_object(object_id)
    if row is None:  # pragma: no cover - the queue names stored objects
        raise NotFound(f"no object {object_id}")
    media = objects.media_names(object_id)
    counted = points_in(objects, object_id) if "points" in media else None
    center = int(row["center_id"])
    sats = clusters.satellites_by_similarity(center)
    known = sorted(x for x in (similarity(d) for _, d in sats) if x is not None)
    crow = row if center == object_id else objects.get_object(center)
    cviews = (
        []
        if crow is None or center == object_id
        else object_views(center, crow["kind"], objects.media_names(center))
    )
    return ReviewItem(
        object=CenterCard(
            **object_public(row, media).model_dump(),
            views=object_views(object_id, row["kind"], media),
            preview=picture_url(object_id, "preview"),
            extent=None if counted is None else counted[1],
            points=None if counted is None else counted[0],
            cloud=cloud_url(object_id, media),
        ),
        reason=reason,
        cluster=ReviewCluster(
            center=center,
            size=len(sats) + 1,
            label=None if crow is None else crow["label"],
            label_source="pending" if crow is None else crow["label_source"],
            similarity=None if center == object_id else similarity(row["stored_delta"]),
            typical_similarity=known[len(known) // 2] if known else None,
            views=cviews,
        ),
    )


def _public(row: dict[str, Any], stream: str) -> ReviewPublic:
    return ReviewPublic(
        id=row["id"],
        object_id=row["object_id"],
        stream=stream,
        verdict=row["verdict"],
        reason=row["reason"],
        shown_label=row["shown_label"],
        shown_source=row["shown_source"],
        shown_confidence=row["shown_confidence"],
        label=row["label"],
        by=row.get("by"),
        created_at=iso(row["created_at"]) or "",
    )


@router.get("/next")
def next_review(
    svc: Services,
    who: Supervisor,
    stream: StreamName,
    pick: Annotated[
        Literal["uncertain", "sampled"] | None,
        Query(description="force the kind of pick (else the queue's rule)"),
    ] = None,
    skip: Annotated[
        list[int] | None,
        Query(description="object ids to pass over (a page's refused ones), at most 100"),
    ] = None,
) -> ReviewNext:
    """The label of ``stream`` the caller should look at next (``item`` null: none left)."""
    reads = _reads(svc)
    stream_id, labels = _stream(reads, stream)
    if skip is not None and len(skip) > 100:
        raise InvalidInputError(f"skip names {len(skip)} objects; at most 100")
    # (An id beyond 64 bits names no object; the driver could not even bind it.)
    passed = [i for i in skip or () if -INT64_MAX - 1 <= i <= INT64_MAX]
    found = reads.next_item(stream_id, who.id, pick, passed)
    return ReviewNext(
        stream=stream,
        item=None if found is None else _item(svc, found[0], found[1]),
        waiting=0 if found is None else found[3],
        labels=label_set_public(labels),
    )


@router.get("")
def list_reviews(
    svc: Services,
    who: Supervisor,
    stream: StreamName,
    limit: Annotated[int, Query(ge=1, le=200)] = 20,
) -> dict[str, Any]:
    """The stream's newest verdicts, newest first."""
    reads = _reads(svc)
    stream_id, _ = _stream(reads, stream)
    rows = reads.recent(stream_id, limit)
    return {"data": [_public(r, stream).model_dump() for r in rows], "count": len(rows)}


@router.get("/stats")
def review_stats(svc: Services, who: Supervisor, stream: StreamFilter = None) -> ReviewStatsPublic:
    """The agreement rate of every stream (or of ``stream``): overall, by the label
    source shown and by why it was shown, each with its number of reviews."""
    reads = _reads(svc)
    if stream is not None:
        _stream(reads, stream)
    rows = reads.stats(None if stream is None else [stream])
    return ReviewStatsPublic(data=[ReviewStreamStats(**r) for r in rows], count=len(rows))


@router.post("/{object_id}", openapi_extra=request_body(ReviewCreate))
async def give_verdict(
    object_id: PathId,
    svc: Services,
    who: Supervisor,
    body: Annotated[ReviewCreate, Depends(json_body(ReviewCreate))],
) -> ReviewPublic:
    """Agree with the label shown (it becomes a human label), correct it (a relabel that
    propagates and is pushed) or skip it; the verdict is recorded."""
    row = svc.reads.objects.get_object(object_id)
    if row is None:
        raise NotFound(f"no object {object_id}")
    label, source = row["label"], row["label_source"]
    if source not in MACHINE:
        said = "has no label yet" if source == "pending" else f"is labelled {label!r} by a human"
        raise Conflict(f"object {object_id} {said} now: there is nothing to review")
    if label != body.shown_label:
        raise Conflict(
            f"object {object_id} is labelled {label!r} now, not {body.shown_label!r} as "
            "shown: look at it again"
        )
    reads = _reads(svc)
    stream_id, labels = _stream(reads, row["stream"])
    if body.verdict == "correct":
        assert body.label is not None
        named = labels.resolve(body.label)
        if (named or body.label) == label or fold(body.label) == fold(label):
            raise InvalidInputError(
                f"{body.label!r} is the label shown ({label!r}): agree with it instead"
            )
    changed, after = 0, None
    if body.verdict != "skip":
        given = body.label if body.verdict == "correct" else label
        done = await asyncio.wrap_future(svc.writer.set_label(object_id, given, who.id))
        changed, after = int(done["changed"]), done["object"]
    stored = None if after is None or body.verdict != "correct" else after.get("label")
    verdict = Verdict(
        stream_id=stream_id,
        object_id=object_id,
        user_id=who.id,
        verdict=body.verdict,
        reason=body.reason,
        shown_label=label,
        shown_source=source,
        shown_confidence=row.get("label_confidence"),
        label=stored,
    )
    try:
        review_id, at = ReviewStore(svc.accounts.engine).record(verdict)
    except SQLAlchemyError as exc:
        kept = "" if body.verdict == "skip" else f"; the label of object {object_id} is stored"
        raise Unavailable(f"the verdict could not be stored ({type(exc).__name__}){kept}") from exc
    out = _public(
        {**verdict.__dict__, "id": review_id, "created_at": at, "by": who.name}, row["stream"]
    )
    return out.model_copy(update={"changed": changed, "object": after})

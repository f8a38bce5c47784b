"""``GET /api/v1/metrics/timeline``: the history per time bucket (``app.web.timeline``),
replayed from the event log: objects, queries asked and answered, labels by source,
clusters and, with ground truth, accuracy and V-measure; and the accuracy against the
human answers given."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from ..deps import Services, SignedIn, StreamFilter, known_stream, one_stream

__all__ = ["router"]

router = APIRouter(prefix="/api/v1/metrics", tags=["operations"])


@router.get("/timeline")
def timeline(svc: Services, who: SignedIn, stream: StreamFilter = None) -> dict[str, Any]:
    """The history per time bucket, replayed from the event log (cached by last event id).

    Each bucket has the objects posted (and per minute), queries asked, answered,
    withdrawn and reopened in it, and at its end: labels by source, pending queries,
    clusters, and over objects with a ground truth ``accuracy`` (label equals the
    truth; pending counts as wrong), ``accuracy_labelled`` (among labelled ones) and
    ``v_measure`` (clusters against truths). Beside the buckets: ``answers`` (human
    answers given so far) and ``by_answers``, the accuracy against them
    (``[{answers, accuracy}]``, one point per answer count, at most 300).
    ``?stream=`` replays that stream's events only (each stream's timeline is kept).
    """
    stream = one_stream(who, stream)
    known_stream(svc, stream)
    tl = svc.timelines.of(stream)
    events, objects = svc.reads.events, svc.reads.objects
    with tl.lock:
        tl.advance(
            lambda after, limit: events.events_after(after, limit, stream),
            objects.ground_truths_between,
        )
        return tl.series()

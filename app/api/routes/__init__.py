"""One router per resource, under ``/api/v1`` (``/healthz`` beside it).

``objects`` (robots post, supervisors relabel) with their ``pictures``; ``queries``
(the queue, leases, answers and the label card); ``clusters``; ``streams`` and their
label sets, with ``labels_io`` (export and import of a stream's labels); ``auth``
(tokens, the browser session) and ``me`` (one's own answers); ``admin`` (accounts
and robot keys); ``stats`` (liveness, counts, labels in use) and ``metrics`` (the
dashboard's timeline); ``events`` (the WebSocket); ``review`` (a second look at the
labels no human gave). The routes read through :mod:`app.db.reads`, write through the
writer and serialise with :mod:`app.api.public`.
"""

from __future__ import annotations

from fastapi import APIRouter

from . import (
    admin,
    auth,
    clusters,
    events,
    labels_io,
    me,
    metrics,
    objects,
    pictures,
    queries,
    review,
    stats,
    streams,
)

__all__ = ["ROUTERS"]

# In the order the app includes them.
ROUTERS: tuple[APIRouter, ...] = tuple(
    m.router
    for m in (
        objects,
        queries,
        streams,
        labels_io,
        auth,
        admin,
        stats,
        events,
        pictures,
        me,
        clusters,
        metrics,
        review,
    )
)

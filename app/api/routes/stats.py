"""Liveness (with the store's health) and counts."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter
from fastapi.responses import JSONResponse

from ...services.labelset import LabelSet
from ...services.remote import RemoteFeatureService
from ..deps import ObjectsDB, Services, SignedIn, StreamFilter, known_stream, one_stream
from ..schemas import StatsPublic

__all__ = ["router"]

router = APIRouter(tags=["operations"])


@router.get("/healthz")
async def healthz(svc: Services) -> JSONResponse:
    """Liveness, and how writes to the store go.

    ``status`` is ``ok`` (200) while the process answers and its writer thread runs,
    ``down`` (503) if that thread has ended: only then would a restart help. A store
    that refuses writes (disk full, read-only, unreachable) leaves the process alive
    and says so in ``store``: ``{"status": "failing", "problem": ..., "since": ...,
    "failures": ...}`` from the first refused commit to the next one that succeeds.
    On SQLite, ``wal_checkpoints`` reports the background WAL checkpoints the same
    way: while they fail (a full disk) the WAL file only grows. A writer that another
    took the store over from (``app.db.ownership``) takes no more writes: ``down``
    (503), ``writer`` is ``fenced``. With a worker pool (``OSCL_BROKER_URL``),
    ``feature_broker`` says whether the broker is reachable, the jobs waiting and the
    workers consuming them; a broker that is down leaves ``status`` ``ok`` (objects
    with a feature vector are still taken; crops get 503 until it is back).
    """
    running = svc.writer.running
    fenced = svc.writer.fenced is not None
    up = running and not fenced
    body: dict[str, Any] = {
        "status": "ok" if up else "down",
        "writer": "fenced" if fenced else "running" if running else "stopped",
        "writer_backlog": svc.writer.backlog,
        "store": svc.writer.health.public(),
    }
    if svc.checkpointer is not None:
        body["wal_checkpoints"] = svc.checkpointer.health.public()
    if isinstance(svc.features, RemoteFeatureService):
        body["feature_broker"] = svc.features.health()
    return JSONResponse(body, status_code=200 if up else 503)


@router.get("/api/v1/stats")
def stats(svc: Services, who: SignedIn, stream: StreamFilter = None) -> StatsPublic:
    """Objects, clusters, queries asked/answered/pending/withdrawn, labels by source:
    of every stream, or of ``stream`` only (404 for a stream that does not exist;
    ``last_event_id`` is then that stream's newest event)."""
    stream = one_stream(who, stream)
    known_stream(svc, stream)
    return StatsPublic(
        **svc.reads.streams.stats(stream),
        writer_backlog=svc.writer.backlog,
        websocket_clients=svc.hub.clients,
    )


@router.get("/api/v1/labels")
def labels(
    svc: Services, objects: ObjectsDB, who: SignedIn, stream: StreamFilter = None
) -> dict[str, Any]:
    """Human labels in use, most frequent first (the UI offers them as shortcuts).

    With ``stream``, every label of its label set is listed too (``count`` 0 if none
    uses it yet), each with its fixed ``key`` (1–9 or null) and ``colour``.
    """
    stream = one_stream(who, stream)
    known = objects.known_labels(stream)
    data: list[dict[str, Any]] = [{"label": lab, "count": n} for lab, n in known]
    row = next((r for r in svc.repo.streams() if r["name"] == stream), None) if stream else None
    if row is not None:
        label_set = LabelSet.from_json(row.get("label_set"))
        counts = dict(known)
        data = [
            {"label": d.name, "count": counts.pop(d.name, 0), "key": d.key, "colour": d.colour}
            for d in label_set.labels
        ]
        data.sort(key=lambda x: -x["count"])
        data += [
            {"label": lab, "count": n, "key": None, "colour": None}
            for lab, n in known
            if lab in counts
        ]
    return {"data": data, "count": len(data)}

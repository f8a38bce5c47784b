"""Liveness and counts."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from ..deps import Services, SignedIn
from ..schemas import StatsPublic

__all__ = ["router"]

router = APIRouter(tags=["operations"])


@router.get("/healthz")
def healthz(svc: Services) -> dict[str, Any]:
    """Liveness: the process answers and its writer thread runs."""
    return {"status": "ok", "writer_backlog": svc.writer.backlog}


@router.get("/api/v1/stats")
def stats(svc: Services, who: SignedIn) -> StatsPublic:
    """Objects, clusters, queries asked/answered/pending/withdrawn, labels by source."""
    return StatsPublic(
        **svc.repo.stats(), writer_backlog=svc.writer.backlog, websocket_clients=svc.hub.clients
    )


@router.get("/api/v1/labels")
def labels(svc: Services, who: SignedIn, stream: str | None = None) -> dict[str, Any]:
    """Human labels in use, most frequent first (the UI offers them as shortcuts)."""
    known = svc.repo.known_labels(stream)
    return {"data": [{"label": lab, "count": n} for lab, n in known], "count": len(known)}

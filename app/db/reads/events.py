"""Reads of the event log: the events after an id, as they are pushed.

A cursor is the last id seen, for every stream at once: ids become visible in id order,
on PostgreSQL across writers too (each commit numbers its events under one lock,
:mod:`app.db.ids`), so the events after a cursor never include one committed before it
that was not visible yet. The WebSocket replay (``?after=``) and the relay of each process
(:mod:`app.services.relay`) read through :meth:`EventReads.events_after`.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from typing import Any

from sqlalchemy import Engine, func, select

from ...clock import aware
from ..tables import events_t, streams_t

__all__ = ["EventReads"]


class EventReads:
    """The logged events (ids only grow, in commit order: a cursor is the last id seen)."""

    def __init__(self, engine: Engine) -> None:
        self.engine = engine

    def last_event_id(self) -> int:
        """The id of the newest logged event (0 when the log is empty)."""
        with self.engine.connect() as conn:
            return int(conn.execute(select(func.coalesce(func.max(events_t.c.id), 0))).scalar_one())

    def events_after(
        self, after: int, limit: int, stream: str | None = None
    ) -> list[dict[str, Any]]:
        """Logged events with id > ``after``, oldest first, as they are pushed."""
        e, s = events_t, streams_t
        stmt = (
            select(e.c.id, e.c.type, e.c.data, e.c.created_at, s.c.name.label("stream"))
            .outerjoin(s, s.c.id == e.c.stream_id)
            .where(e.c.id > after)
            .order_by(e.c.id)
            .limit(limit)
        )
        if stream is not None:
            stmt = stmt.where(s.c.name == stream)
        with self.engine.connect() as conn:
            rows = conn.execute(stmt).all()
        return [
            {
                "id": int(r.id),
                "type": r.type,
                "stream": r.stream,
                "time": aware(r.created_at).isoformat(),  # type: ignore[union-attr]
                "data": json.loads(r.data),
            }
            for r in rows
        ]

    def iter_events(self, batch: int = 5000) -> Iterator[dict[str, Any]]:
        last = 0
        while True:
            rows = self.events_after(last, batch)
            yield from rows
            if len(rows) < batch:
                return
            last = rows[-1]["id"]

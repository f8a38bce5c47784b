"""Reads of the label queries: one, or a page of them most valuable first."""

from __future__ import annotations

from typing import Any

from sqlalchemy import Engine, func, select

from ..tables import queries_t, streams_t, users_t

__all__ = ["QueryReads"]


class QueryReads:
    """Queries with their stream's name and the names of who holds and who answered them
    (``leased_by_name``, ``answered_by_name``)."""

    def __init__(self, engine: Engine) -> None:
        self.engine = engine

    def get_query(self, query_id: int) -> dict[str, Any] | None:
        rows = self._queries(queries_t.c.id == query_id, limit=1, offset=0)
        return rows[0] if rows else None

    def list_queries(
        self, *, status: str | None, stream: str | None, limit: int, offset: int
    ) -> tuple[list[dict[str, Any]], int]:
        """Queries, most valuable first (priority, else the unlabelled cluster; then oldest)."""
        q = queries_t
        conds = []
        if status is not None:
            conds.append(q.c.status == status)
        if stream is not None:
            conds.append(
                q.c.stream_id
                == select(streams_t.c.id).where(streams_t.c.name == stream).scalar_subquery()
            )
        with self.engine.connect() as conn:
            total = int(
                conn.execute(select(func.count()).select_from(q).where(*conds)).scalar_one()
            )
        return self._queries(*conds, limit=limit, offset=offset), total

    def _queries(self, *conds: Any, limit: int, offset: int) -> list[dict[str, Any]]:
        q, s, u = queries_t, streams_t, users_t
        lessee = u.alias("lessee")
        answerer = u.alias("answerer")
        stmt = (
            select(
                q,
                s.c.name.label("stream"),
                lessee.c.name.label("leased_by_name"),
                answerer.c.name.label("answered_by_name"),
            )
            .join(s, s.c.id == q.c.stream_id)
            .outerjoin(lessee, lessee.c.id == q.c.leased_by)
            .outerjoin(answerer, answerer.c.id == q.c.answered_by)
            .where(*conds)
            .order_by(func.coalesce(q.c.priority, q.c.cluster_size).desc(), q.c.id)
            .limit(limit)
            .offset(offset)
        )
        with self.engine.connect() as conn:
            return [dict(r) for r in conn.execute(stmt).mappings()]

"""Reads of clusters: centers with their member counts, a cluster's satellites by
similarity, and the typical similarity of a stream's satellites."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from sqlalchemy import Engine, case, func, select

from ..tables import SOURCES, objects_t, queries_t, streams_t

__all__ = ["ClusterReads"]


class ClusterReads:
    """Clusters, named by their center's object id."""

    def __init__(self, engine: Engine) -> None:
        self.engine = engine

    def list_clusters(
        self,
        *,
        stream: str | None = None,
        label_source: str | None = None,
        sort: str = "size",
        limit: int = 50,
        offset: int = 0,
        streams: Sequence[str] | None = None,
    ) -> tuple[list[dict[str, Any]], int]:
        """Clusters (centers) with their member counts by label source, and the total
        (of ``stream`` and of ``streams`` if given).

        ``label_source`` filters on the center's own source (the cluster's label);
        ``sort`` is ``size`` (most members first), ``pending`` (most members without a
        label first) or ``recent`` (the newest member first). One GROUP BY over the
        objects (``ix_objects_center``) per call.
        """
        o, s, q = objects_t, streams_t, queries_t
        is_human = case((o.c.label_source == "human", 1), else_=0)
        is_prop = case((o.c.label_source == "propagated", 1), else_=0)
        is_pred = case((o.c.label_source == "predicted", 1), else_=0)
        is_pending = case((o.c.label_source == "pending", 1), else_=0)
        members = (
            select(
                o.c.center_id.label("cid"),
                func.count().label("size"),
                func.sum(is_human).label("human"),
                func.sum(is_prop).label("propagated"),
                func.sum(is_pred).label("predicted"),
                func.sum(is_pending).label("pending"),
                func.max(o.c.id).label("newest"),
            )
            .group_by(o.c.center_id)
            .subquery()
        )
        c = o.alias("c")
        open_q = (
            select(q.c.object_id, func.max(q.c.id).label("query_id"))
            .where(q.c.status == "pending")
            .group_by(q.c.object_id)
            .subquery()
        )
        conds: list[Any] = [c.c.role == 1]
        if stream is not None:
            conds.append(s.c.name == stream)
        if streams is not None:
            conds.append(s.c.name.in_(streams))
        if label_source is not None:
            conds.append(c.c.label_source == label_source)
        order = {
            "size": (members.c.size.desc(), c.c.id),
            "pending": (members.c.pending.desc(), members.c.size.desc(), c.c.id),
            "recent": (members.c.newest.desc(), c.c.id),
        }[sort]
        base = (
            select(
                c.c.id,
                c.c.kind,
                c.c.label,
                c.c.label_source,
                c.c.label_confidence,
                c.c.created_at,
                s.c.name.label("stream"),
                members.c.size,
                members.c.human,
                members.c.propagated,
                members.c.predicted,
                members.c.pending,
                members.c.newest,
                open_q.c.query_id,
            )
            .join(members, members.c.cid == c.c.id)
            .join(s, s.c.id == c.c.stream_id)
            .outerjoin(open_q, open_q.c.object_id == c.c.id)
            .where(*conds)
        )
        with self.engine.connect() as conn:
            total = int(
                conn.execute(
                    select(func.count())
                    .select_from(c)
                    .join(s, s.c.id == c.c.stream_id)
                    .where(*conds)
                ).scalar_one()
            )
            rows = conn.execute(base.order_by(*order).limit(limit).offset(offset)).mappings()
            return [dict(r) for r in rows], total

    def cluster_counts(self, center_id: int) -> dict[str, int]:
        """How many members of one cluster (its center included) have each label source."""
        o = objects_t
        with self.engine.connect() as conn:
            rows = conn.execute(
                select(o.c.label_source, func.count())
                .where(o.c.center_id == center_id)
                .group_by(o.c.label_source)
            ).all()
        found = {str(r[0]): int(r[1]) for r in rows}
        return {k: found.get(k, 0) for k in SOURCES}

    def satellites_by_similarity(self, center_id: int) -> list[tuple[int, float | None]]:
        """``(object id, stored δ)`` of a center's satellites, most similar (smallest δ) first."""
        o = objects_t
        with self.engine.connect() as conn:
            rows = conn.execute(
                select(o.c.id, o.c.stored_delta)
                .where(o.c.center_id == center_id, o.c.id != center_id)
                .order_by(o.c.stored_delta, o.c.id)
            ).all()
        return [(int(r[0]), None if r[1] is None else float(r[1])) for r in rows]

    def typical_delta(self, stream: str) -> float | None:
        """The median stored δ of a stream's satellites (None before any satellite)."""
        o, s = objects_t, streams_t
        base = (
            select(o.c.stored_delta)
            .join(s, s.c.id == o.c.stream_id)
            .where(s.c.name == stream, o.c.role != 1, o.c.stored_delta.is_not(None))
        )
        with self.engine.connect() as conn:
            n = int(conn.execute(select(func.count()).select_from(base.subquery())).scalar() or 0)
            if n == 0:
                return None
            mid = conn.execute(base.order_by(o.c.stored_delta).offset(n // 2).limit(1)).scalar()
        return None if mid is None else float(mid)

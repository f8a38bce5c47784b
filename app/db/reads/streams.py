"""Reads of whole streams: their summaries and counts, and the pages of an export
and the rows an import names."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from sqlalchemy import Engine, case, func, select

from ..tables import SOURCES, answers_t, events_t, objects_t, queries_t, streams_t, users_t

__all__ = ["StreamReads"]


class StreamReads:
    """Streams as the routes, the pages and the label transfer read them."""

    def __init__(self, engine: Engine) -> None:
        self.engine = engine

    def stream_summaries(self) -> list[dict[str, Any]]:
        """Every stream with its stored parameters, label set, archived time, object
        count, human-labelled count and open queries."""
        st, o, q = streams_t, objects_t, queries_t
        is_human = case((o.c.label_source == "human", 1), else_=0)
        n_objects = (
            select(o.c.stream_id, func.count().label("n"), func.sum(is_human).label("h"))
            .group_by(o.c.stream_id)
            .subquery()
        )
        n_open = (
            select(q.c.stream_id, func.count().label("n"))
            .where(q.c.status == "pending")
            .group_by(q.c.stream_id)
            .subquery()
        )
        stmt = (
            select(
                st.c.name,
                st.c.params,
                st.c.dim,
                st.c.created_at,
                st.c.label_set,
                st.c.archived_at,
                func.coalesce(n_objects.c.n, 0).label("objects"),
                func.coalesce(n_objects.c.h, 0).label("human"),
                func.coalesce(n_open.c.n, 0).label("pending_queries"),
            )
            .outerjoin(n_objects, n_objects.c.stream_id == st.c.id)
            .outerjoin(n_open, n_open.c.stream_id == st.c.id)
            .order_by(st.c.name)
        )
        with self.engine.connect() as conn:
            return [dict(r) for r in conn.execute(stmt).mappings()]

    def label_counts(self, stream: str) -> dict[str, dict[str, int]]:
        """``label → {label source: objects}`` in one stream (labelled objects only)."""
        o, s = objects_t, streams_t
        stmt = (
            select(o.c.label, o.c.label_source, func.count())
            .join(s, s.c.id == o.c.stream_id)
            .where(s.c.name == stream, o.c.label.is_not(None))
            .group_by(o.c.label, o.c.label_source)
        )
        out: dict[str, dict[str, int]] = {}
        with self.engine.connect() as conn:
            for label, source, n in conn.execute(stmt):
                out.setdefault(str(label), {})[str(source)] = int(n)
        return out

    def stats(self, stream: str | None = None) -> dict[str, Any]:
        """Counts of objects, clusters, queries and labels: of one stream, or of all."""
        o, q, e, st = objects_t, queries_t, events_t, streams_t
        o_in: list[Any] = []
        q_in: list[Any] = []
        e_in: list[Any] = []
        s_in: list[Any] = []
        if stream is not None:
            sid = select(st.c.id).where(st.c.name == stream).scalar_subquery()
            o_in, q_in, e_in, s_in = (
                [o.c.stream_id == sid],
                [q.c.stream_id == sid],
                [e.c.stream_id == sid],
                [st.c.name == stream],
            )
        with self.engine.connect() as conn:
            n_objects = int(
                conn.execute(select(func.count()).select_from(o).where(*o_in)).scalar_one()
            )
            clusters = int(
                conn.execute(
                    select(func.count()).select_from(o).where(o.c.role == 1, *o_in)
                ).scalar_one()
            )
            by_status: dict[str, int] = dict(
                conn.execute(
                    select(q.c.status, func.count()).where(*q_in).group_by(q.c.status)
                ).all()
            )
            by_source: dict[str, int] = dict(
                conn.execute(
                    select(o.c.label_source, func.count()).where(*o_in).group_by(o.c.label_source)
                ).all()
            )
            streams = int(
                conn.execute(select(func.count()).select_from(st).where(*s_in)).scalar_one()
            )
            last_event = int(
                conn.execute(select(func.coalesce(func.max(e.c.id), 0)).where(*e_in)).scalar_one()
            )
        answered = int(by_status.get("answered", 0))
        pending = int(by_status.get("pending", 0))
        withdrawn = int(by_status.get("withdrawn", 0))
        return {
            "objects": n_objects,
            "clusters": clusters,
            "streams": streams,
            "queries": {
                "asked": answered + pending + withdrawn,
                "answered": answered,
                "pending": pending,
                "withdrawn": withdrawn,
            },
            "labels": {k: int(by_source.get(k, 0)) for k in SOURCES},
            "last_event_id": last_event,
        }

    # ---- label export and import (app.api.routes.labels_io)
    def export_page(self, stream: str, after: int, limit: int) -> list[dict[str, Any]]:
        """One page of a stream's objects, id > ``after``, for an export.

        Each row: the object's columns, ``labelled_by_name`` and ``labelled_at`` (its
        latest answer or relabel: who gave a human label and when), ``preannotation``
        (the latest imported suggestion) and ``center_ref`` (its center's source_ref).
        Keyset paging on the primary key: each page costs the same, however deep.
        """
        o, s, u, a = objects_t, streams_t, users_t, answers_t
        with self.engine.connect() as conn:
            ids = list(
                conn.execute(
                    select(o.c.id)
                    .join(s, s.c.id == o.c.stream_id)
                    .where(s.c.name == stream, o.c.id > after)
                    .order_by(o.c.id)
                    .limit(limit)
                ).scalars()
            )
            if not ids:
                return []
            said = (
                select(a.c.object_id, func.max(a.c.id).label("aid"))
                .where(a.c.object_id.in_(ids), a.c.action.in_(("answer", "relabel")))
                .group_by(a.c.object_id)
                .subquery()
            )
            given = (
                select(a.c.object_id, func.max(a.c.id).label("gid"))
                .where(a.c.object_id.in_(ids), a.c.action == "suggest")
                .group_by(a.c.object_id)
                .subquery()
            )
            said_a, given_a, c = a.alias("said_a"), a.alias("given_a"), o.alias("c")
            stmt = (
                select(
                    o,
                    u.c.name.label("labelled_by_name"),
                    said_a.c.created_at.label("labelled_at"),
                    given_a.c.label.label("preannotation"),
                    c.c.source_ref.label("center_ref"),
                )
                .outerjoin(u, u.c.id == o.c.labelled_by)
                .outerjoin(said, said.c.object_id == o.c.id)
                .outerjoin(said_a, said_a.c.id == said.c.aid)
                .outerjoin(given, given.c.object_id == o.c.id)
                .outerjoin(given_a, given_a.c.id == given.c.gid)
                .outerjoin(c, c.c.id == o.c.center_id)
                .where(o.c.id.in_(ids))
                .order_by(o.c.id)
            )
            return [dict(r) for r in conn.execute(stmt).mappings()]

    def stream_objects(
        self, stream: str, *, ids: Sequence[int] = (), refs: Sequence[str] = ()
    ) -> list[dict[str, Any]]:
        """``id``, ``source_ref``, ``label``, ``label_source`` of a stream's objects that
        have one of ``ids`` or ``source_ref`` in ``refs`` (for an import to find its rows)."""
        o, s = objects_t, streams_t
        cols = (o.c.id, o.c.source_ref, o.c.label, o.c.label_source)
        out: list[dict[str, Any]] = []
        with self.engine.connect() as conn:
            stream_id = select(s.c.id).where(s.c.name == stream).scalar_subquery()
            for column, values in ((o.c.id, list(ids)), (o.c.source_ref, list(refs))):
                # IN lists in chunks: SQLite binds at most 32,766 parameters a statement.
                for k in range(0, len(values), 5000):
                    chunk = values[k : k + 5000]
                    stmt = select(*cols).where(o.c.stream_id == stream_id, column.in_(chunk))
                    out.extend(dict(r) for r in conn.execute(stmt).mappings())
        return out

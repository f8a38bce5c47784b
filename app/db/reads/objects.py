"""Reads of objects: one or a page of them with their stream and pending suggestion,
a cluster's members, their media and vectors, and the answers given about them."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray
from sqlalchemy import Connection, Engine, func, select

from ..tables import answers_t, features_t, media_t, objects_t, queries_t, streams_t, users_t

__all__ = ["ObjectReads"]


class ObjectReads:
    """Objects as the routes and pages read them, on short connections of ``engine``.

    Each object comes as a dict of its columns with ``stream`` (its stream's name),
    ``query_id`` (the newest query about it) and, while its center's query is
    pending, ``suggested_label``, ``suggested_similarity`` and ``suggested_from``.
    """

    def __init__(self, engine: Engine) -> None:
        self.engine = engine

    def get_object(self, object_id: int) -> dict[str, Any] | None:
        """One object with its stream name and, if its label is pending, the suggestion."""
        with self.engine.connect() as conn:
            rows = self._objects(conn, [object_id])
        return rows[0] if rows else None

    def list_objects(
        self,
        *,
        stream: str | None,
        after: int,
        limit: int,
        label_source: str | None = None,
        streams: Sequence[str] | None = None,
    ) -> list[dict[str, Any]]:
        """A page of objects, id > ``after``: of ``stream`` and of ``streams`` if given."""
        o = objects_t
        stmt = select(o.c.id).where(o.c.id > after).order_by(o.c.id).limit(limit)
        if stream is not None or streams is not None:
            stmt = stmt.join(streams_t, streams_t.c.id == o.c.stream_id)
        if stream is not None:
            stmt = stmt.where(streams_t.c.name == stream)
        if streams is not None:
            stmt = stmt.where(streams_t.c.name.in_(streams))
        if label_source is not None:
            stmt = stmt.where(o.c.label_source == label_source)
        with self.engine.connect() as conn:
            ids = list(conn.execute(stmt).scalars())
            return self._objects(conn, ids)

    def cluster_members(self, center_id: int, limit: int, after: int = 0) -> list[dict[str, Any]]:
        """The center (on the first page, ``after`` = 0), then its satellites by id.

        A center usually has older satellites (it stole them), so id order alone
        would not put it first. ``after`` is the last id a client saw: the center's
        own id means "the satellites from the start", any other id pages on after it.
        """
        o = objects_t
        first = after == 0
        start = 0 if after == center_id else after
        with self.engine.connect() as conn:
            ids = list(
                conn.execute(
                    select(o.c.id)
                    .where(o.c.center_id == center_id, o.c.id != center_id, o.c.id > start)
                    .order_by(o.c.id)
                    .limit(limit - 1 if first else limit)
                ).scalars()
            )
            wanted = [center_id, *ids] if first else ids
            rows = {r["id"]: r for r in self._objects(conn, wanted)}
        return [rows[i] for i in wanted if i in rows]

    def objects_by_id(self, ids: Sequence[int]) -> list[dict[str, Any]]:
        """Several objects as :meth:`get_object` returns them, in id order."""
        with self.engine.connect() as conn:
            return self._objects(conn, list(ids))

    def _objects(self, conn: Connection, ids: Sequence[int]) -> list[dict[str, Any]]:
        if not ids:
            return []
        o, q, s = objects_t, queries_t, streams_t
        pending = (
            select(q.c.object_id, q.c.suggested_label, q.c.suggested_similarity, q.c.suggested_from)
            .where(q.c.status == "pending")
            .subquery()
        )
        asked = (
            select(q.c.object_id, func.max(q.c.id).label("query_id"))
            .group_by(q.c.object_id)
            .subquery()
        )
        stmt = (
            select(
                o,
                s.c.name.label("stream"),
                pending.c.suggested_label,
                pending.c.suggested_similarity,
                pending.c.suggested_from,
                asked.c.query_id,
            )
            .join(s, s.c.id == o.c.stream_id)
            .outerjoin(pending, pending.c.object_id == o.c.center_id)
            .outerjoin(asked, asked.c.object_id == o.c.id)
            .where(o.c.id.in_(list(ids)))
            .order_by(o.c.id)
        )
        return [dict(r) for r in conn.execute(stmt).mappings()]

    # ---- media and vectors
    def get_media(self, object_id: int, name: str) -> tuple[str, bytes] | None:
        m = media_t
        with self.engine.connect() as conn:
            row = conn.execute(
                select(m.c.content_type, m.c.data).where(
                    m.c.object_id == object_id, m.c.name == name
                )
            ).first()
        return None if row is None else (str(row[0]), bytes(row[1]))

    def media_names(self, object_id: int) -> list[str]:
        with self.engine.connect() as conn:
            return list(
                conn.execute(
                    select(media_t.c.name).where(media_t.c.object_id == object_id)
                ).scalars()
            )

    def media_names_of(self, object_ids: Sequence[int]) -> dict[int, list[str]]:
        """:meth:`media_names` of several objects in one query (an object without any: [])."""
        out: dict[int, list[str]] = {int(i): [] for i in object_ids}
        if not out:
            return out
        with self.engine.connect() as conn:
            rows = conn.execute(
                select(media_t.c.object_id, media_t.c.name)
                .where(media_t.c.object_id.in_(list(out)))
                .order_by(media_t.c.object_id, media_t.c.name)
            ).all()
        for oid, name in rows:
            out[int(oid)].append(str(name))
        return out

    def media_sizes(self, ids: Sequence[int], name: str) -> dict[int, int]:
        """Bytes of each object's ``name`` media, without reading it (a cloud's size)."""
        m = media_t
        out: dict[int, int] = {}
        with self.engine.connect() as conn:
            for i in range(0, len(ids), 500):
                rows = conn.execute(
                    select(m.c.object_id, func.length(m.c.data)).where(
                        m.c.object_id.in_([int(x) for x in ids[i : i + 500]]), m.c.name == name
                    )
                ).all()
                out.update((int(r[0]), int(r[1] or 0)) for r in rows)
        return out

    def media_of(self, ids: Sequence[int], name: str) -> dict[int, bytes]:
        """``object id → data`` of the objects among ``ids`` that have media ``name``."""
        m = media_t
        if not ids:
            return {}
        with self.engine.connect() as conn:
            rows = conn.execute(
                select(m.c.object_id, m.c.data).where(
                    m.c.object_id.in_(list(ids)), m.c.name == name
                )
            ).all()
        return {int(r[0]): bytes(r[1]) for r in rows}

    def feature_vector(self, object_id: int) -> NDArray[Any] | None:
        """An object's stored feature vector (as the clusterer saw it), or ``None``."""
        f = features_t
        with self.engine.connect() as conn:
            row = conn.execute(
                select(f.c.dtype, f.c.data).where(f.c.object_id == object_id)
            ).first()
        if row is None:
            return None
        return np.frombuffer(bytes(row[1]), dtype=np.dtype(str(row[0])).newbyteorder("<"))

    def ground_truths_between(self, after: int, upto: int) -> dict[int, str]:
        """``object id → ground truth`` for objects with ``after < id ≤ upto`` that carry one."""
        o = objects_t
        with self.engine.connect() as conn:
            rows = conn.execute(
                select(o.c.id, o.c.ground_truth).where(
                    o.c.id > after, o.c.id <= upto, o.c.ground_truth.is_not(None)
                )
            ).all()
        return {int(r[0]): str(r[1]) for r in rows}

    # ---- answers
    def answers_of(self, object_id: int) -> list[dict[str, Any]]:
        a, u = answers_t, users_t
        with self.engine.connect() as conn:
            rows = conn.execute(
                select(a, u.c.name.label("user"))
                .outerjoin(u, u.c.id == a.c.user_id)
                .where(a.c.object_id == object_id)
                .order_by(a.c.id)
            ).mappings()
            return [dict(r) for r in rows]

    def answers_by_user(
        self, user_id: int, limit: int, stream: str | None = None
    ) -> list[dict[str, Any]]:
        """A user's answers and relabels, newest first, with each object's label now and
        the latest human action on it (``latest_action``, ``latest_id``: was it undone or
        changed since?)."""
        a, o, s = answers_t, objects_t, streams_t
        latest = (
            select(a.c.object_id, func.max(a.c.id).label("latest_id"))
            .group_by(a.c.object_id)
            .subquery()
        )
        stmt = (
            select(
                a.c.id,
                a.c.object_id,
                a.c.query_id,
                a.c.action,
                a.c.label,
                a.c.created_at,
                o.c.kind,
                o.c.label.label("current_label"),
                o.c.label_source.label("current_source"),
                s.c.name.label("stream"),
                latest.c.latest_id,
            )
            .join(o, o.c.id == a.c.object_id)
            .join(s, s.c.id == o.c.stream_id)
            .join(latest, latest.c.object_id == a.c.object_id)
            .where(a.c.user_id == user_id, a.c.action.in_(("answer", "relabel")))
            .order_by(a.c.id.desc())
            .limit(limit)
        )
        if stream is not None:
            stmt = stmt.where(s.c.name == stream)
        with self.engine.connect() as conn:
            rows = [dict(r) for r in conn.execute(stmt).mappings()]
            later = {int(r["latest_id"]) for r in rows if r["latest_id"] != r["id"]}
            actions = {}
            if later:
                actions = dict(
                    conn.execute(select(a.c.id, a.c.action).where(a.c.id.in_(later))).all()
                )
        for r in rows:
            r["latest_action"] = actions.get(r["latest_id"], r["action"])
        return rows

    def known_labels(self, stream: str | None = None, limit: int = 100) -> list[tuple[str, int]]:
        """Human labels in use, most frequent first (for the UI's shortcuts)."""
        o = objects_t
        stmt = (
            select(o.c.label, func.count().label("n"))
            .where(o.c.label_source == "human")
            .group_by(o.c.label)
            .order_by(func.count().desc(), o.c.label)
            .limit(limit)
        )
        if stream is not None:
            stmt = stmt.join(streams_t, streams_t.c.id == o.c.stream_id).where(
                streams_t.c.name == stream
            )
        with self.engine.connect() as conn:
            return [(str(r[0]), int(r[1])) for r in conn.execute(stmt)]

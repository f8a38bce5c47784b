"""All SQL of the service (STYLE 9): reads for the routes, bulk writes for the writer.

Reads open their own short connections (WAL lets them run beside the writer).
Writes of the learning loop happen only in :meth:`Repository.write`, called by the
single writer thread with everything one group commit changes.
"""

from __future__ import annotations

import json
import secrets
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

import numpy as np
from numpy.typing import NDArray
from sqlalchemy import (
    Connection,
    Engine,
    Table,
    bindparam,
    case,
    func,
    insert,
    select,
    text,
    update,
)
from sqlalchemy.exc import IntegrityError

from oscl_core._store import RowStore

from ..errors import Conflict, NotOwner
from .models import (
    Answer,
    ApiKey,
    Event,
    Feature,
    Media,
    Object,
    Query,
    Stream,
    Token,
    User,
    WriterLease,
)
from .ownership import LEASE_ID

__all__ = ["SOURCES", "GraphRows", "Repository", "WriteSet", "utcnow"]

# Where a label comes from (oscl_core.learner.Label.source), in the order pages show them.
SOURCES = ("human", "propagated", "predicted", "pending")

objects_t: Table = Object.__table__  # type: ignore[assignment]
features_t: Table = Feature.__table__  # type: ignore[assignment]
media_t: Table = Media.__table__  # type: ignore[assignment]
queries_t: Table = Query.__table__  # type: ignore[assignment]
answers_t: Table = Answer.__table__  # type: ignore[assignment]
events_t: Table = Event.__table__  # type: ignore[assignment]
streams_t: Table = Stream.__table__  # type: ignore[assignment]
users_t: Table = User.__table__  # type: ignore[assignment]
keys_t: Table = ApiKey.__table__  # type: ignore[assignment]
tokens_t: Table = Token.__table__  # type: ignore[assignment]
lease_t: Table = WriterLease.__table__  # type: ignore[assignment]


def utcnow() -> datetime:
    return datetime.now(UTC)


def aware(t: datetime | None) -> datetime | None:
    """Every stored time is UTC: SQLite returns it naive, PostgreSQL in the session's zone."""
    if t is None:
        return None
    return t.replace(tzinfo=UTC) if t.tzinfo is None else t.astimezone(UTC)


@dataclass
class WriteSet:
    """Everything one group commit writes, staged by the writer in memory.

    Updates are merged per row id (the last value of each column wins), so a
    vertex moved twice in one batch is written once.
    """

    streams: list[dict[str, Any]] = field(default_factory=list)
    objects: list[dict[str, Any]] = field(default_factory=list)
    features: list[dict[str, Any]] = field(default_factory=list)
    media: list[dict[str, Any]] = field(default_factory=list)
    object_updates: dict[int, dict[str, Any]] = field(default_factory=dict)
    stream_updates: dict[int, dict[str, Any]] = field(default_factory=dict)
    queries: list[dict[str, Any]] = field(default_factory=list)
    query_updates: dict[int, dict[str, Any]] = field(default_factory=dict)
    answers: list[dict[str, Any]] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)
    # The same events as they are pushed (not written: ``events`` holds their rows).
    pushed: list[dict[str, Any]] = field(default_factory=list)
    # The batch's marker, written in its own transaction (``writer_lease.last_batch``):
    # after a commit reported failed, :meth:`Repository.committed` says if it was stored.
    marker: str = field(default_factory=lambda: secrets.token_hex(16))

    def update_object(self, object_id: int, **values: Any) -> None:
        self.object_updates.setdefault(object_id, {}).update(values)

    def update_query(self, query_id: int, **values: Any) -> None:
        self.query_updates.setdefault(query_id, {}).update(values)

    def update_stream(self, stream_id: int, **values: Any) -> None:
        self.stream_updates.setdefault(stream_id, {}).update(values)

    def __bool__(self) -> bool:
        return any(
            (
                self.streams,
                self.objects,
                self.object_updates,
                self.stream_updates,
                self.queries,
                self.query_updates,
                self.answers,
                self.events,
            )
        )


@dataclass
class GraphRows:
    """One stream's persisted graph, in vertex order, ready for ``from_state``."""

    ids: NDArray[np.int64]
    center_ids: NDArray[np.int64]
    stored: NDArray[np.float64]
    queried: NDArray[np.bool_]
    X: RowStore  # adopted by ``from_state`` without a copy
    human: dict[int, str]  # object id → label


def _bulk_update(conn: Connection, table: Table, rows: Mapping[int, Mapping[str, Any]]) -> None:
    """UPDATE ... WHERE id = :_id as one executemany per distinct set of columns."""
    groups: dict[tuple[str, ...], list[dict[str, Any]]] = {}
    for row_id, values in rows.items():
        cols = tuple(sorted(values))
        groups.setdefault(cols, []).append({"_id": row_id, **values})
    for cols, params in groups.items():
        stmt = (
            update(table)
            .where(table.c.id == bindparam("_id"))
            .values({c: bindparam(c) for c in cols})
        )
        conn.execute(stmt, params)


class Repository:
    """The SQL of the service over one SQLAlchemy engine.

    ``epoch``: the writer epoch this process claimed (``app.db.ownership``); every
    group commit and write probe is refused with :class:`~app.errors.NotOwner` once
    the store's epoch is another. ``None`` (tools, tests): commits are not fenced.
    """

    def __init__(self, engine: Engine, epoch: int | None = None) -> None:
        self.engine = engine
        self.epoch = epoch
        # Bumped on every revocation, so that caches of credentials know to drop entries.
        self.revocations = 0

    # ------------------------------------------------------------ the writer
    def probe_write(self) -> None:
        """Commit an update that changes nothing: raises if the store takes no writes now.

        With an ``epoch``, the update is the owner's heartbeat, refused if it is not ours.
        """
        with self.engine.begin() as conn:
            if self.epoch is None:
                conn.execute(text("UPDATE alembic_version SET version_num = version_num"))
            else:
                self._fence(conn, {"heartbeat_at": utcnow()})

    def _fence(self, conn: Connection, values: dict[str, Any]) -> None:
        """Update the lease row ``WHERE epoch = self.epoch``: it must match, or NotOwner.

        On PostgreSQL the update holds the row until the commit, so a takeover
        (:meth:`Ownership.claim`) waits for this transaction, or this one sees its
        new epoch and matches nothing: a commit of a fenced writer cannot slip through.
        """
        cond = [lease_t.c.id == LEASE_ID]
        if self.epoch is not None:
            cond.append(lease_t.c.epoch == self.epoch)
        if conn.execute(update(lease_t).where(*cond).values(values)).rowcount == 1:
            return
        row = conn.execute(
            select(lease_t.c.epoch, lease_t.c.owner).where(lease_t.c.id == LEASE_ID)
        ).first()
        now = "no lease row" if row is None else f"epoch {row[0]} is {row[1] or 'nobody'}'s"
        raise NotOwner(f"writer epoch {self.epoch} is no longer the store's: {now}")

    def committed(self, marker: str) -> bool:
        """Whether the group commit that wrote ``marker`` is stored (its own row says so)."""
        with self.engine.connect() as conn:
            last = conn.execute(
                select(lease_t.c.last_batch).where(lease_t.c.id == LEASE_ID)
            ).scalar_one_or_none()
        return last == marker

    def write(self, ws: WriteSet) -> None:
        """Write one group commit in one transaction (all or nothing).

        The lease row is updated first (epoch check, marker, heartbeat): the
        transaction fails before it writes anything if another writer owns the store.
        """
        with self.engine.begin() as conn:
            self._fence(conn, {"last_batch": ws.marker, "heartbeat_at": utcnow()})
            if ws.streams:
                conn.execute(insert(streams_t), ws.streams)
            if ws.objects:
                conn.execute(insert(objects_t), ws.objects)
                conn.execute(insert(features_t), ws.features)
            if ws.media:
                conn.execute(insert(media_t), ws.media)
            if ws.object_updates:
                _bulk_update(conn, objects_t, ws.object_updates)
            if ws.stream_updates:
                _bulk_update(conn, streams_t, ws.stream_updates)
            if ws.queries:
                conn.execute(insert(queries_t), ws.queries)
            if ws.query_updates:
                _bulk_update(conn, queries_t, ws.query_updates)
            if ws.answers:
                conn.execute(insert(answers_t), ws.answers)
            if ws.events:
                conn.execute(insert(events_t), ws.events)

    def next_ids(self) -> dict[str, int]:
        """One past the largest id of every table whose ids the writer assigns."""
        tables = {
            "streams": streams_t,
            "objects": objects_t,
            "queries": queries_t,
            "answers": answers_t,
            "events": events_t,
        }
        with self.engine.connect() as conn:
            return {
                name: int(conn.execute(select(func.coalesce(func.max(t.c.id), 0))).scalar_one()) + 1
                for name, t in tables.items()
            }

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

    def stream_names(self, archived: bool = False) -> list[str]:
        """Stream names by name, without the archived ones unless ``archived`` (selectors)."""
        s = streams_t
        stmt = select(s.c.name).order_by(s.c.name)
        if not archived:
            stmt = stmt.where(s.c.archived_at.is_(None))
        with self.engine.connect() as conn:
            return [str(n) for n in conn.execute(stmt).scalars()]

    def streams(self) -> list[dict[str, Any]]:
        with self.engine.connect() as conn:
            rows = conn.execute(select(streams_t).order_by(streams_t.c.id)).mappings().all()
        return [dict(r) for r in rows]

    def load_graph(self, stream_id: int, dim: int | None, dtype: str) -> GraphRows:
        """Every vertex of a stream (role, center, stored δ, vector, human label)."""
        o = objects_t
        with self.engine.connect() as conn:
            rows = conn.execute(
                select(
                    o.c.id,
                    o.c.center_id,
                    o.c.stored_delta,
                    o.c.queried,
                    o.c.label_source,
                    o.c.label,
                )
                .where(o.c.stream_id == stream_id)
                .order_by(o.c.vertex)
            ).all()
            # Rows go straight into the store the clusterer adopts: the vectors are
            # held once, never as an array and then a copy of it.
            X = RowStore(dim or 0, np.dtype(dtype), len(rows))
            feats = conn.execution_options(yield_per=500).execute(
                select(features_t.c.data)
                .join(o, o.c.id == features_t.c.object_id)
                .where(o.c.stream_id == stream_id)
                .order_by(o.c.vertex)
            )
            for (data,) in feats:
                X.append(np.frombuffer(data, dtype=dtype))
        return GraphRows(
            ids=np.array([r[0] for r in rows], dtype=np.int64),
            center_ids=np.array([r[1] for r in rows], dtype=np.int64),
            stored=np.array([np.nan if r[2] is None else r[2] for r in rows], dtype=np.float64),
            queried=np.array([bool(r[3]) for r in rows], dtype=np.bool_),
            X=X,
            human={int(r[0]): str(r[5]) for r in rows if r[4] == "human"},
        )

    def load_queries(self, stream_id: int) -> list[dict[str, Any]]:
        """Every query of a stream (the writer keeps the pending ones and the status of all)."""
        q = queries_t
        with self.engine.connect() as conn:
            rows = conn.execute(
                select(q).where(q.c.stream_id == stream_id).order_by(q.c.id)
            ).mappings()
            return [dict(r) for r in rows]

    # ----------------------------------------------------------------- reads
    def get_object(self, object_id: int) -> dict[str, Any] | None:
        """One object with its stream name and, if its label is pending, the suggestion."""
        with self.engine.connect() as conn:
            rows = self._objects(conn, [object_id])
        return rows[0] if rows else None

    def list_objects(
        self, *, stream: str | None, after: int, limit: int, label_source: str | None = None
    ) -> list[dict[str, Any]]:
        o = objects_t
        stmt = select(o.c.id).where(o.c.id > after).order_by(o.c.id).limit(limit)
        if stream is not None:
            stmt = stmt.join(streams_t, streams_t.c.id == o.c.stream_id).where(
                streams_t.c.name == stream
            )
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

    # ------------------------------------------------------- users and keys
    def add_user(self, name: str, role: str, password_hash: str) -> int:
        try:
            with self.engine.begin() as conn:
                return int(
                    conn.execute(
                        insert(users_t)
                        .values(
                            name=name,
                            role=role,
                            password_hash=password_hash,
                            disabled=False,
                            created_at=utcnow(),
                        )
                        .returning(users_t.c.id)
                    ).scalar_one()
                )
        except IntegrityError as exc:
            raise Conflict(f"a user named {name!r} already exists") from exc

    def user_by_name(self, name: str) -> dict[str, Any] | None:
        with self.engine.connect() as conn:
            row = conn.execute(select(users_t).where(users_t.c.name == name)).mappings().first()
        return None if row is None else dict(row)

    def set_password_hash(self, user_id: int, password_hash: str) -> None:
        """Replace an account's hash (the same password, hashed with today's parameters)."""
        with self.engine.begin() as conn:
            conn.execute(
                update(users_t).where(users_t.c.id == user_id).values(password_hash=password_hash)
            )

    def list_users(self) -> list[dict[str, Any]]:
        u = users_t
        with self.engine.connect() as conn:
            rows = conn.execute(
                select(u.c.id, u.c.name, u.c.role, u.c.disabled, u.c.created_at).order_by(u.c.id)
            ).mappings()
            return [dict(r) for r in rows]

    def set_user_disabled(self, user_id: int, disabled: bool) -> bool:
        """Disable (signing out every token) or enable an account; False if there is none.

        Disabling the last enabled admin raises :class:`Conflict`: the check and the
        update are one statement (SQLite) under a lock on the admins' rows (PostgreSQL),
        so two admins disabling each other at once cannot both succeed.
        """
        u = users_t
        with self.engine.begin() as conn:
            stmt = update(u).where(u.c.id == user_id).values(disabled=disabled)
            if disabled:
                admins = select(u.c.id).where(u.c.role == "admin", u.c.disabled.is_(False))
                if conn.dialect.name == "postgresql":
                    conn.execute(admins.with_for_update())
                others = (
                    select(func.count())
                    .select_from(u)
                    .where(u.c.role == "admin", u.c.disabled.is_(False), u.c.id != user_id)
                    .scalar_subquery()
                )
                stmt = stmt.where((u.c.role != "admin") | (others > 0))
            res = conn.execute(stmt)
            exists = select(u.c.id).where(u.c.id == user_id)
            if disabled and not res.rowcount and conn.execute(exists).first() is not None:
                raise Conflict("the last enabled admin cannot be disabled")
            if disabled:
                conn.execute(
                    update(tokens_t)
                    .where(tokens_t.c.user_id == user_id, tokens_t.c.revoked_at.is_(None))
                    .values(revoked_at=utcnow())
                )
        return bool(res.rowcount)

    def add_key(self, name: str, key_hash: str, prefix: str) -> int:
        with self.engine.begin() as conn:
            return int(
                conn.execute(
                    insert(keys_t)
                    .values(name=name, key_hash=key_hash, prefix=prefix, created_at=utcnow())
                    .returning(keys_t.c.id)
                ).scalar_one()
            )

    def key_by_hash(self, key_hash: str) -> dict[str, Any] | None:
        with self.engine.connect() as conn:
            row = (
                conn.execute(select(keys_t).where(keys_t.c.key_hash == key_hash)).mappings().first()
            )
        return None if row is None else dict(row)

    def list_keys(self) -> list[dict[str, Any]]:
        k = keys_t
        with self.engine.connect() as conn:
            rows = conn.execute(
                select(k.c.id, k.c.name, k.c.prefix, k.c.created_at, k.c.revoked_at).order_by(
                    k.c.id
                )
            ).mappings()
            return [dict(r) for r in rows]

    def revoke_key(self, key_id: int) -> bool:
        with self.engine.begin() as conn:
            res = conn.execute(
                update(keys_t)
                .where(keys_t.c.id == key_id, keys_t.c.revoked_at.is_(None))
                .values(revoked_at=utcnow())
            )
        self.revocations += 1
        return bool(res.rowcount)

    def add_token(
        self, user_id: int, token_hash: str, kind: str, expires_at: datetime, csrf_hash: str | None
    ) -> None:
        with self.engine.begin() as conn:
            conn.execute(
                insert(tokens_t).values(
                    user_id=user_id,
                    token_hash=token_hash,
                    kind=kind,
                    csrf_hash=csrf_hash,
                    created_at=utcnow(),
                    expires_at=expires_at,
                )
            )

    def token_user(self, token_hash: str) -> dict[str, Any] | None:
        """The token row joined with its user (``None`` if unknown)."""
        t, u = tokens_t, users_t
        with self.engine.connect() as conn:
            row = (
                conn.execute(
                    select(
                        t.c.kind,
                        t.c.expires_at,
                        t.c.revoked_at,
                        t.c.csrf_hash,
                        u.c.id.label("user_id"),
                        u.c.name,
                        u.c.role,
                        u.c.disabled,
                    )
                    .join(u, u.c.id == t.c.user_id)
                    .where(t.c.token_hash == token_hash)
                )
                .mappings()
                .first()
            )
        return None if row is None else dict(row)

    def revoke_token(self, token_hash: str) -> None:
        with self.engine.begin() as conn:
            conn.execute(
                update(tokens_t)
                .where(tokens_t.c.token_hash == token_hash, tokens_t.c.revoked_at.is_(None))
                .values(revoked_at=utcnow())
            )

    def user_names(self, ids: Iterable[int]) -> dict[int, str]:
        ids = list(ids)
        if not ids:
            return {}
        with self.engine.connect() as conn:
            return {
                int(r[0]): str(r[1])
                for r in conn.execute(
                    select(users_t.c.id, users_t.c.name).where(users_t.c.id.in_(ids))
                )
            }

    # ---- UI queries
    # Read-only queries of the browser pages and their API routes (app.web, app.api.routes.views).
    def last_event_id(self) -> int:
        """The id of the newest logged event (0 when the log is empty)."""
        with self.engine.connect() as conn:
            return int(conn.execute(select(func.coalesce(func.max(events_t.c.id), 0))).scalar_one())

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

    def objects_by_id(self, ids: Sequence[int]) -> list[dict[str, Any]]:
        """Several objects as :meth:`get_object` returns them, in id order."""
        with self.engine.connect() as conn:
            return self._objects(conn, list(ids))

    def list_clusters(
        self,
        *,
        stream: str | None = None,
        label_source: str | None = None,
        sort: str = "size",
        limit: int = 50,
        offset: int = 0,
    ) -> tuple[list[dict[str, Any]], int]:
        """Clusters (centers) with their member counts by label source, and the total.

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

    def preannotations(self, stream_id: int) -> dict[int, str]:
        """``object id → label`` of the latest imported suggestion of each object."""
        a, o = answers_t, objects_t
        latest = (
            select(func.max(a.c.id).label("aid"))
            .join(o, o.c.id == a.c.object_id)
            .where(o.c.stream_id == stream_id, a.c.action == "suggest")
            .group_by(a.c.object_id)
            .subquery()
        )
        with self.engine.connect() as conn:
            rows = conn.execute(
                select(a.c.object_id, a.c.label).join(latest, latest.c.aid == a.c.id)
            ).all()
        return {int(r[0]): str(r[1]) for r in rows}

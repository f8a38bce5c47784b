"""The writer's persistence: its group commits, the fence on them, and what it loads.

Writes of the learning loop happen only in :meth:`Repository.write`, called by the
single writer thread with everything one group commit changes. The reads of the
routes and pages are in :mod:`app.db.reads`, the accounts' SQL in :mod:`app.db.accounts`.
(``aware``, ``utcnow`` and ``SOURCES`` are re-exported from :mod:`app.clock` and
:mod:`app.db.tables` for the modules that still import them from here.)
"""

from __future__ import annotations

import json
import secrets
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from sqlalchemy import (
    Connection,
    Engine,
    Table,
    bindparam,
    delete,
    func,
    insert,
    select,
    text,
    update,
)
from sqlalchemy.dialects.postgresql import insert as pg_insert
from sqlalchemy.dialects.sqlite import insert as sqlite_insert

from oscl_core.cluster._store import RowStore

from ..clock import aware, utcnow
from ..errors import NotOwner
from .models import ObjectNeighbours, WriterLease
from .ownership import LEASE_ID
from .tables import (
    SOURCES,
    answers_t,
    events_t,
    features_t,
    media_t,
    objects_t,
    queries_t,
    streams_t,
)

__all__ = [
    "EVENTS_CHANNEL",
    "EVENTS_LOCK_KEY",
    "SOURCES",
    "GraphRows",
    "Repository",
    "WriteSet",
    "aware",
    "utcnow",
]


lease_t: Table = WriterLease.__table__  # type: ignore[assignment]
neighbours_t: Table = ObjectNeighbours.__table__  # type: ignore[assignment]
# The sequence of each table whose ids the writer assigns (PostgreSQL; migration 0006).
_SEQUENCES = {t: f"{t}_id_seq" for t in ("streams", "objects", "queries", "answers", "events")}
# PostgreSQL: every group commit that writes events takes this transaction-level advisory
# lock ("osclevnt") just before it numbers them, and holds it until it commits, so event
# ids are handed out and made visible in one order across writers (see app.db.ids).
EVENTS_LOCK_KEY = 0x6F73636C65766E74
# ... and then sends one NOTIFY on this channel (delivered at the commit): the relay of
# every API process reads the new rows (app.services.relay).
EVENTS_CHANNEL = "oscl_events"
# A NOTIFY payload must stay under 8000 bytes: past this, the stream names are left out.
_PAYLOAD_MAX = 4000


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
    # object id → its neighbour list row (``object_neighbours``), inserted or replaced.
    neighbours: dict[int, dict[str, Any]] = field(default_factory=dict)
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
                self.neighbours,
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
    represented_by: NDArray[np.int64]  # object id of the asked object it stands with, −1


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


# The events of a group commit on PostgreSQL, in one statement (one round trip under
# the lock): the lock (the InitPlan of a one-time filter, so taken before the first
# nextval), fresh ids, numbered in increasing order, the rows inserted in the order the
# writer staged them, and one NOTIFY (an uncorrelated subquery: evaluated once).
_EVENTS_SQL = text(
    f"""
WITH fresh AS MATERIALIZED (
    SELECT nextval('{_SEQUENCES["events"]}') AS id FROM generate_series(1, :n)
    WHERE (SELECT pg_advisory_xact_lock(:k)) IS NOT NULL
), numbered AS (
    SELECT id, row_number() OVER (ORDER BY id) AS ord FROM fresh
), stored AS (
    INSERT INTO events (id, stream_id, type, data, created_at)
    SELECT n.id, r.stream_id, r.type, r.data, r.created_at
    FROM numbered n JOIN unnest(
        CAST(:stream_ids AS bigint[]), CAST(:types AS text[]), CAST(:datas AS text[]),
        CAST(:times AS timestamptz[])
    ) WITH ORDINALITY AS r(stream_id, type, data, created_at, ord) ON r.ord = n.ord
    RETURNING id
)
SELECT n.id, (
    SELECT pg_notify(:c, json_build_object(
        'last', (SELECT max(id) FROM numbered), 'streams', CAST(:streams AS json))::text)
) IS NULL AS notified
FROM numbered n ORDER BY n.ord
"""
)


def _insert_events_ordered(conn: Connection, ws: WriteSet) -> None:
    """Insert the batch's events under their final ids, and notify them (PostgreSQL).

    The ids the writer staged them with (placeholders, :mod:`app.db.ids`) are replaced
    by fresh sequence values taken under :data:`EVENTS_LOCK_KEY`, which is held until
    the commit: a later commit, of any writer, waits for the lock and so draws larger
    ids only after this one is visible. The pushed copies get the same ids. The
    NOTIFY on :data:`EVENTS_CHANNEL` names the last id and the streams. Keep this the
    last statement of a group commit: whatever follows it runs under the lock.
    """
    rows = ws.events
    streams = sorted({str(e["stream"]) for e in ws.pushed if e.get("stream") is not None})
    named: list[str] | None = streams if sum(len(n) + 4 for n in streams) < _PAYLOAD_MAX else None
    fresh = [
        int(i)
        for i in conn.execute(
            _EVENTS_SQL,
            {
                "n": len(rows),
                "k": EVENTS_LOCK_KEY,
                "c": EVENTS_CHANNEL,
                "streams": json.dumps(named),
                "stream_ids": [r["stream_id"] for r in rows],
                "types": [r["type"] for r in rows],
                "datas": [r["data"] for r in rows],
                "times": [r["created_at"] for r in rows],
            },
        ).scalars()
    ]
    renumbered = {row["id"]: new for row, new in zip(rows, fresh, strict=True)}
    for row in rows:
        row["id"] = renumbered[row["id"]]
    for event in ws.pushed:
        event["id"] = renumbered.get(event["id"], event["id"])


def _upsert_neighbours(conn: Connection, rows: list[dict[str, Any]]) -> None:
    """Insert or replace neighbour list rows (one executemany): a new object's row is
    new, a moved list replaces its row, and a stream stored before migration 0007 gets
    the rows it lacks as its lists move."""
    t = neighbours_t
    name = conn.dialect.name
    if name in ("sqlite", "postgresql"):
        dialect_insert = sqlite_insert if name == "sqlite" else pg_insert
        stmt = dialect_insert(t)
        stmt = stmt.on_conflict_do_update(
            index_elements=[t.c.object_id],
            set_={"answer_ids": stmt.excluded.answer_ids, "distances": stmt.excluded.distances},
        )
        conn.execute(stmt, rows)
        return
    conn.execute(delete(t).where(t.c.object_id.in_([r["object_id"] for r in rows])))
    conn.execute(insert(t), rows)


class Repository:
    """The writer's SQL over one SQLAlchemy engine.

    ``epoch``: the writer epoch this process claimed (``app.db.ownership``); every
    group commit and write probe is refused with :class:`~app.errors.NotOwner` once
    the store's epoch is another. ``None`` (tools, tests): commits are not fenced.
    """

    def __init__(self, engine: Engine, epoch: int | None = None) -> None:
        self.engine = engine
        self.epoch = epoch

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
            if ws.neighbours:
                _upsert_neighbours(conn, list(ws.neighbours.values()))
            if ws.stream_updates:
                _bulk_update(conn, streams_t, ws.stream_updates)
            if ws.queries:
                conn.execute(insert(queries_t), ws.queries)
            if ws.query_updates:
                _bulk_update(conn, queries_t, ws.query_updates)
            if ws.answers:
                conn.execute(insert(answers_t), ws.answers)
            if ws.events and self.has_sequences:
                _insert_events_ordered(conn, ws)  # (last: it holds the events' lock)
            elif ws.events:
                conn.execute(insert(events_t), ws.events)

    @property
    def has_sequences(self) -> bool:
        """Whether the writer's ids come from sequences (PostgreSQL), see :mod:`app.db.ids`."""
        return self.engine.dialect.name == "postgresql"

    def reserve_ids(self, table: str, n: int) -> list[int]:
        """``n`` fresh ids of ``table`` from its sequence (PostgreSQL), in increasing order.

        ``nextval`` is never rolled back: an id reserved is never handed out again,
        whether or not a commit ever uses it.
        """
        if table not in _SEQUENCES:
            raise ValueError(f"no id sequence for {table!r}")
        stmt = text(f"SELECT nextval('{_SEQUENCES[table]}') FROM generate_series(1, :n)")
        with self.engine.connect() as conn:
            ids = [int(i) for i in conn.execute(stmt, {"n": n}).scalars()]
            conn.commit()
        return sorted(ids)

    def rewind_ids(self) -> None:
        """Set each sequence so that its next id is ``max(id) + 1`` (PostgreSQL): the ids
        reserved and never committed are handed out again (the fenced owner's loads
        only, see :mod:`app.db.ids`)."""
        with self.engine.begin() as conn:
            for table, seq in _SEQUENCES.items():
                conn.execute(
                    text(
                        f"SELECT setval('{seq}', (SELECT coalesce(max(id), 0) + 1 FROM {table}),"
                        " false)"
                    )
                )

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
                    o.c.represented_by,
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
            represented_by=np.array([-1 if r[6] is None else r[6] for r in rows], dtype=np.int64),
        )

    def load_neighbours(
        self, stream_id: int, k: int
    ) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.bool_]]:
        """The stored neighbour lists of a stream's objects, in vertex order (as
        :meth:`load_graph`): answer object ids (n, k), distances (n, k), and which rows
        are stored (an object without a row, or one whose bytes are not k values, is
        not: its list is recomputed)."""
        o, nb = objects_t, neighbours_t
        with self.engine.connect() as conn:
            rows = conn.execute(
                select(nb.c.answer_ids, nb.c.distances)
                .select_from(o.outerjoin(nb, nb.c.object_id == o.c.id))
                .where(o.c.stream_id == stream_id)
                .order_by(o.c.vertex)
            ).all()
        width = 8 * k
        known = np.array(
            [a is not None and len(a) == width and len(d) == width for a, d in rows],
            dtype=np.bool_,
        )
        ids = np.full((len(rows), k), -1, dtype=np.int64)
        dist = np.full((len(rows), k), np.inf, dtype=np.float64)
        if known.any():
            good = [r for r, ok in zip(rows, known.tolist(), strict=True) if ok]
            ids[known] = np.frombuffer(b"".join(a for a, _ in good), dtype="<i8").reshape(-1, k)
            dist[known] = np.frombuffer(b"".join(d for _, d in good), dtype="<f8").reshape(-1, k)
        return ids, dist, known

    def load_queries(self, stream_id: int) -> list[dict[str, Any]]:
        """Every query of a stream (the writer keeps the pending ones and the status of all)."""
        q = queries_t
        with self.engine.connect() as conn:
            rows = conn.execute(
                select(q).where(q.c.stream_id == stream_id).order_by(q.c.id)
            ).mappings()
            return [dict(r) for r in rows]

    # ---- label import (the writer's pre-annotations)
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

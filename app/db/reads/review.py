"""Reads of the review queue: which machine label to show next, and how often reviewers
agreed with the labels they were shown.

The queue of a stream is every object whose label no human gave (source ``propagated``
or ``predicted``). Most uncertain first: the lowest confidence (a label stored without
one counts as the least sure), then the largest cluster (a wrong label there is wrong
for more objects: the *mass* is the number of objects of the object's cluster), then
the oldest. A queue ordered so would only ever measure the worst labels, so every
``SAMPLE_EVERY``-th verdict of a reviewer (``reason = "sampled"``) is drawn uniformly at
random among the rest of the queue instead: the agreement rate of the sampled verdicts
estimates that of the stream's machine labels as a whole, that of the uncertain ones the
queue head's. The draw is seeded with the reviewer, the stream and the reviewer's count
of verdicts, so asking again (a reload) shows the same object until a verdict is given.

A reviewer's skip holds while the object keeps the label that was skipped. Agreeing
and correcting make the label a human one (:mod:`app.api.routes.review`), so a reviewed
object leaves the queue by itself.

Nothing here sorts the queue (:meth:`ReviewReads.next_item`; migration 0011's partial
index of the machine labels by stream, confidence and cluster): the least sure
confidence is the first open entry of the stream's range, masses are counted only for
the clusters with a label at that confidence, and a sampled pick probes random vertices.
Where labels carry no confidence (the paper's method) all of them tie and every cluster
with a machine label is counted: that pass stays linear in the queue, on indexes only.
"""

from __future__ import annotations

import math
import random
from collections.abc import Iterable, Sequence
from typing import Any

from sqlalchemy import (
    ColumnElement,
    Connection,
    Engine,
    Select,
    Table,
    and_,
    case,
    exists,
    func,
    literal_column,
    select,
    union,
)

from ..models import Review
from ..tables import objects_t, streams_t, users_t

__all__ = [
    "IN_QUEUE",
    "LEVEL",
    "MACHINE",
    "QUEUE_INDEX",
    "REASONS",
    "SAMPLE_EVERY",
    "VERDICTS",
    "ReviewReads",
    "rate",
    "reviews_t",
]

reviews_t: Table = Review.__table__  # type: ignore[assignment]

# The label sources a review looks at: the labels no human gave.
MACHINE = ("propagated", "predicted")
REASONS = ("uncertain", "sampled")
VERDICTS = ("agree", "correct", "skip")
# The queue index (migration 0011): the machine labels of a stream by confidence, with
# their cluster. Its predicate is written out as literals in every query here (no bound
# parameters): SQLite uses a partial index only for a query whose terms match it as
# written, and a generic PostgreSQL plan only where the predicate holds for every
# parameter. (Plain columns, no coalesce: PostgreSQL reads an expression index's rows
# from the table, not from the index alone.)
QUEUE_INDEX = "ix_objects_review_queue"
QUEUE_WHERE = "label_source IN ('propagated', 'predicted') AND label IS NOT NULL"


def _in_queue(t: Table | Any) -> ColumnElement[bool]:
    return and_(
        t.c.label_source.in_([literal_column(f"'{m}'") for m in MACHINE]), t.c.label.is_not(None)
    )


def _at(t: Table | Any, level: float | None) -> ColumnElement[bool]:
    """The labels of confidence ``level`` (None: stored without one)."""
    c = t.c.label_confidence
    return c.is_(None) if level is None else c == level


def _among(column: Any, ids: Iterable[int], negate: bool = False) -> ColumnElement[bool]:
    """``column IN (ids)`` (``NOT IN``) with the integers written into the statement:
    SQLAlchemy's expanding parameters cost a few microseconds each per execution (2 ms
    for 500), and an integer needs no quoting."""
    listed: ColumnElement[Any] = literal_column("(" + ", ".join(str(int(i)) for i in ids) + ")")
    return column.op("NOT IN" if negate else "IN", is_comparison=True)(listed)  # type: ignore[no-any-return]


IN_QUEUE = _in_queue(objects_t)
# (Made once: an alias builds its column collection on first use.)
_AT_LEVEL = objects_t.alias("at_level")
_MEMBER = objects_t.alias("member")
# The queue's order's first key: the confidence, none counting as the least sure (-1).
LEVEL = func.coalesce(objects_t.c.label_confidence, -1.0)
# Centers per statement when the heaviest clusters tie (bound parameters stay few).
_CHUNK = 500
# Vertices drawn per probe of a sampled pick, before one walk of the queue.
_PROBES = (32, 256)
# Every SAMPLE_EVERY-th verdict of a reviewer is of a label drawn at random (1 in 5).
SAMPLE_EVERY = 5
# A two-sided 95 % Wilson interval for the agreement rate.
_Z = 1.959963984540054


def rate(agreed: int, corrected: int) -> dict[str, Any]:
    """Agreement of ``agreed`` out of ``agreed + corrected`` verdicts, with its 95 % Wilson
    interval (``low``, ``high``); the rate and interval are None before any verdict.

    >>> r = rate(8, 2)
    >>> r["reviews"], r["rate"], round(r["low"], 3), round(r["high"], 3)
    (10, 0.8, 0.49, 0.943)
    >>> rate(0, 0)["rate"] is None
    True
    """
    n = agreed + corrected
    if n == 0:
        return {"reviews": 0, "agreed": 0, "corrected": 0, "rate": None, "low": None, "high": None}
    p = agreed / n
    z2 = _Z * _Z
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = _Z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / (1 + z2 / n)
    return {
        "reviews": n,
        "agreed": agreed,
        "corrected": corrected,
        "rate": p,
        "low": max(0.0, centre - half),
        "high": min(1.0, centre + half),
    }


class ReviewReads:
    """The review queue and its verdicts, on short connections of ``engine``."""

    def __init__(self, engine: Engine) -> None:
        self.engine = engine

    def _open(self, user_id: int, skip: Sequence[int] = ()) -> list[ColumnElement[bool]]:
        """The terms that keep an object of the queue for ``user_id``: not skipped by them
        with the label it has now, not one of ``skip``."""
        o, r = objects_t, reviews_t
        skipped = exists().where(
            r.c.object_id == o.c.id,
            r.c.user_id == user_id,
            r.c.verdict == "skip",
            r.c.shown_label == o.c.label,
        )
        terms: list[ColumnElement[bool]] = [~skipped]
        if skip:
            terms.append(_among(o.c.id, skip, negate=True))
        return terms

    def _queue(self, stream_id: int, user_id: int, skip: Sequence[int] = ()) -> Select[Any]:
        """The whole queue (id, mass) in its order: the rule written as one query, which
        sorts every machine label of the stream. :meth:`next_item` finds its head and a
        uniform draw without it; the tests hold the two to the same answer."""
        o = objects_t
        mass = (
            select(o.c.center_id, func.count().label("mass"))
            .where(o.c.stream_id == stream_id)
            .group_by(o.c.center_id)
            .subquery()
        )
        return (
            select(o.c.id, mass.c.mass)
            .join(mass, mass.c.center_id == o.c.center_id)
            .where(o.c.stream_id == stream_id, IN_QUEUE, *self._open(user_id, skip))
            .order_by(LEVEL, mass.c.mass.desc(), o.c.id)
        )

    def stream(self, name: str) -> tuple[int, str | None] | None:
        """A stream's id and its stored label set (JSON), or None if there is none."""
        s = streams_t
        with self.engine.connect() as conn:
            found = conn.execute(select(s.c.id, s.c.label_set).where(s.c.name == name)).first()
        return None if found is None else (int(found[0]), found[1])

    def verdicts_by(self, stream_id: int, user_id: int) -> int:
        """How many agreements and corrections ``user_id`` gave in the stream."""
        with self.engine.connect() as conn:
            return self._verdicts_by(conn, stream_id, user_id)

    @staticmethod
    def _verdicts_by(conn: Connection, stream_id: int, user_id: int) -> int:
        r = reviews_t
        return int(
            conn.execute(
                select(func.count()).where(
                    r.c.user_id == user_id,
                    r.c.stream_id == stream_id,
                    r.c.verdict.in_([literal_column("'agree'"), literal_column("'correct'")]),
                )
            ).scalar_one()
        )

    def next_item(
        self, stream_id: int, user_id: int, pick: str | None = None, skip: Sequence[int] = ()
    ) -> tuple[int, str, int, int] | None:
        """``(object id, reason, mass, queue length)`` of what ``user_id`` reviews next
        (``pick``: force ``uncertain`` or ``sampled``; ``skip``: object ids to pass over);
        None when the queue is empty."""
        open_ = self._open(user_id, skip)
        with self.engine.connect() as conn:
            done, n, top = self._counts(conn, stream_id, user_id, skip)
            reason = pick or ("sampled" if done % SAMPLE_EVERY == SAMPLE_EVERY - 1 else "uncertain")
            head = None if n == 0 else self._head(conn, stream_id, open_)
            if head is None:
                return None
            if reason == "sampled" and n > 1:
                # Uniform among the rest of the queue (the head is the uncertain pick).
                rng = random.Random(f"{user_id}:{stream_id}:{done}")
                drawn = self._draw(conn, stream_id, open_, head[0], n, top, rng)
                if drawn is not None:
                    return drawn, "sampled", self._mass(conn, drawn), n
            return head[0], "uncertain", head[1], n

    @staticmethod
    def _head(
        conn: Connection, stream_id: int, open_: list[ColumnElement[bool]]
    ) -> tuple[int, int] | None:
        """The queue's first (id, mass), without sorting it: the lowest confidence level
        the queue reaches (the first open row of the queue index), the masses of the
        clusters with a label at that level (counted on ``ix_objects_center``), then the
        oldest open object of the heaviest of those clusters (the next heaviest if every
        one of its labels at that level is closed to the caller)."""
        o = objects_t
        at = _AT_LEVEL
        base = (o.c.stream_id == stream_id, IN_QUEUE)
        # None first (the least sure), then the lowest confidence.
        c = o.c.label_confidence
        level: float | None = None
        # (Ordered as the index is: else PostgreSQL, seeing the pending rows' NULL
        # confidences in its statistics, may walk ix_objects_center or the table for a
        # machine label without one where the queue index's range of them is empty.)
        in_order = (c, o.c.center_id)
        first_none, lowest = conn.execute(
            select(
                select(o.c.id)
                .where(*base, c.is_(None), *open_)
                .order_by(*in_order)
                .limit(1)
                .scalar_subquery(),
                select(c)
                .where(*base, c.is_not(None), *open_)
                .order_by(*in_order)
                .limit(1)
                .scalar_subquery(),
            )
        ).one()
        if first_none is None:
            if lowest is None:
                return None
            level = float(lowest)
        at_level = _at(o, level)
        # Each cluster with a label at that level once (one range of the queue index,
        # in center order), its mass counted on ix_objects_center.
        member = _MEMBER
        ranked = (
            select(
                at.c.center_id,
                select(func.count())
                .select_from(member)
                .where(member.c.center_id == at.c.center_id)
                .scalar_subquery()
                .label("mass"),
            )
            .where(at.c.stream_id == stream_id, _in_queue(at), _at(at, level))
            .group_by(at.c.center_id)
            .subquery()
        )
        by_mass = select(ranked.c.center_id, ranked.c.mass).order_by(
            ranked.c.mass.desc(), ranked.c.center_id
        )
        below: int | None = None
        while True:
            # The heaviest clusters left (all those of the heaviest mass left).
            page = by_mass if below is None else by_mass.where(ranked.c.mass < below)
            rows = conn.execute(page.limit(_CHUNK)).all()
            if not rows:
                return None  # pragma: no cover - the level's own row is open
            top = int(rows[0][1])
            group = [int(c) for c, m in rows if m == top]
            if len(group) == _CHUNK:
                group = [int(c) for c, _ in conn.execute(by_mass.where(ranked.c.mass == top))]
            best: int | None = None
            # (By ``id + 0``: ordered by the bare id, PostgreSQL walks the primary key
            # from the start and filters; this way it takes these clusters' range of
            # the queue index and sorts the few rows it finds.)
            for i in range(0, len(group), _CHUNK):
                found = conn.execute(
                    select(o.c.id)
                    .where(*base, at_level, _among(o.c.center_id, group[i : i + _CHUNK]), *open_)
                    .order_by(o.c.id + 0)
                    .limit(1)
                ).scalar()
                if found is not None and (best is None or found < best):
                    best = int(found)
            if best is not None:
                return best, top
            below = top

    @staticmethod
    def _counts(
        conn: Connection, stream_id: int, user_id: int, skip: Sequence[int]
    ) -> tuple[int, int, int | None]:
        """In one statement: how many agreements and corrections ``user_id`` gave in the
        stream, how many objects its queue holds for them, and its highest vertex.

        The queue's length is the stream's machine labels (counted on the queue index
        alone) less those closed to the caller, which are found from the caller's skips
        and ``skip`` (few) rather than row by row."""
        o, r = objects_t, reviews_t
        every = select(func.count()).where(o.c.stream_id == stream_id, IN_QUEUE)
        closed: Any = (
            select(o.c.id)
            .select_from(r.join(o, o.c.id == r.c.object_id))
            .where(
                r.c.user_id == user_id,
                r.c.stream_id == stream_id,
                r.c.verdict == "skip",
                r.c.shown_label == o.c.label,
                o.c.stream_id == stream_id,
                IN_QUEUE,
            )
        )
        if skip:
            named = select(o.c.id).where(_among(o.c.id, skip), o.c.stream_id == stream_id, IN_QUEUE)
            closed = union(closed, named)  # (each object once)
        else:
            closed = closed.distinct()
        verdicts = select(func.count()).where(
            r.c.user_id == user_id,
            r.c.stream_id == stream_id,
            r.c.verdict.in_([literal_column("'agree'"), literal_column("'correct'")]),
        )
        top = select(func.max(o.c.vertex)).where(o.c.stream_id == stream_id)
        row = conn.execute(
            select(
                verdicts.scalar_subquery(),
                every.scalar_subquery()
                - select(func.count()).select_from(closed.subquery()).scalar_subquery(),
                top.scalar_subquery(),
            )
        ).one()
        return int(row[0]), int(row[1]), None if row[2] is None else int(row[2])

    @staticmethod
    def _draw(
        conn: Connection,
        stream_id: int,
        open_: list[ColumnElement[bool]],
        head: int,
        n: int,
        top: int | None,
        rng: random.Random,
    ) -> int | None:
        """An object drawn uniformly among the ``n - 1`` open ones of the queue but
        ``head``, by ``rng``; None if the queue changed under the draw.

        Vertices are probed at random (the stream's ``(stream_id, vertex)`` key) and the
        first one drawn that is in the queue is taken: a uniform pick among the queue
        for as long as its objects are a fair share of the stream; where after
        ``_PROBES`` no draw hit, one index-ordered walk of the queue takes the ``k``-th.
        """
        o = objects_t
        if top is not None:
            for size in _PROBES:
                drawn = [rng.randrange(int(top) + 1) for _ in range(size)]
                hit = dict(
                    conn.execute(
                        select(o.c.vertex, o.c.id).where(
                            o.c.stream_id == stream_id,
                            _among(o.c.vertex, sorted(set(drawn))),
                            IN_QUEUE,
                            o.c.id != head,
                            *open_,
                        )
                    ).all()
                )
                for v in drawn:
                    if v in hit:
                        return int(hit[v])
        at = rng.randrange(n - 1)
        found = conn.execute(
            select(o.c.id)
            .where(o.c.stream_id == stream_id, IN_QUEUE, o.c.id != head, *open_)
            .order_by(o.c.label_confidence, o.c.center_id, o.c.id)
            .offset(at)
            .limit(1)
        ).scalar()
        return None if found is None else int(found)

    @staticmethod
    def _mass(conn: Connection, object_id: int) -> int:
        o, c = objects_t, _MEMBER
        return int(
            conn.execute(
                select(func.count())
                .select_from(c)
                .where(
                    c.c.center_id
                    == select(o.c.center_id).where(o.c.id == object_id).scalar_subquery()
                )
            ).scalar_one()
        )

    def mass_of(self, center_id: int) -> int:
        o = objects_t
        with self.engine.connect() as conn:
            return int(
                conn.execute(select(func.count()).where(o.c.center_id == center_id)).scalar_one()
            )

    def stats(self, streams: list[str] | None = None) -> list[dict[str, Any]]:
        """Per stream (every stream, or those named): the agreement rate overall, per label
        source shown and per reason, the skips, and how many labels await a review."""
        r, s, o = reviews_t, streams_t, objects_t
        agreed = func.sum(case((r.c.verdict == "agree", 1), else_=0))
        corrected = func.sum(case((r.c.verdict == "correct", 1), else_=0))
        skipped = func.sum(case((r.c.verdict == "skip", 1), else_=0))
        with self.engine.connect() as conn:
            names = conn.execute(select(s.c.id, s.c.name).order_by(s.c.name)).all()
            if streams is not None:
                names = [n for n in names if n[1] in streams]
            rows = conn.execute(
                select(
                    r.c.stream_id, r.c.shown_source, r.c.reason, agreed, corrected, skipped
                ).group_by(r.c.stream_id, r.c.shown_source, r.c.reason)
            ).all()
            waiting: dict[int, int] = dict(
                conn.execute(
                    # (On the queue index: IN_QUEUE is its predicate, as written.)
                    select(o.c.stream_id, func.count()).where(IN_QUEUE).group_by(o.c.stream_id)
                ).all()
            )
        out = []
        for sid, name in names:
            mine = [x for x in rows if x[0] == sid]

            def total(keep: Any, rows_: list[Any] = mine) -> tuple[int, int]:  # (agreed, corrected)
                picked = [x for x in rows_ if keep(x)]
                return sum(int(x[3] or 0) for x in picked), sum(int(x[4] or 0) for x in picked)

            out.append(
                {
                    "stream": name,
                    "overall": rate(*total(lambda x: True)),
                    "by_source": {k: rate(*total(lambda x, k=k: x[1] == k)) for k in MACHINE},
                    "by_reason": {k: rate(*total(lambda x, k=k: x[2] == k)) for k in REASONS},
                    "skipped": sum(int(x[5] or 0) for x in mine),
                    "waiting": int(waiting.get(sid, 0)),
                }
            )
        return out

    def recent(self, stream_id: int, limit: int = 20) -> list[dict[str, Any]]:
        """The stream's newest verdicts, with the reviewer's name."""
        r, u = reviews_t, users_t
        with self.engine.connect() as conn:
            rows = conn.execute(
                select(r, u.c.name.label("by"))
                .outerjoin(u, u.c.id == r.c.user_id)
                .where(and_(r.c.stream_id == stream_id))
                .order_by(r.c.id.desc())
                .limit(limit)
            ).mappings()
            return [dict(x) for x in rows]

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
"""

from __future__ import annotations

import math
import random
from collections.abc import Sequence
from typing import Any

from sqlalchemy import Engine, Select, Table, and_, case, exists, func, select

from ..models import Review
from ..tables import objects_t, streams_t, users_t

__all__ = ["MACHINE", "REASONS", "SAMPLE_EVERY", "VERDICTS", "ReviewReads", "rate", "reviews_t"]

reviews_t: Table = Review.__table__  # type: ignore[assignment]

# The label sources a review looks at: the labels no human gave.
MACHINE = ("propagated", "predicted")
REASONS = ("uncertain", "sampled")
VERDICTS = ("agree", "correct", "skip")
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

    def _queue(self, stream_id: int, user_id: int, skip: Sequence[int] = ()) -> Select[Any]:
        """The stream's reviewable objects (id, mass), most uncertain first, but those of
        ``skip``."""
        o, r = objects_t, reviews_t
        mass = (
            select(o.c.center_id, func.count().label("mass"))
            .where(o.c.stream_id == stream_id)
            .group_by(o.c.center_id)
            .subquery()
        )
        skipped = exists().where(
            r.c.object_id == o.c.id,
            r.c.user_id == user_id,
            r.c.verdict == "skip",
            r.c.shown_label == o.c.label,
        )
        return (
            select(o.c.id, mass.c.mass)
            .join(mass, mass.c.center_id == o.c.center_id)
            .where(
                o.c.stream_id == stream_id,
                o.c.label_source.in_(MACHINE),
                o.c.label.is_not(None),
                ~skipped,
                o.c.id.not_in(list(skip)),
            )
            .order_by(func.coalesce(o.c.label_confidence, -1.0), mass.c.mass.desc(), o.c.id)
        )

    def stream(self, name: str) -> tuple[int, str | None] | None:
        """A stream's id and its stored label set (JSON), or None if there is none."""
        s = streams_t
        with self.engine.connect() as conn:
            found = conn.execute(select(s.c.id, s.c.label_set).where(s.c.name == name)).first()
        return None if found is None else (int(found[0]), found[1])

    def verdicts_by(self, stream_id: int, user_id: int) -> int:
        """How many agreements and corrections ``user_id`` gave in the stream."""
        r = reviews_t
        with self.engine.connect() as conn:
            return int(
                conn.execute(
                    select(func.count()).where(
                        r.c.stream_id == stream_id,
                        r.c.user_id == user_id,
                        r.c.verdict.in_(("agree", "correct")),
                    )
                ).scalar_one()
            )

    def next_item(
        self, stream_id: int, user_id: int, pick: str | None = None, skip: Sequence[int] = ()
    ) -> tuple[int, str, int, int] | None:
        """``(object id, reason, mass, queue length)`` of what ``user_id`` reviews next
        (``pick``: force ``uncertain`` or ``sampled``; ``skip``: object ids to pass over);
        None when the queue is empty."""
        queue = self._queue(stream_id, user_id, skip)
        done = self.verdicts_by(stream_id, user_id)
        reason = pick or ("sampled" if done % SAMPLE_EVERY == SAMPLE_EVERY - 1 else "uncertain")
        with self.engine.connect() as conn:
            n = int(conn.execute(select(func.count()).select_from(queue.subquery())).scalar_one())
            if n == 0:
                return None
            if reason == "sampled" and n > 1:
                # Uniform among the rest of the queue (the head is the uncertain pick).
                at = random.Random(f"{user_id}:{stream_id}:{done}").randrange(1, n)
            else:
                at, reason = 0, "uncertain"
            row = conn.execute(queue.offset(at).limit(1)).one()
        return int(row[0]), reason, int(row[1]), n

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
                    select(o.c.stream_id, func.count())
                    .where(o.c.label_source.in_(MACHINE), o.c.label.is_not(None))
                    .group_by(o.c.stream_id)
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

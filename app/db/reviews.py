"""The review queue's verdicts: one appended row per verdict (``reviews``).

Like the accounts (:mod:`app.db.accounts`), the verdicts are written here and not by
the writer: the writer owns the learning graph (DESIGN.md: every mutation of a
stream's graph goes through its one writer), and a verdict changes no graph. What a
verdict does to the graph (an agreement or a correction becomes a human label) goes to
the writer first, as any relabel, and the verdict is written once that is stored; a
verdict therefore never names a label change that did not happen. If this second
write fails, the label stays human and the verdict is lost (the caller gets a 503).
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime

from sqlalchemy import Engine, insert

from ..clock import utcnow
from .reads.review import reviews_t

__all__ = ["ReviewStore", "Verdict"]


@dataclass(frozen=True)
class Verdict:
    """What a reviewer said about one object's label, and the label as it was shown."""

    stream_id: int
    object_id: int
    user_id: int | None
    verdict: str  # agree | correct | skip
    reason: str  # uncertain | sampled
    shown_label: str | None
    shown_source: str
    shown_confidence: float | None
    label: str | None = None  # the correction, as the writer stored it


class ReviewStore:
    """Appends verdicts on short transactions of ``engine``."""

    def __init__(self, engine: Engine) -> None:
        self.engine = engine

    def record(self, v: Verdict, at: datetime | None = None) -> tuple[int, datetime]:
        """Store one verdict; its id and time."""
        when = at or utcnow()
        with self.engine.begin() as conn:
            new_id = conn.execute(
                insert(reviews_t)
                .values(
                    stream_id=v.stream_id,
                    object_id=v.object_id,
                    user_id=v.user_id,
                    verdict=v.verdict,
                    reason=v.reason,
                    shown_label=v.shown_label,
                    shown_source=v.shown_source,
                    shown_confidence=v.shown_confidence,
                    label=v.label,
                    created_at=when,
                )
                .returning(reviews_t.c.id)
            ).scalar_one()
        return int(new_id), when

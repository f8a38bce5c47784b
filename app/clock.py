"""Time in the service: every stored and shown time is an aware UTC ``datetime``.

SQLite returns a stored time naive, PostgreSQL in the session's zone: :func:`aware`
makes either UTC, and :func:`iso` is how the API and the pages write one.

>>> from datetime import datetime
>>> iso(datetime(2026, 12, 17, 12, 4, 31))
'2026-12-17T12:04:31+00:00'
>>> iso(None) is None
True
"""

from __future__ import annotations

from datetime import UTC, datetime

__all__ = ["aware", "iso", "utcnow"]


def utcnow() -> datetime:
    return datetime.now(UTC)


def aware(t: datetime | None) -> datetime | None:
    """Every stored time is UTC: SQLite returns it naive, PostgreSQL in the session's zone."""
    if t is None:
        return None
    return t.replace(tzinfo=UTC) if t.tzinfo is None else t.astimezone(UTC)


def iso(t: datetime | None) -> str | None:
    """A stored time in ISO 8601 with its UTC offset (``None`` stays ``None``)."""
    found = aware(t)
    return None if found is None else found.isoformat()

"""The tables as SQLAlchemy Core handles, for the modules that write SQL, and the
label sources in the order pages show them."""

from __future__ import annotations

from sqlalchemy import Table

from .models import Answer, ApiKey, Event, Feature, Media, Object, Query, Stream, Token, User

__all__ = [
    "SOURCES",
    "answers_t",
    "events_t",
    "features_t",
    "keys_t",
    "media_t",
    "objects_t",
    "queries_t",
    "streams_t",
    "tokens_t",
    "users_t",
]

# Where a label comes from (oscl_core.labelling.learner.Label.source), in the order pages show them.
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

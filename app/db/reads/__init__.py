"""The store's reads for the routes and the pages, one module per concern.

Each class runs its SELECTs on short connections of its own (WAL lets them run beside
the writer); none writes. :class:`Reads` holds one of each, built once in the lifespan.
"""

from __future__ import annotations

from dataclasses import dataclass

from sqlalchemy import Engine

from .clusters import ClusterReads
from .events import EventReads
from .objects import ObjectReads
from .queries import QueryReads
from .streams import StreamReads

__all__ = ["ClusterReads", "EventReads", "ObjectReads", "QueryReads", "Reads", "StreamReads"]


@dataclass(frozen=True)
class Reads:
    """Every read of the store, over one engine."""

    objects: ObjectReads
    queries: QueryReads
    clusters: ClusterReads
    events: EventReads
    streams: StreamReads

    @classmethod
    def of(cls, engine: Engine) -> Reads:
        return cls(
            ObjectReads(engine),
            QueryReads(engine),
            ClusterReads(engine),
            EventReads(engine),
            StreamReads(engine),
        )

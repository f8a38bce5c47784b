"""A stream's session from the store: its row, graph, queries and pre-annotations.

The store keeps a stream row by row (:meth:`Repository.load_graph`,
:meth:`~Repository.load_queries`, :meth:`~Repository.preannotations`, and for the
default learner :meth:`~Repository.load_neighbours`, each object's k nearest answers);
:func:`~oscl_core.session.restore_session` builds the session from those arrays
without re-running an insertion, and without recomputing a neighbour list the store
holds.
"""

from __future__ import annotations

import json
from typing import Any

from oscl_core.session import (
    IdSource,
    StoredNeighbours,
    StoredQuery,
    StreamSession,
    restore_session,
    split_params,
)

from ..clock import aware
from ..db.repository import Repository
from .labelset import LabelSet

__all__ = ["FEATURE_DTYPE", "restore_stream"]

FEATURE_DTYPE = "float32"


def restore_stream(repo: Repository, row: dict[str, Any], alloc: IdSource) -> StreamSession:
    """The session of one stream row, from what the store keeps of it."""
    params = json.loads(row["params"])
    labels = LabelSet.from_json(row.get("label_set"))
    archived = row.get("archived_at") is not None
    if row["dim"] is None:  # set up empty (POST /streams), never posted to
        return restore_session(
            row["id"],
            row["name"],
            params,
            alloc,
            graph=None,
            labels=labels,
            archived=archived,
        )
    sid = row["id"]
    graph = repo.load_graph(sid, row["dim"], params.get("dtype", FEATURE_DTYPE))
    neighbours = None
    _, active = split_params(params)
    if active is not None and "k" in active:  # the default learner's lists are stored
        neighbours = StoredNeighbours(*repo.load_neighbours(sid, int(active["k"])))
    queries = [
        StoredQuery(
            id=int(q["id"]),
            object_id=int(q["object_id"]),
            status=q["status"],
            cluster_size=q["cluster_size"],
            priority=q.get("priority"),
            suggested_label=q["suggested_label"],
            suggested_similarity=q["suggested_similarity"],
            suggested_from=q["suggested_from"],
            leased_by=q["leased_by"],
            lease_expires=aware(q["lease_expires_at"]),
        )
        for q in repo.load_queries(sid)
    ]
    return restore_session(
        sid,
        row["name"],
        params,
        alloc,
        graph=graph,
        queries=queries,
        given=repo.preannotations(sid),
        controller=row.get("learner_state"),
        labels=labels,
        archived=archived,
        neighbours=neighbours,
    )

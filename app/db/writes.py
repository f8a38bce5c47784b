"""The rows a session's typed changes write: :func:`stage` fills a group commit.

A :class:`~oscl_core.session.StreamSession` says what changed
(:mod:`oscl_core.session.changes`); this module alone knows which table and
column each change lands in. The writer stages every change of a batch into one
:class:`~app.db.repository.WriteSet`, which :meth:`Repository.write` commits in
one transaction. Rows the store numbers in commit order (the answer log, events)
get their ids here, from ``alloc``.

The default learner's neighbour lists (:class:`~oscl_core.session.changes.NeighboursMoved`)
go to ``object_neighbours`` as raw little-endian int64 / float64 bytes: exact (a
distance read back is the very float64 the learner computed, which a decimal or a
REAL column of another driver need not keep) and k · 16 bytes a row. Each goes into
the transaction of the step that moved it, so that a stored list is never older
than the stored answers it was computed from.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

from oscl_core.cluster.events import Role
from oscl_core.session import changes as ch
from oscl_core.session.queue import Suggested

from .repository import WriteSet

__all__ = ["stage"]


def _suggestion(s: Suggested | None) -> dict[str, Any]:
    if s is None:
        return {"suggested_label": None, "suggested_similarity": None, "suggested_from": None}
    return {
        "suggested_label": s.label,
        "suggested_similarity": s.similarity,
        "suggested_from": s.from_object,
    }


def _params(params: dict[str, Any]) -> str:
    return json.dumps(params, sort_keys=True)


def stage(ws: WriteSet, changes: Iterable[ch.Change], alloc: Callable[[str], int]) -> None:
    """Add the rows of ``changes`` to ``ws``, in order (``alloc("answers" | "events")``:
    the next id of those tables)."""
    for c in changes:
        match c:
            case ch.EventRaised():
                event_id = alloc("events")
                ws.events.append(
                    {
                        "id": event_id,
                        "stream_id": c.stream_id,
                        "type": c.type,
                        "data": json.dumps(c.data, separators=(",", ":"), allow_nan=False),
                        "created_at": c.at,
                    }
                )
                ws.pushed.append(
                    {
                        "id": event_id,
                        "type": c.type,
                        "stream": c.stream,
                        "time": c.at.isoformat(),
                        "data": c.data,
                    }
                )
            case ch.ObjectInserted():
                ws.objects.append(
                    {
                        "id": c.object_id,
                        "stream_id": c.stream_id,
                        "vertex": c.vertex,
                        "kind": c.kind,
                        "role": int(c.role),
                        "center_id": c.center_id,
                        "stored_delta": c.stored_delta,
                        "queried": c.queried,
                        "represented_by": c.represented_by,
                        "label": c.label.value,
                        "label_source": c.label.source,
                        "label_confidence": c.label.confidence,
                        "labelled_by": None,
                        "source_ref": c.source_ref,
                        "ground_truth": c.ground_truth,
                        "created_at": c.at,
                    }
                )
                ws.features.append(
                    {"object_id": c.object_id, "dtype": c.dtype, "data": c.vector.tobytes()}
                )
                ws.media.extend(
                    {"object_id": c.object_id, "name": n, "content_type": ct, "data": data}
                    for n, ct, data in c.media
                )
            case ch.ObjectMoved():
                if c.dissolved:
                    ws.update_object(c.object_id, role=int(Role.SATELLITE))
                ws.update_object(c.object_id, center_id=c.center_id, stored_delta=c.stored_delta)
            case ch.NeighboursMoved():
                # One row per object and commit: a list moved twice is written once.
                ws.neighbours[c.object_id] = {
                    "object_id": c.object_id,
                    "answer_ids": np.asarray(c.answer_ids, dtype="<i8").tobytes(),
                    "distances": np.asarray(c.distances, dtype="<f8").tobytes(),
                }
            case ch.ObjectQueried():
                ws.update_object(c.object_id, queried=True)
            case ch.ObjectLabelled():
                lab = c.label
                ws.update_object(
                    c.object_id,
                    label=lab.value,
                    label_source=lab.source,
                    label_confidence=lab.confidence,
                )
                if not c.keep_by:
                    ws.update_object(c.object_id, labelled_by=c.by)
            case ch.QueryOpened():
                ws.queries.append(
                    {
                        "id": c.query_id,
                        "stream_id": c.stream_id,
                        "object_id": c.object_id,
                        "status": "pending",
                        "cluster_size": c.cluster_size,
                        "priority": c.priority,
                        **_suggestion(c.suggested),
                        "created_at": c.at,
                    }
                )
            case ch.QueryWithdrawn():
                ws.update_query(
                    c.query_id, status="withdrawn", leased_by=None, lease_expires_at=None
                )
            case ch.QueryAnswered():
                ws.update_query(
                    c.query_id,
                    status="answered",
                    answer=c.answer,
                    answered_by=c.by,
                    answered_at=c.at,
                    leased_by=None,
                    lease_expires_at=None,
                )
            case ch.QueryReopened():
                ws.update_query(
                    c.query_id,
                    status="pending",
                    answer=None,
                    answered_by=None,
                    answered_at=None,
                    cluster_size=c.cluster_size,
                    priority=c.priority,
                    **_suggestion(c.suggested),
                )
            case ch.QueryResized():
                ws.update_query(c.query_id, cluster_size=c.cluster_size)
            case ch.QuerySuggested():
                ws.update_query(c.query_id, **_suggestion(c.suggested))
            case ch.SuggestionRenamed():
                ws.update_query(c.query_id, suggested_label=c.label)
            case ch.AnswerChanged():
                ws.update_query(c.query_id, answer=c.answer)
            case ch.PriorityChanged():
                ws.update_query(c.query_id, priority=c.priority)
            case ch.LeaseChanged():
                ws.update_query(c.query_id, leased_by=c.user_id, lease_expires_at=c.until)
            case ch.AnswerLogged():
                ws.answers.append(
                    {
                        "id": alloc("answers"),
                        "object_id": c.object_id,
                        "query_id": c.query_id,
                        "user_id": c.user_id,
                        "action": c.action,
                        "label": c.label,
                        "created_at": c.at,
                    }
                )
            case ch.StreamCreated():
                ws.streams.append(
                    {
                        "id": c.stream_id,
                        "name": c.name,
                        "params": _params(c.params),
                        "learner_state": None,
                        "dim": c.dim,
                        "created_at": c.at,
                    }
                )
            case ch.ParamsChanged():
                ws.update_stream(c.stream_id, params=_params(c.params))
            case ch.DimensionFixed():
                ws.update_stream(c.stream_id, dim=c.dim)
            case ch.ControllerChanged():
                ws.update_stream(c.stream_id, learner_state=c.state)
            case ch.LabelSetChanged():
                ws.update_stream(c.stream_id, label_set=c.labels.to_json())
            case ch.ArchivedChanged():
                ws.update_stream(c.stream_id, archived_at=c.at)

"""``app.api.public``: one serialiser per resource, from a stored row or a writer record."""

from __future__ import annotations

from datetime import datetime, timedelta
from typing import Any

from app.api.public import object_public, query_public, suggested
from app.clock import utcnow

CREATED = datetime(2026, 12, 17, 12, 0, 0)  # naive, as SQLite returns it


def _row(**over: Any) -> dict[str, Any]:
    row = {
        "id": 7,
        "stream": "s",
        "vertex": 3,
        "kind": "features",
        "role": 2,
        "center_id": 5,
        "label": None,
        "label_source": "pending",
        "label_confidence": None,
        "query_id": None,
        "source_ref": "cam/1",
        "ground_truth": "mug",
        "created_at": CREATED,
        "suggested_label": "cup",
        "suggested_similarity": 0.5,
        "suggested_from": 2,
    }
    return {**row, **over}


def test_an_object_row_and_the_writers_record_of_it_give_the_same_object() -> None:
    from_row = object_public(_row(), ["rgb"])
    record = from_row.model_dump(exclude={"media", "ground_truth"})
    assert object_public(record, ["rgb"], ground_truth="mug") == from_row
    assert from_row.role == "satellite"
    assert from_row.cluster == 5
    assert from_row.created_at == "2026-12-17T12:00:00+00:00"


def test_the_guess_is_shown_only_while_pending() -> None:
    guess = object_public(_row()).suggested
    assert guess is not None
    assert (guess.label, guess.similarity, guess.from_object) == ("cup", 0.5, 2)
    assert object_public(_row(label="mug", label_source="human")).suggested is None
    assert object_public(_row(suggested_label=None)).suggested is None
    assert suggested({"status": "answered", "suggested_label": "cup"}) is None


def test_a_query_shows_its_lease_only_until_it_expires() -> None:
    row = {
        "id": 1,
        "stream": "s",
        "object_id": 5,
        "status": "pending",
        "cluster_size": 4,
        "priority": None,
        "suggested_label": None,
        "suggested_similarity": None,
        "suggested_from": None,
        "leased_by_name": "sup",
        "lease_expires_at": utcnow() + timedelta(minutes=1),
        "answer": None,
        "answered_by_name": None,
        "answered_at": None,
        "created_at": CREATED,
    }
    held = query_public(row)
    assert held.leased_by == "sup"
    assert held.priority == 4  # the cluster size where no priority is stored
    gone = query_public({**row, "lease_expires_at": utcnow() - timedelta(seconds=1)})
    assert (gone.leased_by, gone.lease_expires_at) == (None, None)

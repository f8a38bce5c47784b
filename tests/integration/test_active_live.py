"""The default learner behind a real ``oscl serve``: budget, predicted labels, restarts.

A robot posts well separated clusters to a server whose new streams get the default
learner (``OSCL_LEARNER=active``); a supervisor answers the queue over HTTP while a
WebSocket client watches. On SQLite and PostgreSQL (the ``backend`` fixture).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import pytest

from tests.support.api import (
    OBJECTS,
    all_objects,
    all_queries,
    clustered,
    credentials,
    ok,
    post_all,
)

if TYPE_CHECKING:
    import httpx

    from .conftest import Live

pytestmark = pytest.mark.slow


def answer_queue(sup: httpx.Client) -> list[int]:
    """Lease and answer the most valuable query until none is left; the objects asked."""
    asked = []
    while (r := sup.post("/api/v1/queries/next")).status_code != 204:
        q = ok(r)
        truth = ok(sup.get(f"{OBJECTS}/{q['object_id']}"))["ground_truth"]
        body = ok(sup.post(f"/api/v1/queries/{q['id']}/answer", json={"label": truth}))
        assert body["query"]["status"] == "answered"
        asked.append(q["object_id"])
    return asked


def test_an_active_stream_asks_within_budget_and_predicts_every_object(live: Live) -> None:
    server = live.server(learner="active", budget="0.15", omega="3")
    key = credentials(server)
    server.start()
    items = clustered(80, seed=4)
    with server.events(key) as ws:
        recs = post_all(server, key, items)
        sup = server.supervisor("sup")
        pending = all_queries(sup, "pending")
        assert 4 <= len(pending) <= 20  # 15 % of 80, steered; each new cluster asked at once
        priorities = [q["priority"] for q in pending]
        assert priorities == sorted(priorities, reverse=True), "not most valuable first"
        answered = answer_queue(sup)
        assert sorted(answered) == sorted(q["object_id"] for q in pending)
        objs = all_objects(sup)
        last = ok(sup.get("/api/v1/stats"))["last_event_id"]
        events = ws.wait_for_id(last)

    asked = {q["object_id"] for q in pending}
    assert {o["label_source"] for o in objs} == {"human", "predicted"}
    for o in objs:
        if o["id"] in asked:
            assert (o["label_source"], o["label_confidence"]) == ("human", 1.0)
        else:
            assert o["label_source"] == "predicted"
            assert 0.0 < o["label_confidence"] <= 1.0
    right = sum(o["label"] == o["ground_truth"] for o in objs)
    assert right >= 0.9 * len(recs)  # well separated clusters
    # Every label the API shows is the last one the socket pushed for that object.
    pushed: dict[int, tuple[str, str, float]] = {}
    for e in events:
        if e["type"] == "labels.changed":
            for c in e["data"]["changes"]:
                pushed[c["object_id"]] = (c["label"], c["source"], c["confidence"])
    for o in objs:
        assert pushed[o["id"]] == (o["label"], o["label_source"], o["label_confidence"])

    # A restart (under another default learner) reloads the same labels and keeps asking
    # the same way: the stream keeps the learner it was created with.
    server.stop()
    server.env["OSCL_LEARNER"] = "exemplar"
    server.start()
    sup = server.supervisor("sup")
    assert all_objects(sup) == objs
    more = post_all(server, key, clustered(20, seed=5))
    assert all(r["label_source"] in ("predicted", "human", "pending") for r in more)
    assert {r["label_source"] for r in more} != {"pending"}

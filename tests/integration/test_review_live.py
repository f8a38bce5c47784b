"""The review queue behind a real ``oscl serve``: a correction reaches a WebSocket client
as a human relabel, and the verdicts survive a restart. On SQLite and PostgreSQL."""

from __future__ import annotations

from typing import TYPE_CHECKING

import pytest

from tests.support.api import OBJECTS, answer_all, clustered, credentials, ok, post_all

if TYPE_CHECKING:
    from .conftest import Live

pytestmark = pytest.mark.slow

REVIEW = "/api/v1/review"


def test_a_correction_is_pushed_and_the_verdicts_survive_a_restart(live: Live) -> None:
    server = live.server(omega="3", learner="exemplar")
    key = credentials(server)
    server.start()
    post_all(server, key, clustered(30, seed=5, classes=3))
    sup = server.supervisor("sup")
    answer_all(sup)

    first = ok(sup.get(f"{REVIEW}/next", params={"stream": "default"}))["item"]
    assert first is not None
    oid, shown = first["object"]["id"], first["object"]["label"]
    assert first["object"]["label_source"] == "propagated"
    other = next(c for c in ("class-0", "class-1", "class-2") if c != shown)
    with server.events(key) as events:
        body = {"verdict": "correct", "shown_label": shown, "label": other, "reason": "uncertain"}
        done = ok(sup.post(f"{REVIEW}/{oid}", json=body))
        assert done["label"] == other
        last = ok(sup.get("/api/v1/stats"))["last_event_id"]
        pushed = [e for e in events.wait_for_id(last) if e["type"] == "labels.changed"]
    changes = [c for e in pushed for c in e["data"]["changes"] if c["object_id"] == oid]
    assert [(c["label"], c["source"]) for c in changes] == [(other, "human")]
    assert ok(sup.get(f"{OBJECTS}/{oid}"))["label"] == other

    second = ok(sup.get(f"{REVIEW}/next", params={"stream": "default"}))["item"]
    body = {"verdict": "agree", "shown_label": second["object"]["label"]}
    ok(sup.post(f"{REVIEW}/{second['object']['id']}", json=body))
    before = ok(sup.get(f"{REVIEW}/stats", params={"stream": "default"}))["data"][0]
    assert (before["overall"]["reviews"], before["overall"]["agreed"]) == (2, 1)

    server.stop()
    server.start()
    sup = server.supervisor("sup")
    after = ok(sup.get(f"{REVIEW}/stats", params={"stream": "default"}))["data"][0]
    assert after == before
    listed = ok(sup.get(REVIEW, params={"stream": "default"}))["data"]
    assert [r["verdict"] for r in listed] == ["agree", "correct"]
    assert listed[1]["object_id"] == oid
    assert (listed[1]["shown_label"], listed[1]["label"], listed[1]["by"]) == (shown, other, "sup")
    assert ok(sup.get(f"{OBJECTS}/{oid}"))["label_source"] == "human"

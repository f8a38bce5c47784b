"""Label sets behind a real ``oscl serve``: a merge reaches every WebSocket client and
survives a restart; an archived stream refuses posts. On SQLite and PostgreSQL."""

from __future__ import annotations

from typing import TYPE_CHECKING

import pytest

from tests.support.api import OBJECTS, all_objects, answer_all, clustered, credentials, ok, post_all

if TYPE_CHECKING:
    from .conftest import Live

pytestmark = pytest.mark.slow


def test_a_merge_reaches_a_second_websocket_client_and_survives_a_restart(live: Live) -> None:
    server = live.server(omega="3", learner="exemplar")
    key = credentials(server)
    server.add_user("root", "admin")
    server.start()
    post_all(server, key, clustered(40, seed=7, classes=3))
    sup = server.supervisor("sup")
    answer_all(sup)
    before = all_objects(sup)
    assert {o["label"] for o in before} == {"class-0", "class-1", "class-2"}
    admin = server.supervisor("root")

    with server.events(key) as first, server.events(key, stream="default") as second:
        body = {"label": "class-1", "to": "CLASS-0"}
        done = ok(admin.post("/api/v1/streams/default/labels:merge", json=body))
        moved = {o["id"] for o in before if o["label"] == "class-1"}
        assert done["changed"] == len(moved)
        names = [d["name"] for d in done["label_set"]["labels"]]
        assert sorted(names) == ["class-0", "class-2"]  # in the order they were answered
        last = ok(sup.get("/api/v1/stats"))["last_event_id"]
        for reader in (first, second):
            events = reader.wait_for_id(last)
            [merge] = [e for e in events if e["type"] == "labels.changed"]
            assert merge["stream"] == "default"
            assert merge["data"]["cause"] == "merge"
            assert merge["data"]["renamed"] == {"class-1": "class-0"}
            assert {c["object_id"] for c in merge["data"]["changes"]} == moved
            assert {c["label"] for c in merge["data"]["changes"]} == {"class-0"}
            assert [d["name"] for d in merge["data"]["label_set"]["labels"]] == names

    after = all_objects(sup)
    want = [{**o, "label": "class-0" if o["label"] == "class-1" else o["label"]} for o in before]
    assert after == want
    server.stop()
    server.start()
    sup = server.supervisor("sup")
    assert all_objects(sup) == want
    # An answer in the merged spelling lands on the label it joined.
    one = next(o for o in want if o["id"] in moved)
    ok(sup.post(f"{OBJECTS}/{one['id']}/label", json={"label": "Class-1"}))
    assert ok(sup.get(f"{OBJECTS}/{one['id']}"))["label"] == "class-0"


def test_an_archived_stream_refuses_posts_until_unarchived(live: Live) -> None:
    server = live.server(learner="exemplar")
    key = credentials(server)
    server.add_user("root", "admin")
    server.start()
    admin = server.supervisor("root")
    ok(admin.post("/api/v1/streams", json={"name": "old"}), 201)
    ok(admin.patch("/api/v1/streams/old", json={"archived": True}))
    item = {**clustered(1, seed=1)[0], "stream": "old"}
    with server.robot(key) as robot:
        r = robot.post(OBJECTS, json=item)
        assert r.status_code == 409
        assert "archived" in r.json()["detail"]
    server.stop()
    server.start()
    with server.robot(key) as robot:
        assert robot.post(OBJECTS, json=item).status_code == 409
        admin = server.supervisor("root")
        assert ok(admin.get("/api/v1/streams"))["data"] == []
        ok(admin.patch("/api/v1/streams/old", json={"archived": False}))
        ok(robot.post(OBJECTS, json=item), 201)

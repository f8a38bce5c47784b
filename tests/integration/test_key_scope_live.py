"""Robot keys scoped to streams, over real HTTP and WebSockets, on SQLite and PostgreSQL.

Two robots of different fleets share one ``oscl serve``: the arm's key is made with
``oscl keys add arm-1 --stream arm``. It posts to ``arm`` (creating it) but not to the
cart's stream (403 naming both), lists and replays only ``arm``'s objects and events,
gets a 404 for a cart object as for a missing one, and a socket asking for the cart's
stream is closed with code 1008 and the reason. The cart's unscoped key and the
supervisor still see everything.
"""

from __future__ import annotations

import contextlib
import json
from typing import TYPE_CHECKING

import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from tests.support.api import OBJECTS, all_objects, clustered, credentials, ok

if TYPE_CHECKING:
    from .conftest import Live

pytestmark = pytest.mark.slow


def test_a_scoped_key_posts_and_reads_only_its_streams(live: Live) -> None:
    server = live.server()
    cart_key = credentials(server)
    arm_key = server.cli("keys", "add", "arm-1", "--stream", "arm").strip()
    listed = server.cli("keys", "list")
    assert "arm-1" in listed
    assert "\tarm\n" in listed
    server.start()
    arm, cart, sup = server.robot(arm_key), server.robot(cart_key), server.supervisor("sup")

    mine = [ok(arm.post(OBJECTS, json={**p, "stream": "arm"}), 201) for p in clustered(6, seed=1)]
    theirs = [
        ok(cart.post(OBJECTS, json={**p, "stream": "cart"}), 201) for p in clustered(6, seed=2)
    ]
    r = arm.post(OBJECTS, json={**clustered(1, seed=3)[0], "stream": "cart"})
    assert r.status_code == 403, r.text
    assert "'cart'" in r.json()["detail"]
    assert "'arm'" in r.json()["detail"]
    batch = [{**p, "stream": s} for p, s in zip(clustered(2, seed=4), ("arm", "cart"), strict=True)]
    assert arm.post(f"{OBJECTS}/batch", json={"objects": batch}).status_code == 403

    ids = [o["id"] for o in mine]
    assert [o["id"] for o in ok(arm.get(OBJECTS, params={"limit": 1000}))["data"]] == ids
    assert arm.get(OBJECTS, params={"stream": "cart"}).status_code == 404
    other = arm.get(f"{OBJECTS}/{theirs[0]['id']}")
    missing = arm.get(f"{OBJECTS}/{10**9}")
    assert (other.status_code, missing.status_code) == (404, 404)
    assert [s["name"] for s in ok(arm.get("/api/v1/streams"))["data"]] == ["arm"]
    assert ok(arm.get("/api/v1/stats"))["objects"] == len(mine)
    # Nothing changed for the others: every object, the cart's from the cart's key too.
    assert len(all_objects(sup)) == len(mine) + len(theirs)
    assert ok(cart.get(f"{OBJECTS}/{mine[0]['id']}"))["stream"] == "arm"

    headers = {"X-API-Key": arm_key}
    with connect(server.ws_url(after=0), additional_headers=headers, open_timeout=30) as ws:
        replayed = []
        while (msg := json.loads(ws.recv(timeout=60)))["type"] != "ready":
            replayed.append(msg)
        created = [e["data"]["id"] for e in replayed if e["type"] == "object.created"]
        assert created == ids
        assert {e["stream"] for e in replayed} == {"arm"}
        ok(cart.post(OBJECTS, json={**clustered(1, seed=5)[0], "stream": "cart"}), 201)
        rec = ok(arm.post(OBJECTS, json={**clustered(1, seed=6)[0], "stream": "arm"}), 201)
        live_event = json.loads(ws.recv(timeout=60))
        assert (live_event["stream"], live_event["data"]["id"]) == ("arm", rec["id"])

    with connect(
        server.ws_url(stream="cart"), additional_headers=headers, open_timeout=30
    ) as refused:
        with contextlib.suppress(ConnectionClosed):
            while True:
                refused.recv(timeout=30)
        assert refused.close_code == 1008
        assert "'cart'" in str(refused.close_reason)
        assert "'arm'" in str(refused.close_reason)

"""Robot keys scoped to streams: a scoped key posts to and reads only its own streams.

Posting elsewhere is a 403 naming the stream and the key's streams; another stream's
objects, clusters and the stream itself are answered as if they did not exist (404);
a WebSocket asking for another stream is closed at once (code 1008, with the reason).
Unscoped keys, supervisors and admins are unchanged.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from alembic import command
from alembic.config import Config
from sqlalchemy import text
from starlette.websockets import WebSocketDisconnect

from app.cli import main
from app.db.engine import MIGRATIONS, make_engine
from tests.app.conftest import Service, b64, rgbd_crop, vec

OBJECTS = "/api/v1/objects"


def scoped(svc: Service, name: str, *streams: str) -> dict[str, str]:
    _, key = svc.state.auth.add_key(name, streams=list(streams))
    return {"X-API-Key": key}


@pytest.fixture
def fleet(svc: Service, robot: dict[str, str]) -> dict[str, Any]:
    """Two streams of a shared server, an arm's key scoped to ``arm``, and their objects."""
    arm = [svc.post(robot, vec(n), stream="arm") for n in "AAB"]
    cart = [svc.post(robot, vec(n), stream="cart") for n in "CCD"]
    return {"key": scoped(svc, "arm-1", "arm"), "arm": arm, "cart": cart}


# ----------------------------------------------------------------------- posting
def test_a_scoped_key_posts_to_its_stream_and_not_to_another(
    svc: Service, fleet: dict[str, Any]
) -> None:
    key = fleet["key"]
    assert svc.post(key, vec("A"), stream="arm")["stream"] == "arm"
    before = svc.state.reads.streams.stats()["objects"]
    r = svc.client.post(OBJECTS, json={"features": vec("A"), "stream": "cart"}, headers=key)
    assert r.status_code == 403, r.text
    assert "'cart'" in r.text
    assert "'arm'" in r.text
    # Without a stream the object would go to the default stream: not the key's either.
    r = svc.client.post(OBJECTS, json={"features": vec("A")}, headers=key)
    assert r.status_code == 403, r.text
    assert "'default'" in r.text
    assert svc.state.reads.streams.stats()["objects"] == before


def test_a_batch_with_one_object_outside_the_scope_stores_none(
    svc: Service, fleet: dict[str, Any]
) -> None:
    key = fleet["key"]
    before = svc.state.reads.streams.stats()["objects"]
    objs = [{"features": vec("A"), "stream": "arm"}, {"features": vec("C"), "stream": "cart"}]
    r = svc.client.post(f"{OBJECTS}/batch", json={"objects": objs}, headers=key)
    assert r.status_code == 403, r.text
    assert "object 1: " in r.text
    assert "'cart'" in r.text
    assert svc.state.reads.streams.stats()["objects"] == before
    r = svc.client.post(f"{OBJECTS}/batch", json={"objects": objs[:1] * 2}, headers=key)
    assert r.status_code == 201, r.text


def test_raw_input_outside_the_scope_is_refused_before_any_feature_work(
    svc: Service, fleet: dict[str, Any]
) -> None:
    rgb, depth = rgbd_crop()
    pts = np.random.default_rng(0).uniform(0, 1, (50, 3)).astype(np.float32)
    for body in (
        {"rgb": b64(rgb), "depth": b64(depth), "stream": "cart"},
        {"points": pts.tolist(), "stream": "cart"},
    ):
        r = svc.client.post(OBJECTS, json=body, headers=fleet["key"])
        assert r.status_code == 403, r.text
        assert "'cart'" in r.text


def test_a_key_scoped_to_a_new_stream_creates_it_by_posting(svc: Service) -> None:
    key = scoped(svc, "new", "fresh", "later")
    assert svc.post(key, vec("A"), stream="fresh")["stream"] == "fresh"
    assert "fresh" in svc.state.writer.stream_names()
    assert "later" not in svc.state.writer.stream_names()


# ----------------------------------------------------------------------- reading
def test_listings_show_the_keys_streams_only(
    svc: Service, fleet: dict[str, Any], robot: dict[str, str]
) -> None:
    key, arm = fleet["key"], fleet["arm"]
    listed = svc.get(key, OBJECTS)["data"]
    assert [o["id"] for o in listed] == [o["id"] for o in arm]
    assert {c["stream"] for c in svc.get(key, "/api/v1/clusters")["data"]} == {"arm"}
    whole = svc.get(robot, "/api/v1/clusters", stream="arm")
    assert svc.get(key, "/api/v1/clusters") == whole
    assert [s["name"] for s in svc.get(key, "/api/v1/streams")["data"]] == ["arm"]
    assert svc.get(key, "/api/v1/stats")["objects"] == 3  # its one stream's counts
    assert svc.get(key, "/api/v1/metrics/timeline")["now"]["total_objects"] == 3
    for path in (OBJECTS, "/api/v1/clusters", "/api/v1/stats", "/api/v1/metrics/timeline"):
        r = svc.client.get(path, headers=key, params={"stream": "cart"})
        assert (r.status_code, r.json()["detail"]) == (404, "no stream 'cart'"), path
        assert svc.client.get(path, headers=key, params={"stream": "arm"}).status_code == 200


def test_another_streams_object_is_not_found_as_a_missing_one_is(
    svc: Service, fleet: dict[str, Any]
) -> None:
    key, theirs, mine = fleet["key"], fleet["cart"][0]["id"], fleet["arm"][0]["id"]
    for path in (
        "{}",
        "{}/cluster",
        "{}/media/rgb",
        "{}/views/features.png",
        "{}/cloud.npy",
    ):
        url = f"{OBJECTS}/{path}"
        other = svc.client.get(url.format(theirs), headers=key)
        missing = svc.client.get(url.format(10**9), headers=key)
        assert other.status_code == missing.status_code == 404, url
        assert other.json()["detail"] == f"no object {theirs}", url
    for path in ("{}", "{}/cluster", "{}/views/features.png"):
        assert svc.client.get(f"{OBJECTS}/{path}".format(mine), headers=key).status_code == 200
    r = svc.client.get(f"/api/v1/clusters/{theirs}", headers=key)
    assert (r.status_code, r.json()["detail"]) == (404, f"no object {theirs}")
    assert svc.client.get(f"/api/v1/clusters/{mine}", headers=key).status_code == 200


def test_another_stream_is_not_found(svc: Service, fleet: dict[str, Any]) -> None:
    key = fleet["key"]
    for path in ("/api/v1/streams/cart", "/api/v1/streams/cart/labels"):
        r = svc.client.get(path, headers=key)
        assert (r.status_code, r.json()["detail"]) == (404, "no stream 'cart'"), path
    assert svc.client.get("/api/v1/streams/cart/export", headers=key).status_code == 404
    assert svc.client.get("/api/v1/streams/arm/export", headers=key).status_code == 200
    assert svc.get(key, "/api/v1/streams/arm")["name"] == "arm"
    r = svc.client.get("/api/v1/labels", headers=key, params={"stream": "cart"})
    assert r.status_code == 404


def test_a_key_of_several_streams_names_one_for_a_summary(
    svc: Service, fleet: dict[str, Any], robot: dict[str, str]
) -> None:
    svc.post(robot, vec("E"), stream="dock")
    both = scoped(svc, "both", "arm", "cart")
    assert len(svc.get(both, OBJECTS)["data"]) == 6
    assert {s["name"] for s in svc.get(both, "/api/v1/streams")["data"]} == {"arm", "cart"}
    r = svc.client.get("/api/v1/stats", headers=both)
    assert r.status_code == 403, r.text
    assert "'arm', 'cart'" in r.text
    assert "?stream=" in r.text
    assert svc.get(both, "/api/v1/stats", stream="cart")["objects"] == 3


def test_unscoped_keys_and_supervisors_see_every_stream(
    svc: Service, fleet: dict[str, Any], robot: dict[str, str], sup: dict[str, str]
) -> None:
    for who in (robot, sup):
        assert len(svc.get(who, OBJECTS)["data"]) == 6
        assert svc.get(who, "/api/v1/stats")["objects"] == 6
        assert svc.obj(who, fleet["cart"][0]["id"])["stream"] == "cart"
    assert svc.post(robot, vec("A"), stream="anywhere")["stream"] == "anywhere"


# --------------------------------------------------------------------- WebSocket
def test_a_socket_for_another_stream_is_refused(svc: Service, fleet: dict[str, Any]) -> None:
    with (
        pytest.raises(WebSocketDisconnect) as info,
        svc.client.websocket_connect("/api/v1/events?stream=cart", headers=fleet["key"]) as ws,
    ):
        ws.receive_json()  # pragma: no cover - the server closes at once
    assert info.value.code == 1008
    assert "'arm'" in info.value.reason
    assert "'cart'" in info.value.reason


def test_a_socket_gets_the_keys_streams_events_only(
    svc: Service, fleet: dict[str, Any], robot: dict[str, str]
) -> None:
    both = scoped(svc, "both", "arm", "dock")
    mine = {o["id"] for o in fleet["arm"]}
    with svc.client.websocket_connect("/api/v1/events?after=0", headers=both) as ws:
        replayed = []
        while (msg := ws.receive_json())["type"] != "ready":
            replayed.append(msg)
        assert {e["stream"] for e in replayed} == {"arm"}
        assert {e["data"]["id"] for e in replayed if e["type"] == "object.created"} == mine
        svc.post(robot, vec("C"), stream="cart")  # not shown
        rec = svc.post(robot, vec("E"), stream="dock")
        live = ws.receive_json()
    assert (live["stream"], live["type"], live["data"]["id"]) == (
        "dock",
        "object.created",
        rec["id"],
    )


# ------------------------------------------------------------- admin API and CLI
def test_the_admin_api_creates_and_lists_scoped_keys(svc: Service) -> None:
    admin = svc.user("root", "admin")
    r = svc.client.post(
        "/api/v1/keys", json={"name": "arm-2", "streams": ["arm", "arm"]}, headers=admin
    )
    assert r.status_code == 201, r.text
    assert r.json()["streams"] == ["arm"]
    key = {"X-API-Key": r.json()["key"]}
    assert svc.client.post(OBJECTS, json={"features": vec("A")}, headers=key).status_code == 403
    listed = {k["name"]: k["streams"] for k in svc.get(admin, "/api/v1/keys")["data"]}
    assert listed == {"arm-2": ["arm"]}
    for bad in ([], ["a b"]):
        r = svc.client.post("/api/v1/keys", json={"name": "x", "streams": bad}, headers=admin)
        assert r.status_code == 422, r.text


def test_oscl_keys_add_with_streams(
    tmp_path: Path, clean_env: None, fast_passwords: None, capsys: pytest.CaptureFixture[str]
) -> None:
    data = str(tmp_path / "store")
    assert (
        main(["keys", "add", "arm-1", "--stream", "arm", "--stream", "dock", "--data-dir", data])
        == 0
    )
    out = capsys.readouterr()
    assert "stream(s) arm, dock" in out.err
    assert main(["keys", "add", "any", "--data-dir", data]) == 0
    capsys.readouterr()
    assert main(["keys", "add", "bad", "--stream", "a b", "--data-dir", data]) == 2
    assert "not a stream name: 'a b'" in capsys.readouterr().err
    assert main(["keys", "list", "--data-dir", data]) == 0
    rows = [line.split("\t") for line in capsys.readouterr().out.splitlines()]
    assert [(r[1], r[4]) for r in rows] == [("arm-1", "arm,dock"), ("any", "all streams")]


# --------------------------------------------------------------------- migration
def test_the_migration_leaves_existing_keys_unscoped(tmp_path: Path) -> None:
    engine = make_engine(f"sqlite:///{tmp_path / 'old.db'}", sqlite_synchronous="NORMAL")
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    with engine.begin() as conn:
        cfg.attributes["connection"] = conn
        command.upgrade(cfg, "0004")
        conn.execute(
            text(
                "INSERT INTO api_keys (id, name, key_hash, prefix, created_at) "
                "VALUES (1, 'old', 'h', 'oscl_', '2026-01-01')"
            )
        )
        command.upgrade(cfg, "0005")
        assert conn.execute(text("SELECT name, streams FROM api_keys")).one() == ("old", None)
        command.downgrade(cfg, "0004")
        assert conn.execute(text("SELECT name FROM api_keys")).scalar_one() == "old"
    engine.dispose()

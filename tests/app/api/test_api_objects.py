"""``/api/v1/objects``: ingest, read back, batches, media, streams."""

from __future__ import annotations

import io
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from tests.app.conftest import (
    DIM,
    Service,
    b64,
    make_settings,
    rgbd_crop,
    running_service,
    vec,
)


def test_first_object_is_a_center_with_a_query(
    svc: Service, robot: dict[str, str], sup: dict[str, str]
) -> None:
    r = svc.client.post("/api/v1/objects", json={"features": vec("A")}, headers=robot)
    assert r.status_code == 201
    rec = r.json()
    assert rec["role"] == "center"
    assert rec["cluster"] == rec["id"]
    assert rec["vertex"] == 0
    assert rec["stream"] == "default"
    assert rec["kind"] == "features"
    assert rec["label"] is None
    assert rec["label_source"] == "pending"
    assert isinstance(rec["query_id"], int)
    q = svc.get(sup, f"/api/v1/queries/{rec['query_id']}")
    assert q["object_id"] == rec["id"]
    assert q["status"] == "pending"
    assert q["cluster_size"] == 1


def test_a_duplicate_is_a_satellite_without_a_query(svc: Service, robot: dict[str, str]) -> None:
    center, sat = svc.post_many(robot, "AA")
    assert sat["role"] == "satellite"
    assert sat["cluster"] == center["id"]
    assert sat["query_id"] is None
    assert sat["label_source"] == "pending"
    assert sat["vertex"] == 1


def test_get_object_matches_what_the_post_returned(svc: Service, robot: dict[str, str]) -> None:
    posted = svc.post(robot, vec("A"), source_ref="cam0/17", ground_truth="mug")
    got = svc.obj(robot, posted["id"])
    for key in ("id", "stream", "vertex", "kind", "role", "cluster", "label", "label_source"):
        assert got[key] == posted[key], key
    assert got["query_id"] == posted["query_id"]
    assert got["source_ref"] == "cam0/17"
    assert got["ground_truth"] == "mug"
    assert got["media"] == []


def test_a_satellite_of_an_answered_center_comes_back_labelled(
    svc: Service, robot: dict[str, str], sup: dict[str, str]
) -> None:
    center = svc.post(robot, vec("A"))
    svc.answer(sup, center["query_id"], "mug")
    sat = svc.post(robot, vec("A"))
    assert (sat["label"], sat["label_source"]) == ("mug", "propagated")
    assert svc.obj(robot, sat["id"])["label"] == "mug"


def test_list_pages_with_after_and_limit(svc: Service, robot: dict[str, str]) -> None:
    ids = [r["id"] for r in svc.post_many(robot, "AAABBBC")]
    page = svc.get(robot, "/api/v1/objects", limit=3)
    assert [o["id"] for o in page["data"]] == ids[:3]
    assert page["count"] == 3
    page = svc.get(robot, "/api/v1/objects", after=ids[2], limit=3)
    assert [o["id"] for o in page["data"]] == ids[3:6]
    page = svc.get(robot, "/api/v1/objects", after=ids[5], limit=3)
    assert [o["id"] for o in page["data"]] == ids[6:]
    assert svc.get(robot, "/api/v1/objects", after=ids[-1])["data"] == []


def test_list_filters_by_label_source(
    svc: Service, robot: dict[str, str], sup: dict[str, str]
) -> None:
    a = svc.post_many(robot, "AAA")
    svc.post_many(robot, "BB")
    svc.answer(sup, a[0]["query_id"], "mug")
    human = svc.get(robot, "/api/v1/objects", label_source="human")["data"]
    propagated = svc.get(robot, "/api/v1/objects", label_source="propagated")["data"]
    pending = svc.get(robot, "/api/v1/objects", label_source="pending")["data"]
    assert [o["id"] for o in human] == [a[0]["id"]]
    assert [o["id"] for o in propagated] == [a[1]["id"], a[2]["id"]]
    assert len(pending) == 2
    assert all(o["label_source"] == "pending" for o in pending)


def test_batch_returns_records_in_order(svc: Service, robot: dict[str, str]) -> None:
    names = "AABBA"
    body = {"objects": [{"features": vec(n), "source_ref": f"r{i}"} for i, n in enumerate(names)]}
    r = svc.client.post("/api/v1/objects/batch", json=body, headers=robot)
    assert r.status_code == 201, r.text
    out = r.json()
    assert out["count"] == 5
    recs = out["data"]
    assert [o["source_ref"] for o in recs] == [f"r{i}" for i in range(5)]
    assert [o["vertex"] for o in recs] == list(range(5))
    assert [o["id"] for o in recs] == sorted(o["id"] for o in recs)
    # Each record is the state right after its own insertion: the first B joins A,
    # the second B becomes a center and pulls the first one in.
    assert [o["role"] for o in recs] == ["center", "satellite", "satellite", "center", "satellite"]
    assert recs[2]["cluster"] == recs[0]["id"]
    assert svc.obj(robot, recs[2]["id"])["cluster"] == recs[3]["id"]
    assert [o["query_id"] is not None for o in recs] == [True, False, False, True, False]


def test_a_failed_batch_stores_nothing(svc: Service, robot: dict[str, str]) -> None:
    first = svc.post_many(robot, "AB")
    before = svc.stats(robot)
    body = {"objects": [{"features": vec("A")}, {"features": vec("C")}, {"features": [1.0] * 7}]}
    r = svc.client.post("/api/v1/objects/batch", json=body, headers=robot)
    assert r.status_code == 422
    assert "object 2" in r.json()["detail"]
    assert svc.stats(robot) == before
    # The next insert gets the vertex (and id) that the batch's first object would have had.
    nxt = svc.post(robot, vec("C"))
    assert nxt["vertex"] == 2
    assert nxt["id"] == first[-1]["id"] + 1


def test_a_batch_refused_by_validation_names_the_index(svc: Service, robot: dict[str, str]) -> None:
    svc.post(robot, vec("A"))
    before = svc.stats(robot)
    raw = (
        b'{"objects": [{"features": [0, 0, 0, 0]}, {"features": [0, 0, 0, 0]},'
        b' {"features": [0, NaN, 0, 0]}]}'
    )
    r = svc.client.post(
        "/api/v1/objects/batch",
        content=raw,
        headers={**robot, "Content-Type": "application/json"},
    )
    assert r.status_code == 422
    [err] = r.json()["detail"]
    assert err["loc"][:2] == ["objects", 2]
    assert svc.stats(robot) == before


def test_a_batch_with_a_bad_crop_names_the_index(svc: Service, robot: dict[str, str]) -> None:
    _, depth = rgbd_crop()
    body = {
        "objects": [
            {"features": vec("A")},
            {"rgb": "not base64 at all!", "depth": b64(depth), "stream": "rgbd"},
        ]
    }
    r = svc.client.post("/api/v1/objects/batch", json=body, headers=robot)
    assert r.status_code == 422
    assert "object 1" in r.json()["detail"]
    assert "base64" in r.json()["detail"]
    assert svc.stats(robot)["objects"] == 0


def test_cluster_lists_the_center_first_then_its_satellites(
    svc: Service, robot: dict[str, str]
) -> None:
    a = svc.post_many(robot, "AAA")
    b = svc.post_many(robot, "BB")
    members = svc.get(robot, f"/api/v1/objects/{a[2]['id']}/cluster")
    assert [o["id"] for o in members["data"]] == [o["id"] for o in a]
    assert members["data"][0]["role"] == "center"
    assert {o["cluster"] for o in members["data"]} == {a[0]["id"]}
    b_members = svc.get(robot, f"/api/v1/objects/{b[1]['id']}/cluster")["data"]
    assert sorted(o["id"] for o in b_members) == sorted(o["id"] for o in b)


def test_cluster_pages_reach_every_member(svc: Service, robot: dict[str, str]) -> None:
    # The first B joined A, then moved to the second B when that became a center:
    # it is a member with a smaller id than its center.
    objs = svc.post_many(robot, "ABBBB")[1:]
    center = objs[1]["id"]
    assert objs[0]["id"] < center
    page = svc.get(robot, f"/api/v1/objects/{center}/cluster", limit=2)["data"]
    assert [o["id"] for o in page] == [center, objs[0]["id"]]
    rest = svc.get(robot, f"/api/v1/objects/{center}/cluster", after=page[-1]["id"])["data"]
    assert [o["id"] for o in rest] == [o["id"] for o in objs[2:]]


def test_cluster_pages_of_one_reach_every_member(svc: Service, robot: dict[str, str]) -> None:
    objs = svc.post_many(robot, "ABBBB")[1:]
    center = objs[1]["id"]
    seen: list[int] = []
    after = 0
    while page := svc.get(robot, f"/api/v1/objects/{center}/cluster", after=after, limit=1)["data"]:
        seen += [o["id"] for o in page]
        after = page[-1]["id"]
        assert len(seen) <= len(objs)
    assert sorted(seen) == sorted(o["id"] for o in objs)


def test_concurrent_robots_all_get_distinct_vertices(svc: Service) -> None:
    robots = [svc.robot(f"robot{i}") for i in range(4)]

    def run(headers: dict[str, str]) -> list[dict[str, Any]]:
        return [svc.post(headers, vec("ABCDE"[k % 5]), source_ref=f"{k}") for k in range(25)]

    with ThreadPoolExecutor(len(robots)) as pool:
        results = list(pool.map(run, robots))
    recs = [r for rs in results for r in rs]
    assert sorted(r["vertex"] for r in recs) == list(range(100))
    assert len({r["id"] for r in recs}) == 100
    for rs in results:  # each robot's objects were stored in the order it sent them
        assert [r["vertex"] for r in rs] == sorted(r["vertex"] for r in rs)
    assert svc.stats(robots[0])["objects"] == 100


def test_streams_are_independent(svc: Service, robot: dict[str, str]) -> None:
    a = [svc.post(robot, vec(n), stream="left") for n in "AA"]
    b = svc.post(robot, vec("A"), stream="right")
    wide = svc.post(robot, [1.0] * (DIM + 3), stream="wide")
    assert [o["vertex"] for o in a] == [0, 1]
    assert (b["vertex"], b["role"], b["stream"]) == (0, "center", "right")
    assert b["query_id"] is not None  # its own stream's first object: a center with a query
    assert wide["vertex"] == 0
    assert svc.stats(robot)["streams"] == 3
    assert svc.stats(robot)["clusters"] == 3
    listed = svc.get(robot, "/api/v1/objects", stream="right")["data"]
    assert [o["id"] for o in listed] == [b["id"]]
    assert svc.get(robot, "/api/v1/objects", stream="nowhere")["data"] == []
    # A stream keeps its dimension; another stream's does not matter.
    r = svc.client.post(
        "/api/v1/objects", json={"features": vec("A"), "stream": "wide"}, headers=robot
    )
    assert r.status_code == 422
    assert f"{DIM + 3}-dimensional" in r.json()["detail"]


def f32(values: list[float]) -> str:
    return b64(np.asarray(values, dtype="<f4").tobytes())


def test_features_f32_is_the_same_vector_as_json_numbers(
    svc: Service, robot: dict[str, str]
) -> None:
    rng = np.random.default_rng(8)
    X = rng.normal(size=(12, DIM)).astype(np.float32)
    as_json = [svc.post(robot, [float(v) for v in x], stream="json") for x in X]
    as_f32 = []
    for x in X:
        r = svc.client.post(
            "/api/v1/objects",
            json={"features_f32": f32(x.tolist()), "stream": "f32"},
            headers=robot,
        )
        assert r.status_code == 201, r.text
        as_f32.append(r.json())
    fields = ("vertex", "role", "kind", "label_source")
    assert [[o[k] for k in fields] for o in as_f32] == [[o[k] for k in fields] for o in as_json]
    first = {"json": as_json[0]["id"], "f32": as_f32[0]["id"]}
    assert [o["cluster"] - first["f32"] for o in as_f32] == [
        o["cluster"] - first["json"] for o in as_json
    ]
    snap = {name: svc.state.writer.snapshot(name) for name in ("json", "f32")}
    # The stored similarities are computed from the vectors: equal bits, equal vectors.
    assert np.array_equal(snap["json"]["stored"], snap["f32"]["stored"], equal_nan=True)


@pytest.mark.parametrize(
    ("body", "status", "says"),
    [
        ({"features_f32": "AAAA" * 3 + "AA=="}, 422, "whole number of float32s"),
        ({"features_f32": "%%%%"}, 422, "not valid base64"),
        ({"features_f32": f32([1.0] * (DIM - 1) + [float("nan")])}, 422, "not finite"),
        ({"features_f32": f32([1.0] * (DIM - 1) + [float("inf")])}, 422, f"index {DIM - 1}"),
        ({"features_f32": f32([1.0] * DIM), "features": [1.0] * DIM}, 422, "exactly one"),
        ({"features_f32": f32([1.0] * 5)}, 422, f"{DIM}-dimensional"),
        ({"features_f32": f32([1.0] * 200_001)}, 413, "the limit is"),
    ],
)
def test_bad_features_f32_is_refused_and_changes_nothing(
    svc: Service, robot: dict[str, str], body: dict[str, Any], status: int, says: str
) -> None:
    svc.post(robot, vec("A"))
    before = svc.stats(robot)
    r = svc.client.post("/api/v1/objects", json=body, headers=robot)
    assert r.status_code == status, r.text
    assert says in r.text
    assert svc.stats(robot) == before


def test_a_restart_reloads_the_graph(tmp_path: Path, fast_passwords: None) -> None:
    settings = make_settings(tmp_path)
    with TestClient(create_app(settings)) as client:
        svc = Service(client, settings)
        robot, sup = svc.robot(), svc.user("sup1")
        posted = svc.post_many(robot, "AAB")
        svc.answer(sup, posted[0]["query_id"], "mug")
        posted += svc.post_many(robot, "BC")
        leased = svc.client.post("/api/v1/queries/next", headers=sup).json()
        before = (
            svc.get(robot, "/api/v1/objects")["data"],
            svc.queries(sup),
            svc.queries(sup, status="answered"),
            svc.stats(sup),
        )
        assert before[1][0]["suggested"]["label"] == "mug"
        assert before[1][0]["leased_by"] == "sup1"
    # The stream keeps the parameters it was created with, whatever the new settings say.
    settings = make_settings(tmp_path, omega=25, tau=1.0)
    with TestClient(create_app(settings)) as client:
        svc = Service(client, settings)
        after = (
            svc.get(robot, "/api/v1/objects")["data"],
            svc.queries(sup),
            svc.queries(sup, status="answered"),
            svc.stats(sup),
        )
        assert after == before
        r = svc.answer(svc.user("sup2"), leased["id"], "box", status=409)  # the lease survived
        assert "leased" in r["detail"]
        nxt = svc.post(robot, vec("C"))
        assert nxt["vertex"] == 5
        assert nxt["id"] == posted[-1]["id"] + 1
        assert nxt["role"] == "center"  # with ω = 2 as before, not ω = 25
        assert nxt["suggested"]["label"] == "mug"


# ------------------------------------------------ server-side features (worker processes)
@pytest.fixture(scope="module")
def featured(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    """One app for the tests that spawn a feature worker (it takes seconds to start)."""
    with running_service(tmp_path_factory.mktemp("features")) as svc:
        yield svc


def _dims(svc: Service) -> dict[str, Any]:
    return {s["name"]: s["dim"] for s in svc.state.repo.streams()}


def test_rgbd_crop_media_come_back_byte_identical(featured: Service) -> None:
    robot = featured.robot("rgbd-robot")
    rgb, depth = rgbd_crop(seed=1)
    body = {"rgb": b64(rgb), "depth": b64(depth), "loc": [10, 20], "stream": "rgbd"}
    r = featured.client.post("/api/v1/objects", json=body, headers=robot)
    assert r.status_code == 201, r.text
    rec = r.json()
    assert rec["kind"] == "rgbd"
    assert rec["role"] == "center"
    assert sorted(rec["media"]) == ["depth", "rgb"]
    assert _dims(featured)["rgbd"] == 42_000
    for name, sent in (("rgb", rgb), ("depth", depth)):
        got = featured.client.get(f"/api/v1/objects/{rec['id']}/media/{name}", headers=robot)
        assert got.status_code == 200
        assert got.headers["content-type"] == "image/png"
        assert got.content == sent
    assert sorted(featured.obj(robot, rec["id"])["media"]) == ["depth", "rgb"]
    r = featured.client.get(f"/api/v1/objects/{rec['id']}/media/points", headers=robot)
    assert r.status_code == 404


@pytest.mark.parametrize("width", [3, 4])
def test_point_clouds_are_accepted(featured: Service, width: int) -> None:
    robot = featured.robot(f"lidar{width}")
    rng = np.random.default_rng(width)
    pts = np.c_[rng.uniform(8, 9, 300), rng.uniform(-0.5, 0.5, 300), rng.uniform(-0.5, 0.5, 300)]
    if width == 4:
        pts = np.c_[pts, rng.uniform(0, 1, 300)]
    pts = pts.astype(np.float32)
    body = {"points": pts.tolist(), "stream": "lidar"}
    r = featured.client.post("/api/v1/objects", json=body, headers=robot)
    assert r.status_code == 201, r.text
    rec = r.json()
    assert rec["kind"] == "points"
    assert rec["media"] == ["points"]
    assert _dims(featured)["lidar"] == 21_000
    got = featured.client.get(f"/api/v1/objects/{rec['id']}/media/points", headers=robot)
    assert got.status_code == 200
    back = np.load(io.BytesIO(got.content), allow_pickle=False)
    assert back.shape == (300, width)
    np.testing.assert_array_equal(back, pts)
    # Every listing of the object names the media it has, not only GET /objects/{id}.
    listed = featured.get(robot, "/api/v1/objects", stream="lidar")["data"]
    members = featured.get(robot, f"/api/v1/objects/{rec['cluster']}/cluster")["data"]
    for rows in (listed, members):
        assert {o["id"]: o["media"] for o in rows}[rec["id"]] == ["points"]
    assert featured.obj(robot, rec["id"])["media"] == ["points"]


def test_points_f32_is_the_same_cloud_as_json_numbers(featured: Service) -> None:
    robot = featured.robot("lidar-f32")
    rng = np.random.default_rng(9)
    clouds = [
        np.c_[
            rng.uniform(8, 12, n), rng.uniform(-1, 1, n), rng.uniform(-0.5, 1, n), rng.random(n)
        ].astype(np.float32)
        for n in (120, 300, 80, 200)
    ]
    acks = {}
    for name, encode in (
        ("json", lambda pts: {"points": pts.tolist()}),
        ("f32", lambda pts: {"points_f32": b64(pts.astype("<f4").tobytes()), "point_fields": 4}),
    ):
        acks[name] = []
        for pts in clouds:
            r = featured.client.post(
                "/api/v1/objects", json={**encode(pts), "stream": f"pts-{name}"}, headers=robot
            )
            assert r.status_code == 201, r.text
            acks[name].append(r.json())
    assert [a["kind"] for a in acks["f32"]] == ["points"] * len(clouds)
    fields = ("vertex", "role")
    assert [[a[k] for k in fields] for a in acks["f32"]] == [
        [a[k] for k in fields] for a in acks["json"]
    ]
    snap = {n: featured.state.writer.snapshot(f"pts-{n}") for n in ("json", "f32")}
    # the stored similarities come from the features: equal bits, equal features
    assert np.array_equal(snap["f32"]["stored"], snap["json"]["stored"], equal_nan=True)
    stored = featured.client.get(
        f"/api/v1/objects/{acks['f32'][1]['id']}/media/points", headers=robot
    )
    np.testing.assert_array_equal(np.load(io.BytesIO(stored.content)), clouds[1])
    xyz = b64(clouds[0][:, :3].astype("<f4").tobytes())
    body = {"points_f32": xyz, "point_fields": 3, "stream": "pts-xyz"}
    r = featured.client.post("/api/v1/objects", json=body, headers=robot)
    assert r.status_code == 201, r.text


@pytest.mark.parametrize(
    ("body", "status", "says"),
    [
        ({"points_f32": f32([9.0, 0.0, 0.0, 1.0]), "point_fields": 3}, 422, "rows of 3"),
        ({"points_f32": f32([9.0, 0.0, 0.0])}, 422, "needs 'point_fields'"),
        ({"points_f32": f32([9.0, 0.0, 0.0]), "point_fields": 4}, 422, "rows of 4"),
        ({"points_f32": f32([9.0, 0.0, float("nan")]), "point_fields": 3}, 422, "not finite"),
        ({"points_f32": "%%%%", "point_fields": 3}, 422, "not valid base64"),
        ({"points_f32": f32([9.0, 0.0, 0.0]), "point_fields": 5}, 422, "point_fields"),
        ({"points": [[9.0, 0.0, 0.0]], "point_fields": 3}, 422, "belongs to 'points_f32'"),
        ({"points_f32": f32([9.0, 0.0, 0.0]), "points": [[9.0, 0, 0]]}, 422, "exactly one"),
        ({"points_f32": f32([9.0, 0, 0] * 500_001), "point_fields": 3}, 413, "limit is 500000"),
    ],
)
def test_bad_points_f32_is_refused_and_changes_nothing(
    svc: Service, robot: dict[str, str], body: dict[str, Any], status: int, says: str
) -> None:
    svc.post(robot, vec("A"))
    before = svc.stats(robot)
    r = svc.client.post("/api/v1/objects", json={**body, "stream": "lidar"}, headers=robot)
    assert r.status_code == status, r.text
    assert says in r.text
    assert svc.stats(robot) == before


def test_a_point_cloud_at_the_sensor_origin_is_refused(featured: Service) -> None:
    robot = featured.robot("origin")
    before = featured.stats(robot)
    body = {"points": [[0.0, 0.0, 0.0]] * 5, "stream": "lidar"}
    r = featured.client.post("/api/v1/objects", json=body, headers=robot)
    assert r.status_code == 422, r.text
    assert "origin" in r.json()["detail"]
    assert featured.stats(robot) == before

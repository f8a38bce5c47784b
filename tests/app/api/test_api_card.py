"""What the label page's card needs: the card's parts, the RGB-D cloud, split, my answers."""

from __future__ import annotations

import io
from typing import Any

import numpy as np

from tests.app.conftest import MEANS, Service, ServiceFactory, b64, rgbd_crop, vec


def _cluster(svc: Service, robot: dict[str, str]) -> list[dict[str, Any]]:
    """Five objects near mean A (ω = 2): the fourth becomes a center with the third and
    the fifth as satellites, the fifth 50 times less similar than the third."""
    return [
        svc.post(robot, [float(v) for v in MEANS["A"] + shift])
        for shift in (0.0, 0.001, 0.002, 0.003, 0.05)
    ]


def test_the_card_flags_far_members_and_gives_the_scale_of_similarity(
    svc: Service, robot: dict[str, str], sup: dict[str, str]
) -> None:
    objs = _cluster(svc, robot)
    q = svc.queries(sup)[0]  # the largest cluster
    assert q["object_id"] == objs[3]["id"]
    card = svc.get(sup, f"/api/v1/queries/{q['id']}/card")
    m = card["members"]
    assert m["satellites"] == 2
    sims = [s["similarity"] for s in m["sample"]]
    assert sims == sorted(sims, reverse=True), "nearest first"
    assert m["typical_similarity"] == sorted(sims)[len(sims) // 2]
    assert [s["id"] for s in m["sample"]] == [objs[2]["id"], objs[4]["id"]]
    assert [s["far"] for s in m["sample"]] == [False, True]
    assert m["far"] == 1
    # Feature vectors have no size: the most informative member is the nearest one.
    assert m["best"]["id"] == m["sample"][0]["id"]
    assert m["best"]["why"] == "the nearest member"
    assert m["best"]["views"][0]["name"] == "features"
    assert card["center"]["cloud"] is None
    assert m["labels"] == []


def test_the_most_informative_lidar_member_has_the_most_points(
    make_service: ServiceFactory,
) -> None:
    svc = make_service(omega=2)
    robot = svc.robot()
    sup = svc.user("sup1")
    rng = np.random.default_rng(3)

    def box(n: int) -> dict[str, object]:
        p = rng.uniform([10.0, -0.9, -1.7], [14.0, 0.9, -0.2], size=(n, 3))
        return {"points": p.round(3).tolist(), "stream": "lidar"}

    ids = []
    for n in (300, 320, 40, 900, 310):
        r = svc.client.post("/api/v1/objects", json=box(n), headers=robot)
        assert r.status_code == 201, r.text
        ids.append(r.json()["id"])
    q = svc.queries(sup)[0]  # the largest cluster
    card = svc.get(sup, f"/api/v1/queries/{q['id']}/card")
    assert card["members"]["satellites"] >= 2, card["members"]
    center = card["center"]
    assert center["points"] in (300, 320, 40, 900, 310)
    assert center["cloud"] == f"/api/v1/objects/{center['id']}/media/points"
    best = card["members"]["best"]
    near = [s["id"] for s in card["members"]["sample"]]
    pool = near[: max(1, (len(near) + 1) // 2)]
    assert best["id"] in pool

    def points(i: int) -> int:
        got = svc.client.get(f"/api/v1/objects/{i}/media/points", headers=sup)
        return len(np.load(io.BytesIO(got.content)))

    assert best["points"] == max(points(i) for i in pool)
    assert "most points" in best["why"]
    assert {v["name"] for v in best["views"]} == {"top", "side", "front"}


def test_an_rgbd_crop_as_a_point_cloud(
    svc: Service, robot: dict[str, str], sup: dict[str, str]
) -> None:
    rgb, depth = rgbd_crop(seed=1, size=(30, 20))
    r = svc.client.post(
        "/api/v1/objects", json={"rgb": b64(rgb), "depth": b64(depth)}, headers=robot
    )
    assert r.status_code == 201, r.text
    oid = r.json()["id"]
    got = svc.client.get(f"/api/v1/objects/{oid}/cloud.npy", headers=sup)
    assert got.status_code == 200
    pts = np.load(io.BytesIO(got.content))
    assert pts.shape == (30 * 20, 6)
    assert pts.dtype == np.float32
    assert pts[:, 2].min() >= 0.6, "metres, from millimetres"
    assert pts[:, 2].max() <= 1.4
    assert pts[:, 3:].min() >= 0.0
    assert pts[:, 3:].max() <= 1.0
    feat = svc.post(robot, vec("B"), stream="vectors")
    missing = svc.client.get(f"/api/v1/objects/{feat['id']}/cloud.npy", headers=sup)
    assert missing.status_code == 404
    assert "no depth crop" in missing.json()["detail"]


def test_split_labels_several_members_in_one_action(
    svc: Service, robot: dict[str, str], sup: dict[str, str]
) -> None:
    objs = _cluster(svc, robot)
    q = svc.queries(sup)[0]
    sats = [objs[2]["id"], objs[4]["id"]]
    r = svc.client.post(
        "/api/v1/objects/labels",
        json={"labels": [{"object_id": sats[1], "label": "tram"}]},
        headers=sup,
    )
    assert r.status_code == 200, r.text
    assert r.json()["changed"] == 1
    assert [o["label"] for o in r.json()["objects"]] == ["tram"]
    # The rest of the cluster follows the answer; the split members keep their label.
    svc.answer(sup, q["id"], "car")
    for i in sats:
        got = svc.obj(sup, i)
        want = ("tram", "human") if i == sats[1] else ("car", "propagated")
        assert (got["label"], got["label_source"]) == want


def test_split_is_all_or_none_and_refuses_bad_lists(
    svc: Service, robot: dict[str, str], sup: dict[str, str]
) -> None:
    objs = _cluster(svc, robot)
    sat = next(o["id"] for o in objs if o["query_id"] is None)
    before = svc.stats(sup)
    r = svc.client.post(
        "/api/v1/objects/labels",
        json={"labels": [{"object_id": sat, "label": "x"}, {"object_id": 10**9, "label": "y"}]},
        headers=sup,
    )
    assert r.status_code == 404
    assert str(10**9) in r.json()["detail"]
    assert svc.stats(sup) == before
    assert svc.obj(sup, sat)["label_source"] == "pending"
    twice = {"labels": [{"object_id": sat, "label": "x"}, {"object_id": sat, "label": "y"}]}
    r = svc.client.post("/api/v1/objects/labels", json=twice, headers=sup)
    assert r.status_code == 422
    assert "listed twice" in r.json()["detail"]
    bad: list[dict[str, Any]] = [{"labels": []}, {"labels": [{"object_id": sat, "label": ""}]}, {}]
    for body in bad:
        assert svc.client.post("/api/v1/objects/labels", json=body, headers=sup).status_code == 422


def test_my_answers_say_what_still_holds(
    svc: Service, robot: dict[str, str], sup: dict[str, str], sup2: dict[str, str]
) -> None:
    a = svc.post_many(robot, "AA")
    b = svc.post_many(robot, "BB")
    qa = next(o["query_id"] for o in a if o["query_id"] is not None)
    qb = next(o["query_id"] for o in b if o["query_id"] is not None)
    svc.answer(sup, qa, "mug")
    svc.answer(sup, qb, "bowl")
    mine = svc.get(sup, "/api/v1/me/answers")["data"]
    assert [(x["query_id"], x["label"], x["state"]) for x in mine] == [
        (qb, "bowl", "holds"),
        (qa, "mug", "holds"),
    ]
    assert svc.get(sup2, "/api/v1/me/answers")["data"] == []
    # Undone by anyone, or changed: the list says so.
    center_b = mine[0]["object_id"]
    assert svc.client.delete(f"/api/v1/objects/{center_b}/label", headers=sup2).status_code == 200
    center_a = mine[1]["object_id"]
    r = svc.client.post(f"/api/v1/objects/{center_a}/label", json={"label": "cup"}, headers=sup2)
    assert r.status_code == 200
    states = {x["query_id"]: x["state"] for x in svc.get(sup, "/api/v1/me/answers")["data"]}
    assert states == {qb: "undone", qa: "changed"}
    assert svc.get(sup, "/api/v1/me/answers", limit=1)["count"] == 1
    assert svc.client.get("/api/v1/me/answers", params={"limit": 0}, headers=sup).status_code == 422

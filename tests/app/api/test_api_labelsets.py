"""A stream's label set over HTTP: normalised answers, a growing or closed set, rename and
merge (every object follows, pushed, kept across a restart), archived streams."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import pytest
from alembic import command
from alembic.config import Config
from sqlalchemy import text

from app.db.engine import MIGRATIONS, make_engine
from oscl_core.exceptions import InvalidInputError
from tests.app.conftest import PASSWORD, Service, ServiceFactory, vec

STREAMS = "/api/v1/streams"


def _answer_centers(svc: Service, sup: dict[str, str], stream: str, labels: dict[str, str]) -> None:
    """Answer every pending query of ``stream``: the label of its center's ground truth."""
    for q in svc.queries(sup, stream=stream):
        truth = svc.obj(sup, q["object_id"])["ground_truth"]
        svc.answer(sup, q["id"], labels[truth])


def _post(svc: Service, robot: dict[str, str], stream: str, names: str) -> list[dict[str, Any]]:
    return [svc.post(robot, vec(n), stream=stream, ground_truth=n) for n in names]


def _labels(svc: Service, who: dict[str, str], stream: str) -> dict[str, tuple[str, str]]:
    objs = svc.get(who, "/api/v1/objects", stream=stream, limit=1000)["data"]
    return {o["ground_truth"] + str(o["id"]): (o["label"], o["label_source"]) for o in objs}


def _events(svc: Service, type_: str) -> list[dict[str, Any]]:
    return [e for e in svc.state.reads.events.events_after(0, 10_000) if e["type"] == type_]


def test_answers_are_stored_under_the_sets_names_and_an_open_set_grows(
    make_service: ServiceFactory,
) -> None:
    svc = make_service()
    admin, robot, sup = svc.user("root", "admin"), svc.robot(), svc.user("sup")
    body = {
        "name": "kitti",
        "label_set": {
            "labels": [
                {"name": "Car", "aliases": ["auto"], "key": 4, "colour": "#FF0000"},
                {"name": "Tram", "key": 1},
            ]
        },
    }
    r = svc.client.post(STREAMS, json=body, headers=admin)
    assert r.status_code == 201, r.text
    assert r.json()["label_set"]["labels"][0] == {
        "name": "Car",
        "aliases": ["auto"],
        "key": 4,
        "colour": "#ff0000",
        "objects": 0,
        "human": 0,
    }
    _post(svc, robot, "kitti", "AABBCC")
    _answer_centers(svc, sup, "kitti", {"A": "CAR", "B": " auto", "C": "cyclist"})

    labels = {lab for lab, _ in _labels(svc, sup, "kitti").values()}
    assert labels == {"Car", "cyclist"}  # "CAR" and "auto" are Car; cyclist is new
    s = svc.get(sup, f"{STREAMS}/kitti")
    got = [(d["name"], d["key"], d["objects"], d["human"]) for d in s["label_set"]["labels"]]
    assert got == [("Car", 4, 4, 2), ("Tram", 1, 0, 0), ("cyclist", 2, 2, 1)]
    assert s["human"] == 3
    # The label page's shortcuts: the set's labels with their keys, most used first.
    short = svc.get(sup, "/api/v1/labels", stream="kitti")["data"]
    assert [(x["label"], x["key"], x["count"]) for x in short] == [
        ("Car", 4, 2),
        ("cyclist", 2, 1),
        ("Tram", 1, 0),
    ]
    # A relabel is normalised as well.
    oid = svc.queries(sup, stream="kitti", status="answered")[0]["object_id"]
    r = svc.client.post(f"/api/v1/objects/{oid}/label", json={"label": "TRAM"}, headers=sup)
    assert r.status_code == 200, r.text
    assert svc.obj(sup, oid)["label"] == "Tram"


def test_a_closed_set_refuses_an_unknown_label_and_changes_nothing(
    make_service: ServiceFactory,
) -> None:
    svc = make_service()
    admin, robot, sup = svc.user("root", "admin"), svc.robot(), svc.user("sup")
    body = {"name": "s", "label_set": {"closed": True, "labels": [{"name": "mug"}]}}
    assert svc.client.post(STREAMS, json=body, headers=admin).status_code == 201
    _post(svc, robot, "s", "AA")
    [q] = svc.queries(sup, stream="s")
    r = svc.client.post(f"/api/v1/queries/{q['id']}/answer", json={"label": "bowl"}, headers=sup)
    assert r.status_code == 422
    assert "'bowl' is not in this stream's label set, which is closed" in r.text
    assert "'mug'" in r.text
    assert svc.queries(sup, stream="s")[0]["status"] == "pending"
    svc.answer(sup, q["id"], "MUG")
    assert svc.obj(sup, q["object_id"])["label"] == "mug"


def test_an_import_into_a_closed_set_refuses_the_unknown_labels_by_row(
    make_service: ServiceFactory,
) -> None:
    svc = make_service()
    admin, robot, sup = svc.user("root", "admin"), svc.robot(), svc.user("sup")
    body = {"name": "s", "label_set": {"closed": True, "labels": [{"name": "mug"}]}}
    assert svc.client.post(STREAMS, json=body, headers=admin).status_code == 201
    a, b = _post(svc, robot, "s", "AB")
    rows = f"object_id,label,kind\n{a['id']},MUG,human\n{b['id']},bowl,suggestion\n"
    r = svc.client.post(f"{STREAMS}/s/labels:import", content=rows.encode(), headers=sup)
    assert r.status_code == 422, r.text
    assert r.json()["errors"] == [
        {
            "row": 3,
            "problem": "'bowl' is not in this stream's label set, which is closed "
            "(its labels: 'mug')",
        }
    ]
    assert svc.obj(sup, a["id"])["label_source"] == "pending"  # nothing applied
    r = svc.client.post(
        f"{STREAMS}/s/labels:import",
        content=rows.encode(),
        headers=sup,
        params={"partial": "true"},
    )
    assert r.status_code == 200, r.text
    assert (r.json()["human"], r.json()["refused"]) == (1, 1)
    assert svc.obj(sup, a["id"])["label"] == "mug"
    # Past the route's check (the set closed meanwhile), the writer refuses the whole
    # import before changing anything: 422, not an internal error.
    items = [(a["id"], "mug", "human"), (b["id"], "bowl", "human")]
    before = svc.obj(sup, b["id"])
    with pytest.raises(InvalidInputError, match="'bowl' is not in"):
        svc.state.writer.import_labels(items, None).result()
    after = svc.obj(sup, b["id"])
    assert (after["label"], after["label_source"]) == (before["label"], before["label_source"])


def test_set_edits_refuse_by_name_and_are_for_admins(make_service: ServiceFactory) -> None:
    svc = make_service()
    admin, robot, sup = svc.user("root", "admin"), svc.robot(), svc.user("sup")
    _post(svc, robot, "s", "AABB")
    _answer_centers(svc, sup, "s", {"A": "cup", "B": "plate"})
    path = f"{STREAMS}/s/labels"
    for body, status, words in [
        ({"labels": [{"name": "cup"}, {"name": "CUP"}]}, 422, "names both"),
        ({"labels": [{"name": "a", "key": 2}, {"name": "b", "key": 2}]}, 422, "key 2"),
        ({"labels": [{"name": "a", "key": 10}]}, 422, "less than or equal to 9"),
        ({"labels": [{"name": "a", "colour": "blue"}]}, 422, "pattern"),
        ({"labels": [{"name": "cup"}]}, 409, "'plate' is the human label of 1 object"),
        ({"labels": [{"name": "cup"}, {"name": "plate"}], "mode": 1}, 422, "mode"),
    ]:
        r = svc.client.put(path, json=body, headers=admin)
        assert (r.status_code, words in r.text) == (status, True), (body, r.text)
    assert svc.client.put(path, json={"labels": []}, headers=sup).status_code == 403
    r = svc.client.post(
        f"{STREAMS}/s/labels:merge", json={"label": "cup", "to": "x"}, headers=admin
    )
    assert r.status_code == 404
    r = svc.client.post(
        f"{STREAMS}/s/labels:rename", json={"label": "cup", "to": "Plate"}, headers=admin
    )
    assert (r.status_code, "merge" in r.text) == (409, True)
    r = svc.client.post(
        f"{STREAMS}/nope/labels:rename", json={"label": "a", "to": "b"}, headers=admin
    )
    assert r.status_code == 404
    assert {lab for lab, _ in _labels(svc, sup, "s").values()} == {"cup", "plate"}


@pytest.mark.parametrize("learner", ["exemplar", "active"])
def test_a_merge_relabels_every_object_is_pushed_and_survives_a_restart(
    make_service: ServiceFactory, learner: str
) -> None:
    svc = make_service(learner=learner, budget=0.5)
    admin, robot, sup = svc.user("root", "admin"), svc.robot(), svc.user("sup")
    _post(svc, robot, "k", "AAAABBBBCCCC")
    _answer_centers(svc, sup, "k", {"A": "C1", "B": "tram", "C": "C1"})
    before = _labels(svc, sup, "k")
    c_objects = [
        o for o in svc.get(sup, "/api/v1/objects", stream="k")["data"] if o["ground_truth"] == "C"
    ]
    r = svc.client.post(
        STREAMS + "/k/labels:rename", json={"label": "C1", "to": "Car"}, headers=admin
    )
    assert r.status_code == 200, r.text
    renamed = _labels(svc, sup, "k")
    assert renamed == {k: ("Car" if lab == "C1" else lab, src) for k, (lab, src) in before.items()}
    assert r.json()["changed"] == sum(lab == "C1" for lab, _ in before.values())
    assert r.json()["label_set"]["labels"][0]["aliases"] == ["C1"]

    r = svc.client.post(
        STREAMS + "/k/labels:merge", json={"label": "tram", "to": "car"}, headers=admin
    )
    assert r.status_code == 200, r.text
    merged = _labels(svc, sup, "k")
    assert {lab for lab, _ in merged.values()} == {"Car"}
    assert sorted(src for _, src in merged.values()) == sorted(src for _, src in before.values())
    [d] = r.json()["label_set"]["labels"]
    assert (d["name"], d["aliases"], d["key"], d["objects"]) == ("Car", ["C1", "tram"], 1, 12)
    # An answer in an old spelling lands on the merged label.
    assert c_objects
    r = svc.client.post(
        f"/api/v1/objects/{c_objects[-1]['id']}/label", json={"label": "TRAM"}, headers=sup
    )
    assert r.status_code == 200, r.text
    assert svc.obj(sup, c_objects[-1]["id"])["label"] == "Car"

    pushed = [e for e in _events(svc, "labels.changed") if e["data"]["cause"] == "merge"]
    assert len(pushed) == 1
    assert pushed[0]["stream"] == "k"
    assert pushed[0]["data"]["renamed"] == {"tram": "Car"}
    assert {c["label"] for c in pushed[0]["data"]["changes"]} == {"Car"}
    tram_ids = {int(k[1:]) for k, (lab, _) in before.items() if lab == "tram"}
    assert {c["object_id"] for c in pushed[0]["data"]["changes"]} >= tram_ids
    answered = svc.queries(sup, stream="k", status="answered")
    assert {q["answer"] for q in answered} == {"Car"}

    # A restart reloads the learner from the store: the same labels, the same set.
    final = _labels(svc, sup, "k")
    svc.client.__exit__(None, None, None)
    again = Service(type(svc.client)(svc.client.app), svc.settings)
    with again.client:
        sup = again.login("sup")
        assert _labels(again, sup, "k") == final
        assert again.get(sup, f"{STREAMS}/k")["label_set"]["labels"][0]["aliases"] == ["C1", "tram"]
        assert set(again.state.writer.snapshot("k")["human"].values()) == {"Car"}


def test_adding_an_alias_relabels_the_objects_that_carry_it(make_service: ServiceFactory) -> None:
    svc = make_service()
    admin, robot, sup = svc.user("root", "admin"), svc.robot(), svc.user("sup")
    _post(svc, robot, "s", "AABB")
    _answer_centers(svc, sup, "s", {"A": "mug", "B": "cup"})
    body = {"labels": [{"name": "Mug", "aliases": ["cup"], "key": 2}]}
    r = svc.client.put(f"{STREAMS}/s/labels", json=body, headers=admin)
    assert r.status_code == 200, r.text
    assert {lab for lab, _ in _labels(svc, sup, "s").values()} == {"Mug"}
    assert r.json()["labels"][0]["objects"] == 4
    [e] = [e for e in _events(svc, "labels.changed") if e["data"]["cause"] == "label_set"]
    assert e["data"]["renamed"] == {"mug": "Mug", "cup": "Mug"}


def test_an_archived_stream_refuses_objects_and_is_hidden_until_unarchived(
    make_service: ServiceFactory,
) -> None:
    svc = make_service()
    admin, robot, sup = svc.user("root", "admin"), svc.robot(), svc.user("sup")
    _post(svc, robot, "old", "AA")
    _post(svc, robot, "new", "BB")
    r = svc.client.patch(f"{STREAMS}/old", json={"archived": True}, headers=admin)
    assert (r.status_code, r.json()["archived"]) == (200, True)
    assert r.json()["archived_at"] is not None
    r = svc.client.post(
        "/api/v1/objects", json={"features": vec("A"), "stream": "old"}, headers=robot
    )
    assert r.status_code == 409
    assert "stream 'old' is archived and takes no new objects" in r.json()["detail"]
    batch = {
        "objects": [
            {"features": vec("B"), "stream": "new"},
            {"features": vec("A"), "stream": "old"},
        ]
    }
    r = svc.client.post("/api/v1/objects/batch", json=batch, headers=robot)
    assert r.status_code == 409  # all or nothing
    assert svc.get(sup, f"{STREAMS}/new")["objects"] == 2
    assert [s["name"] for s in svc.get(sup, STREAMS)["data"]] == ["new"]
    listed = svc.get(sup, STREAMS, include_archived="true")["data"]
    assert [(s["name"], s["archived"]) for s in listed] == [("new", False), ("old", True)]
    assert svc.state.repo.stream_names() == ["new"]
    # The queue of all streams leaves the archived one out; asked by name it is served.
    q = svc.client.post("/api/v1/queries/next", headers=sup).json()
    assert q["stream"] == "new"
    q = svc.client.post("/api/v1/queries/next", headers=sup, params={"stream": "old"}).json()
    assert q["stream"] == "old"
    assert (
        svc.client.patch(f"{STREAMS}/old", json={"archived": True}, headers=sup).status_code == 403
    )
    assert svc.client.patch(f"{STREAMS}/old", json={}, headers=admin).status_code == 422
    # Archived across a restart, then un-archived.
    svc.client.__exit__(None, None, None)
    again = Service(type(svc.client)(svc.client.app), svc.settings)
    with again.client:
        admin, robot = again.login("root"), again.robot("r2")
        body = {"features": vec("A"), "stream": "old"}
        assert again.client.post("/api/v1/objects", json=body, headers=robot).status_code == 409
        r = again.client.patch(f"{STREAMS}/old", json={"archived": False}, headers=admin)
        assert (r.status_code, r.json()["archived"]) == (200, False)
        assert again.client.post("/api/v1/objects", json=body, headers=robot).status_code == 201


def test_the_migration_grows_a_set_from_the_labels_in_use(tmp_path: Path) -> None:
    engine = make_engine(f"sqlite:///{tmp_path / 'old.db'}", sqlite_synchronous="NORMAL")
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    with engine.begin() as conn:
        cfg.attributes["connection"] = conn
        command.upgrade(cfg, "0003")
        conn.execute(
            text(
                "INSERT INTO streams (id, name, params, dim, created_at) "
                "VALUES (1, 's', '{}', 4, '2026-01-01')"
            )
        )
        rows = [("C1", "human")] * 3 + [
            ("c1", "human"),
            ("tram", "human"),
            ("tram", "propagated"),
        ] * 2
        for i, (label, source) in enumerate(rows, 1):
            conn.execute(
                text(
                    "INSERT INTO objects (id, stream_id, vertex, kind, role, center_id, queried, "
                    "label, label_source, created_at) VALUES "
                    "(:i, 1, :i, 'features', 1, :i, 0, :label, :source, '2026-01-01')"
                ),
                {"i": i, "label": label, "source": source},
            )
    with engine.begin() as conn:
        cfg.attributes["connection"] = conn
        command.upgrade(cfg, "head")
        doc = json.loads(conn.execute(text("SELECT label_set FROM streams")).scalar_one())
    engine.dispose()
    assert doc["closed"] is False
    assert [(d["name"], d["aliases"], d["key"]) for d in doc["labels"]] == [
        ("C1", ["c1"], 1),
        ("tram", [], 2),
    ]


def test_the_streams_page_is_for_admins_and_opens_the_chosen_stream(
    make_service: ServiceFactory,
) -> None:
    svc = make_service()
    svc.add_user("root", "admin")
    svc.add_user("sup")
    robot = svc.robot()
    _post(svc, robot, "s", "AA")

    def page(user: str, **params: str) -> Any:
        svc.client.cookies.clear()
        r = svc.client.post("/api/v1/auth/session", data={"username": user, "password": PASSWORD})
        assert r.status_code in (200, 204), r.text
        return svc.client.get("/streams", params=params)

    r = page("sup")
    assert r.status_code == 403
    assert "This page is for admin" in r.text
    r = page("root", stream="s")
    assert r.status_code == 200
    assert '{"selected": "s"}' in r.text
    assert "data-stream=" not in r.text  # the page listens to every stream
    assert 'href="/streams" aria-current="page"' in r.text
    assert '{"selected": null}' in page("root", stream="nope").text
    svc.client.cookies.clear()
    r = svc.client.get("/streams", follow_redirects=False)
    assert (r.status_code, r.headers["location"]) == (303, "/login?next=/streams")


def test_spellings_from_before_the_label_set_are_relabelled_on_start(
    make_service: ServiceFactory,
) -> None:
    svc = make_service()
    robot, sup = svc.robot(), svc.user("sup")
    _post(svc, robot, "s", "AABB")
    _answer_centers(svc, sup, "s", {"A": "C1", "B": "tram"})
    # As migration 0004 leaves a store whose answers spelt one label two ways: the set
    # names "tram" (and "c1") aliases of C1 while objects still carry "tram".
    b = [
        o["id"]
        for o in svc.get(sup, "/api/v1/objects", stream="s")["data"]
        if o["ground_truth"] == "B"
    ]
    engine = svc.state.repo.engine
    svc.client.__exit__(None, None, None)
    doc = {"closed": False, "labels": [{"name": "C1", "aliases": ["c1", "tram"], "key": 1}]}
    with engine.begin() as conn:
        conn.execute(text("UPDATE streams SET label_set = :d"), {"d": json.dumps(doc)})
    again = Service(type(svc.client)(svc.client.app), svc.settings)
    with again.client:
        sup = again.login("sup")
        deadline = time.monotonic() + 30
        while {lab for lab, _ in _labels(again, sup, "s").values()} != {"C1"}:
            assert time.monotonic() < deadline, _labels(again, sup, "s")
            time.sleep(0.05)
        assert {again.obj(sup, i)["label"] for i in b} == {"C1"}
        [e] = [e for e in _events(again, "labels.changed") if e["data"]["cause"] == "label_set"]
        assert e["data"]["renamed"] == {"tram": "C1"}

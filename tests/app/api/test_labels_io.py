"""``/api/v1/streams/{s}/export`` and ``/labels:import``: the files, the checks, the writer."""

from __future__ import annotations

import csv
import io
import json
import math
from typing import Any

import numpy as np
import pytest

from app.api.label_files import fit_box, kitti_line, parse_import
from app.services.writer import NewObject
from tests.app.conftest import Service, vec

IMPORT = "/api/v1/streams/default/labels:import"
EXPORT = "/api/v1/streams/default/export"


def _csv(svc: Service, headers: dict[str, str], path: str = EXPORT) -> list[dict[str, str]]:
    r = svc.client.get(path, headers=headers, params={"format": "csv"})
    assert r.status_code == 200, r.text
    assert r.headers["content-type"].startswith("text/csv")
    return list(csv.DictReader(io.StringIO(r.text)))


def _import(
    svc: Service, headers: dict[str, str], body: str, status: int = 200, **params: Any
) -> dict[str, Any]:
    # No Content-Type: the route tells JSON Lines from CSV by the first byte.
    r = svc.client.post(IMPORT, content=body.encode(), headers=headers, params=params)
    assert r.status_code == status, r.text
    out: dict[str, Any] = r.json()
    return out


def _two_queries(svc: Service, robot: dict[str, str], sup: dict[str, str]) -> list[dict[str, Any]]:
    """Two clusters' pending queries (the paper's method moves centers early on)."""
    svc.post_many(robot, "AAABBB")
    pending = svc.queries(sup, status="pending")
    assert len(pending) >= 2, pending
    return pending[:2]


# ------------------------------------------------------------------- export
def test_export_has_every_object_with_label_source_and_who(
    svc: Service, robot: dict[str, str], sup: dict[str, str]
) -> None:
    a = svc.post(robot, vec("A"), source_ref="cam/0", ground_truth="a")
    svc.answer(sup, a["query_id"], "mug")
    a2 = svc.post(robot, vec("A"), source_ref="cam/1")
    b = svc.post(robot, vec("E"))
    rows = _csv(svc, robot)
    assert [int(r["id"]) for r in rows] == [a["id"], a2["id"], b["id"]]
    first, second, third = rows
    for r in rows:  # as the API shows each object
        o = svc.obj(robot, int(r["id"]))
        assert (r["label"] or None, r["source"], r["cluster"]) == (
            o["label"],
            o["label_source"],
            str(o["cluster"]),
        )
    assert (first["label"], first["source"], first["role"]) == ("mug", "human", "center")
    assert first["labelled_by"] == "sup1"
    assert first["labelled_at"].endswith("+00:00")
    assert first["source_ref"] == "cam/0"
    assert first["ground_truth"] == "a"
    assert (second["label"], second["source"], second["role"]) == ("mug", "propagated", "satellite")
    assert second["cluster"] == str(a["id"])
    assert second["cluster_ref"] == "cam/0"
    assert float(second["similarity"]) > 0
    assert second["labelled_by"] == ""  # not a human label: nobody said it of this one
    assert third["source_ref"] == third["labelled_by"] == ""


def test_jsonl_export_pages_through_more_than_one_page(
    svc: Service, robot: dict[str, str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from app.api.routes import labels_io

    monkeypatch.setattr(labels_io, "PAGE", 2)
    posted = svc.post_many(robot, "ABCDE")
    r = svc.client.get(EXPORT, headers=robot, params={"format": "jsonl"})
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("application/x-ndjson")
    rows = [json.loads(line) for line in r.text.splitlines()]
    assert [o["id"] for o in rows] == [p["id"] for p in posted]
    assert {o["source"] for o in rows} == {"pending"}
    assert rows[0]["similarity"] is None
    assert rows[0]["label"] is None


def test_export_of_an_unknown_stream_or_format_is_refused(
    svc: Service, robot: dict[str, str]
) -> None:
    svc.post(robot, vec("A"))
    assert svc.client.get("/api/v1/streams/nope/export", headers=robot).status_code == 404
    r = svc.client.get(EXPORT, headers=robot, params={"format": "xml"})
    assert r.status_code == 422
    assert svc.client.get(EXPORT).status_code == 401


def test_kitti_export_fits_a_box_to_the_stored_points(
    svc: Service, robot: dict[str, str], sup: dict[str, str]
) -> None:
    # A 4 × 2 × 1.5 m box, 10 m ahead, its length along Velodyne x (forward).
    rng = np.random.default_rng(0)
    pts = np.column_stack(
        [
            rng.uniform(8, 12, 400),
            rng.uniform(-1, 1, 400),
            rng.uniform(-1.7, -0.2, 400),
            np.zeros(400),
        ]
    ).astype("<f4")
    pts[:4, :3] = [[8, -1, -1.7], [12, 1, -0.2], [8, 1, -1.7], [12, -1, -0.2]]
    # Stored as a LiDAR post stores it (the points as .npy beside a vector), without
    # the seconds a feature worker takes to start.
    buf = io.BytesIO()
    np.save(buf, pts, allow_pickle=False)
    media = [("points", "application/x-npy", buf.getvalue())]
    item = NewObject("default", np.zeros(4), "points", "17/3", media=media)
    [obj] = svc.state.writer.insert([item]).result(30)
    svc.client.post(f"/api/v1/objects/{obj['id']}/label", json={"label": "Car"}, headers=sup)
    svc.post(robot, vec("A"), stream="default")  # a features object: not in the KITTI file
    r = svc.client.get(EXPORT, headers=robot, params={"format": "kitti"})
    assert r.status_code == 200, r.text
    [line] = r.text.splitlines()
    f = line.split()
    assert f[:3] == ["17", "3", "Car"]
    h, w, length, x, y, z, ry = map(float, f[10:17])
    assert (h, w, length) == pytest.approx((1.5, 2.0, 4.0), abs=0.05)
    # Camera axes: x right (−y), y down (−z, the bottom), z forward (x).
    assert (x, y, z) == pytest.approx((0.0, 1.7, 10.0), abs=0.05)
    assert abs(abs(ry) - math.pi / 2) < 0.02  # heading along the camera's z
    assert float(f[17]) == 1.0  # a human label


def test_fit_box_follows_a_yawed_length_and_kitti_line_names_an_unknown_frame() -> None:
    u = np.repeat(np.linspace(-2, 2, 25), 2)
    v = np.tile([-0.5, 0.5], 25)
    yaw = 0.6
    x, y = u * math.cos(yaw) - v * math.sin(yaw), u * math.sin(yaw) + v * math.cos(yaw)
    box = fit_box(np.column_stack([x + 5, y, np.linspace(0, 1, 50)]))
    assert box.yaw == pytest.approx(yaw, abs=1e-6)
    assert (box.l, box.w, box.h) == pytest.approx((4.0, 1.0, 1.0), abs=1e-6)
    assert (box.cx, box.cy) == pytest.approx((5.0, 0.0), abs=1e-6)
    row = {"source_ref": "a-crop.bin", "label": "Tram car", "confidence": 0.25}
    f = kitti_line(row, np.column_stack([x, y, np.zeros(50)])).split()
    assert f[:3] == ["-1", "-1", "Tram_car"]
    assert f[-1] == "0.2500"


# ------------------------------------------------------------------- import
def test_import_applies_human_labels_as_relabels_that_propagate(
    svc: Service, robot: dict[str, str], sup: dict[str, str]
) -> None:
    a, a2, b = (svc.post(robot, vec(n), source_ref=f"r{i}") for i, n in enumerate("AAB"))
    out = _import(svc, sup, f"object_id,source_ref,label,kind\n{a['id']},,mug,human\n,r2,box,\n")
    changed = out.pop("changed")
    assert changed >= 3  # a, its satellite a2, b (twice if it was in a's cluster)
    assert out == {
        "human": 2,
        "suggestions": 0,
        "unchanged": 0,
        "skipped": 0,
        "refused": 0,
        "errors": [],
    }
    assert (svc.obj(robot, a2["id"])["label"], svc.obj(robot, a2["id"])["label_source"]) == (
        "mug",
        "propagated",
    )
    assert svc.obj(robot, b["id"])["label"] == "box"
    # The center's question was answered by the import, in the supervisor's name.
    q = svc.get(sup, f"/api/v1/queries/{a['query_id']}")
    assert (q["status"], q["answer"], q["answered_by"]) == ("answered", "mug", "sup1")
    # The same file again changes nothing.
    again = _import(svc, sup, f"object_id,label,kind\n{a['id']},mug,human\n")
    assert (again["human"], again["unchanged"], again["changed"]) == (0, 1, 0)


def test_an_export_imports_as_it_is_skipping_derived_labels(
    svc: Service, robot: dict[str, str], sup: dict[str, str]
) -> None:
    a, _, _ = svc.post_many(robot, "AAB")
    svc.answer(sup, a["query_id"], "mug")
    exported = svc.client.get(EXPORT, headers=sup).text
    out = _import(svc, sup, exported)
    # One human row (unchanged), one propagated and one pending row skipped.
    assert (out["unchanged"], out["skipped"], out["human"]) == (1, 2, 0)


def test_suggestions_become_the_guess_of_the_query(
    svc: Service, robot: dict[str, str], sup: dict[str, str]
) -> None:
    qa, qb = _two_queries(svc, robot, sup)
    a = {"id": qa["object_id"], "query_id": qa["id"]}
    b = {"id": qb["object_id"], "query_id": qb["id"]}
    body = "\n".join(
        json.dumps(r)
        for r in (
            {"object_id": a["id"], "label": "mug", "kind": "suggestion"},
            {"object_id": b["id"], "label": "bowl", "kind": "suggestion"},
        )
    )
    r = svc.client.post(IMPORT, content=body.encode(), headers=sup)  # sniffed: JSON Lines
    assert r.status_code == 200, r.text
    assert r.json()["suggestions"] == 2
    q = svc.get(sup, f"/api/v1/queries/{a['query_id']}")
    assert q["suggested"] == {"label": "mug", "similarity": None, "from_object": a["id"]}
    # An answer elsewhere does not override a pre-annotation of the object itself.
    svc.answer(sup, b["query_id"], "bowl")
    q = svc.get(sup, f"/api/v1/queries/{a['query_id']}")
    assert q["suggested"]["label"] == "mug"
    assert svc.obj(robot, a["id"])["label_source"] == "pending"  # a guess is not a label
    exported = {int(r["id"]): r for r in _csv(svc, sup)}
    assert exported[a["id"]]["suggestion"] == "mug"
    # A guess for an object a person labelled already is not stored.
    out = _import(svc, sup, f"object_id,label,kind\n{b['id']},cup,suggestion\n")
    assert (out["suggestions"], out["unchanged"]) == (0, 1)
    assert {int(r["id"]): r for r in _csv(svc, sup)}[b["id"]]["suggestion"] == "bowl"


def test_a_suggestion_survives_a_restart(make_service: Any) -> None:
    s = make_service()
    robot, sup = s.robot(), s.user("sup1")
    a = s.post(robot, vec("A"))
    _import(s, sup, f"object_id,label,kind\n{a['id']},mug,suggestion\n")
    s.state.writer.stop()
    s.state.writer.load()
    s.state.writer.start()
    snap = s.state.writer._streams["default"]
    assert snap.given == {0: "mug"}
    assert snap.queries[a["query_id"]].suggestion is not None
    assert snap.queries[a["query_id"]].suggestion.label == "mug"


@pytest.mark.parametrize(
    ("body", "row", "needle"),
    [
        ("object_id,label,kind\n{a},mug,human\n999,mug,human\n", 3, "no object 999"),
        ("object_id,label,kind\n{a},mug,human\n{a},cup,human\n", 3, "also in row 2"),
        ("object_id,label,kind\n{a},,human\n", 2, "needs a label"),
        ("object_id,label,kind\n{a},mug,maybe\n", 2, "kind 'maybe'"),
        ("object_id,label,kind\nx1,mug,human\n", 2, "not an id"),
        ("source_ref,label\nnope,mug\n", 2, "no object with source_ref 'nope'"),
        ("source_ref,label\ntwin,mug\n", 2, "names 2 objects"),
        ("object_id,source_ref,label\n{a},twin,mug\n", 2, "has source_ref None"),
        ("object_id,label\n{a},mu\x01g\n", 2, "control characters"),
        ("object_id,label\n{a},mug,extra\n", 2, "more cells"),
        ('{{"source_ref": "r\\u0000", "label": "mug"}}\n', 1, "no control characters"),
        ('{{"object_id": {a}, "label": "mug"}}\n' + "[" * 100_000 + "\n", 2, "nested too deep"),
        ('{{"object_id": {a}, "label": ["mug"]}}\n', 1, "'label' must be text"),
    ],
)
def test_a_bad_row_is_a_422_naming_it_and_nothing_is_applied(
    svc: Service, robot: dict[str, str], sup: dict[str, str], body: str, row: int, needle: str
) -> None:
    a = svc.post(robot, vec("A"))
    svc.post(robot, vec("B"), source_ref="twin")
    svc.post(robot, vec("C"), source_ref="twin")
    out = _import(svc, sup, body.format(a=a["id"]), status=422)
    assert out["errors"][0]["row"] == row, out
    assert needle in out["errors"][0]["problem"], out
    assert needle in out["detail"]
    assert svc.obj(robot, a["id"])["label_source"] == "pending"


def test_partial_applies_the_good_rows_and_lists_the_bad(
    svc: Service, robot: dict[str, str], sup: dict[str, str]
) -> None:
    a = svc.post(robot, vec("A"))
    out = _import(svc, sup, f"object_id,label\n{a['id']},mug\n999,cup\n", partial="true")
    assert (out["human"], out["refused"]) == (1, 1)
    assert out["errors"] == [{"row": 3, "problem": "no object 999 in 'default'"}]
    assert svc.obj(robot, a["id"])["label"] == "mug"


@pytest.mark.parametrize(
    ("body", "needle"),
    [
        (b"", "empty"),
        (b"foo,bar\n1,2\n", "needs a 'label' column"),
        (b"\xff\xfe", "not UTF-8"),
        (b"label,object_id\n", "holds no rows"),
        (b"object_id,label\n1,m\x00ug\n", "control characters"),
        (b"object_id,label\n1," + b"x" * 200_000 + b"\n", "not CSV at line"),
    ],
)
def test_a_file_that_is_no_import_is_a_422(
    svc: Service, robot: dict[str, str], sup: dict[str, str], body: bytes, needle: str
) -> None:
    svc.post(robot, vec("A"))
    r = svc.client.post(IMPORT, content=body, headers={**sup, "Content-Type": "text/csv"})
    assert r.status_code == 422, r.text
    assert needle in r.text


def test_import_needs_a_supervisor_a_known_stream_and_a_bounded_body(
    svc: Service, robot: dict[str, str], sup: dict[str, str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from app.api.routes import labels_io

    a = svc.post(robot, vec("A"))
    body = f"object_id,label\n{a['id']},mug\n".encode()
    assert svc.client.post(IMPORT, content=body).status_code == 401
    assert svc.client.post(IMPORT, content=body, headers=robot).status_code == 403
    r = svc.client.post("/api/v1/streams/nope/labels:import", content=body, headers=sup)
    assert r.status_code == 404
    monkeypatch.setattr(labels_io, "IMPORT_MAX_BYTES", 1024)
    r = svc.client.post(IMPORT, content=b"object_id,label\n" + b"1,x\n" * 400, headers=sup)
    assert r.status_code == 413
    assert "at most 1024 bytes" in r.text


def test_an_import_that_meets_another_supervisors_lease_applies_nothing(
    svc: Service, robot: dict[str, str], sup: dict[str, str], sup2: dict[str, str]
) -> None:
    qa, qb = _two_queries(svc, robot, sup)
    r = svc.client.post(f"/api/v1/queries/{qb['id']}/lease", headers=sup2)
    assert r.status_code == 200, r.text
    r = svc.client.post(
        IMPORT,
        content=f"object_id,label\n{qa['object_id']},mug\n{qb['object_id']},bowl\n".encode(),
        headers=sup,
    )
    assert r.status_code == 409, r.text
    assert "leased by another supervisor" in r.json()["detail"]
    assert svc.obj(robot, qa["object_id"])["label_source"] == "pending"
    assert svc.get(sup, f"/api/v1/queries/{qa['id']}")["status"] == "pending"


def test_an_import_goes_in_chunks_and_a_lease_met_later_stops_it_there(
    make_service: Any,
) -> None:
    # One row per writer command: the first chunk applies; the second meets a lease
    # another supervisor took, and the 409 says how far the import got.
    s = make_service(import_chunk_rows=1)
    robot, sup, sup2 = s.robot(), s.user("sup1"), s.user("sup2")
    qa, qb = _two_queries(s, robot, sup)
    r = s.client.post(f"/api/v1/queries/{qb['id']}/lease", headers=sup2)
    assert r.status_code == 200, r.text
    body = f"object_id,label\n{qa['object_id']},mug\n{qb['object_id']},bowl\n"
    r = s.client.post(IMPORT, content=body.encode(), headers=sup)
    assert r.status_code == 409, r.text
    out = r.json()
    assert "leased by another supervisor" in out["detail"]
    assert "the first 1 of 2 rows were applied" in out["detail"]
    assert (out["applied"], out["human"]) == (1, 1)
    assert s.obj(robot, qa["object_id"])["label"] == "mug"
    assert s.obj(robot, qb["object_id"])["label_source"] == "pending"
    # The lease given back, the same file applies the rest; the first row is unchanged.
    r = s.client.delete(f"/api/v1/queries/{qb['id']}/lease", headers=sup2)
    assert r.status_code == 200, r.text
    again = _import(s, sup, body)
    assert (again["human"], again["unchanged"]) == (1, 1)
    assert s.obj(robot, qb["object_id"])["label"] == "bowl"


def test_a_writer_command_of_an_import_applies_rows_for_its_slice_and_the_route_the_rest(
    make_service: Any,
) -> None:
    # A slice of 0 s: each command applies one row (at least one, so the import goes on)
    # and says so; the route sends the rest until every row is applied.
    s = make_service(import_slice_s=0.0)
    robot, sup = s.robot(), s.user("sup1")
    objs = [s.post(robot, vec(n)) for n in "ABE"]
    items = [(o["id"], lab, "human") for o, lab in zip(objs, ("mug", "box", "cup"), strict=True)]
    got = s.state.writer.import_labels(items, None).result()
    assert (got["applied"], got["human"]) == (1, 1)
    assert s.obj(robot, objs[0]["id"])["label"] == "mug"
    assert s.obj(robot, objs[1]["id"])["label_source"] != "human"
    body = "object_id,label\n" + "".join(f"{i},{lab}\n" for i, lab, _ in items)
    out = _import(s, sup, body)
    assert (out["human"], out["unchanged"]) == (2, 1)
    assert "applied" not in out
    assert [s.obj(robot, o["id"])["label"] for o in objs] == ["mug", "box", "cup"]


def test_parse_import_rows_and_limits(monkeypatch: pytest.MonkeyPatch) -> None:
    from app.api import label_files

    rows, bad, skipped = parse_import(
        b'{"id": 4, "label": " car ", "source": "human"}\n\n{"id": 5, "source": "predicted"}\n'
        b"[1]\n{oops\n",
        "jsonl",
    )
    assert [(r.line, r.object_id, r.label, r.kind) for r in rows] == [(1, 4, "car", "human")]
    assert skipped == 1
    assert [b["row"] for b in bad] == [4, 5]
    monkeypatch.setattr(label_files, "MAX_IMPORT_ROWS", 2)
    with pytest.raises(Exception, match="more than 2 rows"):
        parse_import(b"object_id,label\n1,a\n2,b\n3,c\n", "csv")


def test_an_active_streams_export_imports_into_a_fresh_server_label_for_label(
    make_service: Any,
) -> None:
    """The default learner: its predicted labels come back from the human ones alone,
    whatever order the answers were given in."""
    rng = np.random.default_rng(3)
    names = rng.choice(list("ABCDE"), 60)
    noisy = [[float(v) for v in np.asarray(vec(str(n))) + rng.normal(0, 0.3, 4)] for n in names]
    a, b = make_service(learner="active", budget=0.3), make_service(learner="active", budget=0.3)
    ra, rb = a.robot(), b.robot()
    sa, sb = a.user("sup1"), b.user("sup1")
    for k, x in enumerate(noisy):
        a.post(ra, x, source_ref=f"o{k}", ground_truth=str(names[k]))
        b.post(rb, x, source_ref=f"o{k}", ground_truth=str(names[k]))
    # A answers its queue from the last question to the first (B gets them in id order).
    pending = a.queries(sa, status="pending", limit=500)
    assert len(pending) >= 5
    for q in reversed(pending):
        truth = a.obj(sa, q["object_id"])["ground_truth"]
        a.answer(sa, q["id"], truth.lower())
    exported = a.client.get(EXPORT, headers=sa).text
    out = _import(b, sb, exported)
    assert out["human"] == len(pending)
    want = {r["source_ref"]: r for r in _csv(a, sa)}
    got = {r["source_ref"]: r for r in _csv(b, sb)}
    assert {k: (r["label"], r["source"]) for k, r in got.items()} == {
        k: (r["label"], r["source"]) for k, r in want.items()
    }
    assert {r["source"] for r in got.values()} >= {"human", "predicted"}

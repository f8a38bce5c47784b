"""``/api/v1/queries``: the queue, leases, answers, propagation, relabel/undo, suggestions."""

from __future__ import annotations

import time
from typing import Any

from tests.app.conftest import Service, ServiceFactory, vec


def _clusters(svc: Service, robot: dict[str, str], names: str) -> dict[str, list[dict[str, Any]]]:
    """Post the objects ``names`` (one letter per object) and group them by letter."""
    out: dict[str, list[dict[str, Any]]] = {}
    for n in names:
        out.setdefault(n, []).append(svc.post(robot, vec(n)))
    return out


def _center(members: list[dict[str, Any]]) -> dict[str, Any]:
    [center] = [o for o in members if o["query_id"] is not None]
    return center


def _next(svc: Service, who: dict[str, str], **params: Any) -> dict[str, Any] | None:
    r = svc.client.post("/api/v1/queries/next", headers=who, params=params)
    if r.status_code == 204:
        return None
    assert r.status_code == 200, r.text
    out: dict[str, Any] = r.json()
    return out


def test_queue_is_ordered_by_cluster_size_then_age(
    svc: Service, robot: dict[str, str], sup: dict[str, str]
) -> None:
    # A: 4 members, B: 2, C: 3, D: 2 (B is older than D).
    c = _clusters(svc, robot, "AAAABBCCCDD")
    queue = svc.queries(sup)
    expected = [_center(c[n])["id"] for n in "ACBD"]
    assert [q["object_id"] for q in queue] == expected
    assert [q["cluster_size"] for q in queue] == [4, 3, 2, 2]
    assert all(q["status"] == "pending" for q in queue)
    assert svc.get(sup, "/api/v1/queries")["count"] == 4
    assert svc.get(sup, "/api/v1/stats")["queries"]["pending"] == 4
    page = svc.get(sup, "/api/v1/queries", limit=2, offset=1)
    assert [q["object_id"] for q in page["data"]] == expected[1:3]
    assert (page["count"], page["total"]) == (2, 4)


def test_next_leases_the_best_free_query_to_the_caller(
    svc: Service, robot: dict[str, str], sup: dict[str, str], sup2: dict[str, str]
) -> None:
    c = _clusters(svc, robot, "AAABB")
    first = _next(svc, sup)
    assert first is not None
    assert first["object_id"] == _center(c["A"])["id"]
    assert first["leased_by"] == "sup1"
    assert first["lease_expires_at"] is not None
    second = _next(svc, sup2)
    assert second is not None
    assert second["id"] != first["id"]
    assert second["object_id"] == _center(c["B"])["id"]
    assert second["leased_by"] == "sup2"
    # Nothing left for a third supervisor.
    assert _next(svc, svc.user("sup3")) is None
    listed = {q["id"]: q["leased_by"] for q in svc.queries(sup)}
    assert listed == {first["id"]: "sup1", second["id"]: "sup2"}


def test_next_again_moves_the_callers_lease(
    svc: Service, robot: dict[str, str], sup: dict[str, str]
) -> None:
    _clusters(svc, robot, "AAABB")
    first = _next(svc, sup)
    assert first is not None
    second = _next(svc, sup, skip=[first["id"]])
    assert second is not None
    assert second["id"] != first["id"]
    # One lease per supervisor: the first query is free again.
    assert svc.get(sup, f"/api/v1/queries/{first['id']}")["leased_by"] is None


def test_a_released_query_is_free_again(
    svc: Service, robot: dict[str, str], sup: dict[str, str], sup2: dict[str, str]
) -> None:
    _clusters(svc, robot, "AAB")
    q = _next(svc, sup)
    assert q is not None
    r = svc.client.delete(f"/api/v1/queries/{q['id']}/lease", headers=sup)
    assert r.status_code == 200
    assert r.json()["leased_by"] is None
    again = _next(svc, sup2)
    assert again is not None
    assert again["id"] == q["id"]
    assert again["leased_by"] == "sup2"


def test_a_given_query_can_be_leased_once(
    svc: Service, robot: dict[str, str], sup: dict[str, str], sup2: dict[str, str]
) -> None:
    _clusters(svc, robot, "AAABB")
    best, other = svc.queries(sup)[:2]
    held = _next(svc, sup)
    assert held is not None
    assert held["id"] == best["id"]
    # sup leases the second one by id: the first goes back to the queue (one lease each).
    r = svc.client.post(f"/api/v1/queries/{other['id']}/lease", headers=sup)
    assert r.status_code == 200
    assert r.json()["leased_by"] == "sup1"
    assert svc.get(sup, f"/api/v1/queries/{best['id']}")["leased_by"] is None
    taken = svc.client.post(f"/api/v1/queries/{other['id']}/lease", headers=sup2)
    assert taken.status_code == 409
    assert "leased by another supervisor" in taken.json()["detail"]
    assert svc.client.post("/api/v1/queries/999/lease", headers=sup).status_code == 404


def test_releasing_someone_elses_lease_changes_nothing(
    svc: Service, robot: dict[str, str], sup: dict[str, str], sup2: dict[str, str]
) -> None:
    _clusters(svc, robot, "AA")
    q = _next(svc, sup)
    assert q is not None
    r = svc.client.delete(f"/api/v1/queries/{q['id']}/lease", headers=sup2)
    assert r.status_code == 200
    assert r.json()["leased_by"] == "sup1"


def test_an_expired_lease_goes_to_another_supervisor(make_service: ServiceFactory) -> None:
    svc = make_service(lease_s=0.2)
    robot, sup, sup2 = svc.robot(), svc.user("sup1"), svc.user("sup2")
    c = _clusters(svc, robot, "AAABB")
    q = _next(svc, sup)
    assert q is not None
    assert q["object_id"] == _center(c["A"])["id"]
    other = _next(svc, sup2)
    assert other is not None
    assert other["id"] != q["id"]
    time.sleep(0.3)
    assert svc.get(sup, f"/api/v1/queries/{q['id']}")["leased_by"] is None
    again = _next(svc, sup2)
    assert again is not None
    assert again["id"] == q["id"]
    assert again["leased_by"] == "sup2"
    # The lease is sup2's now: sup1's answer is refused.
    svc.answer(sup, q["id"], "mug", status=409)


def test_answering_a_query_leased_by_someone_else_is_a_conflict(
    svc: Service, robot: dict[str, str], sup: dict[str, str], sup2: dict[str, str]
) -> None:
    _clusters(svc, robot, "AA")
    q = _next(svc, sup)
    assert q is not None
    r = svc.answer(sup2, q["id"], "mug", status=409)
    assert "leased" in r["detail"]
    assert svc.get(sup, f"/api/v1/queries/{q['id']}")["status"] == "pending"
    done = svc.answer(sup, q["id"], "mug")
    assert done["query"]["status"] == "answered"


def test_labelling_a_leased_center_respects_the_lease(
    svc: Service, robot: dict[str, str], sup: dict[str, str], sup2: dict[str, str]
) -> None:
    """Relabelling a pending center answers its query, so the lease applies there too."""
    center, sat = svc.post_many(robot, "AA")
    q = _next(svc, sup)
    assert q is not None
    path = f"/api/v1/objects/{center['id']}/label"
    r = svc.client.post(path, json={"label": "cup"}, headers=sup2)
    assert r.status_code == 409
    assert "leased" in r.json()["detail"]
    assert svc.get(sup, f"/api/v1/queries/{q['id']}")["status"] == "pending"
    # A satellite's correction is not an answer: the lease does not stop it.
    r = svc.client.post(f"/api/v1/objects/{sat['id']}/label", json={"label": "cup"}, headers=sup2)
    assert r.status_code == 200
    r = svc.client.post(path, json={"label": "mug"}, headers=sup)
    assert r.status_code == 200
    assert svc.get(sup, f"/api/v1/queries/{q['id']}")["answered_by"] == "sup1"


def test_an_answer_propagates_to_the_satellites(
    svc: Service, robot: dict[str, str], sup: dict[str, str]
) -> None:
    c = _clusters(svc, robot, "AAAABB")
    center = _center(c["A"])
    out = svc.answer(sup, center["query_id"], "mug")
    assert out["changed"] == 4  # the center (human) and its three satellites
    q = out["query"]
    assert (q["status"], q["answer"], q["answered_by"]) == ("answered", "mug", "sup1")
    assert q["answered_at"] is not None
    for o in c["A"]:
        got = svc.obj(sup, o["id"])
        want = "human" if o["id"] == center["id"] else "propagated"
        assert (got["label"], got["label_source"]) == ("mug", want)
    for o in c["B"]:
        assert svc.obj(sup, o["id"])["label_source"] == "pending"
    stats = svc.get(sup, "/api/v1/stats")
    assert stats["labels"] == {"human": 1, "propagated": 3, "predicted": 0, "pending": 2}
    assert stats["queries"]["answered"] == 1
    assert stats["queries"]["pending"] == 1
    assert [q["id"] for q in svc.queries(sup, status="answered")] == [center["query_id"]]
    assert svc.get(sup, "/api/v1/labels")["data"] == [{"label": "mug", "count": 1}]


def test_answering_twice_is_a_conflict(
    svc: Service, robot: dict[str, str], sup: dict[str, str], sup2: dict[str, str]
) -> None:
    [center, _] = svc.post_many(robot, "AA")
    svc.answer(sup, center["query_id"], "mug")
    before = svc.get(sup, "/api/v1/stats")
    r = svc.answer(sup2, center["query_id"], "cup", status=409)
    assert "already answered" in r["detail"]
    assert svc.get(sup, "/api/v1/stats") == before
    assert svc.obj(sup, center["id"])["label"] == "mug"


def test_an_unknown_query_is_not_found(svc: Service, sup: dict[str, str]) -> None:
    assert svc.answer(sup, 999, "mug", status=404)["detail"] == "no query 999"
    assert svc.client.get("/api/v1/queries/999", headers=sup).status_code == 404
    assert svc.client.delete("/api/v1/queries/999/lease", headers=sup).status_code == 404


def test_next_with_an_empty_queue_is_no_content(
    svc: Service, robot: dict[str, str], sup: dict[str, str]
) -> None:
    assert _next(svc, sup) is None
    [center] = svc.post_many(robot, "A")
    assert _next(svc, sup, stream="elsewhere") is None
    svc.answer(sup, center["query_id"], "mug")
    assert _next(svc, sup) is None


def test_a_relabelled_satellite_is_never_overwritten(
    svc: Service, robot: dict[str, str], sup: dict[str, str]
) -> None:
    c = _clusters(svc, robot, "AAAA")
    center = _center(c["A"])
    sat = c["A"][2]
    r = svc.client.post(f"/api/v1/objects/{sat['id']}/label", json={"label": "cup"}, headers=sup)
    assert r.status_code == 200, r.text
    assert r.json()["changed"] == 1
    assert (r.json()["object"]["label"], r.json()["object"]["label_source"]) == ("cup", "human")
    # The center's query is now worth one object less.
    assert svc.get(sup, f"/api/v1/queries/{center['query_id']}")["cluster_size"] == 3
    out = svc.answer(sup, center["query_id"], "mug")
    assert out["changed"] == 3
    assert (svc.obj(sup, sat["id"])["label"], svc.obj(sup, sat["id"])["label_source"]) == (
        "cup",
        "human",
    )
    # A correction of the center itself moves its satellites, but not the human one.
    r = svc.client.post(
        f"/api/v1/objects/{center['id']}/label", json={"label": "bowl"}, headers=sup
    )
    assert r.status_code == 200
    assert r.json()["changed"] == 3
    labels = {o["id"]: svc.obj(sup, o["id"])["label"] for o in c["A"]}
    assert labels == {o["id"]: "cup" if o is sat else "bowl" for o in c["A"]}
    assert svc.get(sup, f"/api/v1/queries/{center['query_id']}")["answer"] == "bowl"
    # New members follow the corrected center.
    new = svc.post(robot, vec("A"))
    assert (new["label"], new["label_source"]) == ("bowl", "propagated")


def test_labelling_a_pending_center_answers_its_query(
    svc: Service, robot: dict[str, str], sup: dict[str, str]
) -> None:
    [center, sat] = svc.post_many(robot, "AA")
    r = svc.client.post(f"/api/v1/objects/{center['id']}/label", json={"label": "mug"}, headers=sup)
    assert r.status_code == 200
    assert r.json()["changed"] == 2
    q = svc.get(sup, f"/api/v1/queries/{center['query_id']}")
    assert (q["status"], q["answer"]) == ("answered", "mug")
    assert svc.obj(sup, sat["id"])["label_source"] == "propagated"


def test_undoing_an_answer_reopens_the_query(
    svc: Service, robot: dict[str, str], sup: dict[str, str]
) -> None:
    c = _clusters(svc, robot, "AAAA")
    center, kept = _center(c["A"]), c["A"][3]
    r = svc.client.post(f"/api/v1/objects/{kept['id']}/label", json={"label": "cup"}, headers=sup)
    assert r.status_code == 200
    svc.answer(sup, center["query_id"], "mug")
    r = svc.client.delete(f"/api/v1/objects/{center['id']}/label", headers=sup)
    assert r.status_code == 200, r.text
    assert r.json()["changed"] == 3  # the center and its two propagated satellites
    assert r.json()["object"]["label_source"] == "pending"
    q = svc.get(sup, f"/api/v1/queries/{center['query_id']}")
    assert q["status"] == "pending"
    assert q["answer"] is None
    assert q["cluster_size"] == 3
    assert [p["id"] for p in svc.queries(sup)] == [center["query_id"]]
    sources = {o["id"]: svc.obj(sup, o["id"])["label_source"] for o in c["A"]}
    assert sources == {o["id"]: "human" if o is kept else "pending" for o in c["A"]}
    stats = svc.get(sup, "/api/v1/stats")
    assert stats["labels"] == {"human": 1, "propagated": 0, "predicted": 0, "pending": 3}
    assert stats["queries"]["pending"] == 1
    # It can be answered again.
    assert svc.answer(sup, center["query_id"], "bowl")["changed"] == 3


def test_undoing_a_satellite_correction_restores_the_propagated_label(
    svc: Service, robot: dict[str, str], sup: dict[str, str]
) -> None:
    [center, sat] = svc.post_many(robot, "AA")
    svc.answer(sup, center["query_id"], "mug")
    svc.client.post(f"/api/v1/objects/{sat['id']}/label", json={"label": "cup"}, headers=sup)
    r = svc.client.delete(f"/api/v1/objects/{sat['id']}/label", headers=sup)
    assert r.status_code == 200
    assert r.json()["changed"] == 1
    got = svc.obj(sup, sat["id"])
    assert (got["label"], got["label_source"]) == ("mug", "propagated")
    assert svc.get(sup, f"/api/v1/queries/{center['query_id']}")["status"] == "answered"


def test_undo_without_a_human_label_is_a_conflict(
    svc: Service, robot: dict[str, str], sup: dict[str, str]
) -> None:
    [center] = svc.post_many(robot, "A")
    before = svc.get(sup, "/api/v1/stats")
    r = svc.client.delete(f"/api/v1/objects/{center['id']}/label", headers=sup)
    assert r.status_code == 409
    assert "no human label" in r.json()["detail"]
    assert svc.get(sup, "/api/v1/stats") == before


def test_a_dissolved_centers_query_is_withdrawn(make_service: ServiceFactory) -> None:
    # τ large: ω_t = ω = 2 from the second object on. A alone is a center; the B
    # arrivals join it until the third one makes B a cluster with the two others
    # (Eq. 8), which leaves A with no satellite: Recluster dissolves it into B.
    svc = make_service(omega=2, tau=10.0)
    robot, sup = svc.robot(), svc.user("sup1")
    a = svc.post(robot, vec("A"))
    leased = _next(svc, sup)
    assert leased is not None
    assert leased["id"] == a["query_id"]
    b = svc.post_many(robot, "BBB")
    assert b[2]["role"] == "center"
    q = svc.get(sup, f"/api/v1/queries/{a['query_id']}")
    assert q["status"] == "withdrawn"
    assert q["leased_by"] is None
    got = svc.obj(sup, a["id"])
    assert (got["role"], got["cluster"]) == ("satellite", b[2]["id"])
    assert [w["id"] for w in svc.queries(sup, status="withdrawn")] == [a["query_id"]]
    assert [p["object_id"] for p in svc.queries(sup)] == [b[2]["id"]]
    stats = svc.get(sup, "/api/v1/stats")
    assert stats["queries"] == {"asked": 2, "answered": 0, "pending": 1, "withdrawn": 1}
    assert stats["clusters"] == 1
    r = svc.answer(sup, a["query_id"], "mug", status=409)
    assert "withdrawn" in r["detail"]
    assert str(b[2]["id"]) in r["detail"]
    # The surviving center's query covers every object.
    assert svc.answer(sup, b[2]["query_id"], "box")["changed"] == 4


def test_a_new_center_carries_a_suggestion_that_is_not_a_label(
    svc: Service, robot: dict[str, str], sup: dict[str, str]
) -> None:
    a = svc.post(robot, vec("A"))
    svc.answer(sup, a["query_id"], "mug")
    before = svc.get(sup, "/api/v1/stats")["labels"]
    first_b, center_b = svc.post_many(robot, "BB")
    assert center_b["role"] == "center"
    assert center_b["label_source"] == "pending"
    assert center_b["label"] is None
    sug = center_b["suggested"]
    assert sug is not None
    assert sug["label"] == "mug"
    assert sug["from_object"] == a["id"]
    # ICB similarity 1 / (L1 + ξ): the means are 40 apart.
    assert sug["similarity"] is not None
    assert abs(sug["similarity"] - 1 / 40) < 1e-6
    q = svc.get(sup, f"/api/v1/queries/{center_b['query_id']}")
    assert q["suggested"] == sug
    for o in (center_b, first_b):
        got = svc.obj(sup, o["id"])
        assert got["label_source"] == "pending"
        assert got["suggested"] is not None
        assert got["suggested"]["label"] == "mug"
    after = svc.get(sup, "/api/v1/stats")["labels"]
    assert (after["human"], after["propagated"]) == (before["human"], before["propagated"])
    assert after["pending"] == 2
    # Once answered, the guess is gone.
    svc.answer(sup, center_b["query_id"], "box")
    assert svc.get(sup, f"/api/v1/queries/{center_b['query_id']}")["suggested"] is None
    assert svc.obj(sup, first_b["id"])["suggested"] is None


def test_an_answer_updates_the_suggestions_of_pending_queries(
    svc: Service, robot: dict[str, str], sup: dict[str, str]
) -> None:
    c = _clusters(svc, robot, "AABBCC")
    assert all(q["suggested"] is None for q in svc.queries(sup))
    svc.answer(sup, _center(c["A"])["query_id"], "mug")
    sugs = {q["object_id"]: q["suggested"] for q in svc.queries(sup)}
    assert {s["label"] for s in sugs.values()} == {"mug"}
    # Undoing the answer takes the guess back.
    r = svc.client.delete(f"/api/v1/objects/{_center(c['A'])['id']}/label", headers=sup)
    assert r.status_code == 200
    assert all(q["suggested"] is None for q in svc.queries(sup))

"""``/api/v1/review``: the queue of machine labels (uncertain first, some sampled), the
verdicts (agree makes the label human, a correction is a relabel), the agreement rates,
bad input, who may call it; and the read side's order on rows of every confidence."""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import insert, inspect

from app.clock import utcnow
from app.db.engine import make_engine, migrate
from app.db.reads.review import SAMPLE_EVERY, ReviewReads, rate
from app.db.tables import objects_t, streams_t
from tests.app.conftest import PASSWORD, Service, ServiceFactory


def _labelled(svc: Service, robot: dict[str, str], sup: dict[str, str]) -> dict[str, list[int]]:
    """Cluster A (4 objects) answered "mug", B (3) "cup", C (2) left pending: the
    satellites of A and B carry propagated labels."""
    ids: dict[str, list[int]] = {}
    for n in "AAAABBBCC":
        ids.setdefault(n, []).append(svc.post(robot, _vec(n))["id"])
    for q in svc.queries(sup):
        name = next(k for k, v in ids.items() if q["object_id"] in v)
        if name != "C":
            svc.answer(sup, q["id"], {"A": "mug", "B": "cup"}[name])
    return ids


def _vec(name: str) -> list[float]:
    from tests.app.conftest import vec

    return vec(name)


def _next(svc: Service, who: dict[str, str], **params: Any) -> dict[str, Any]:
    out: dict[str, Any] = svc.get(who, "/api/v1/review/next", stream="default", **params)
    return out


def _verdict(
    svc: Service,
    who: dict[str, str],
    item: dict[str, Any],
    verdict: str,
    status: int = 200,
    **kw: Any,
) -> dict[str, Any]:
    o = item["object"]
    body = {"verdict": verdict, "shown_label": o["label"], "reason": item["reason"], **kw}
    r = svc.client.post(f"/api/v1/review/{o['id']}", json=body, headers=who)
    assert r.status_code == status, r.text
    out: dict[str, Any] = r.json()
    return out


def _stats(svc: Service, who: dict[str, str]) -> dict[str, Any]:
    data = svc.get(who, "/api/v1/review/stats", stream="default")["data"]
    assert len(data) == 1
    out: dict[str, Any] = data[0]
    return out


def test_the_queue_shows_machine_labels_largest_cluster_first(
    svc: Service, robot: dict[str, str], sup: dict[str, str]
) -> None:
    ids = _labelled(svc, robot, sup)
    got = _next(svc, sup)
    item = got["item"]
    assert item is not None
    assert got["waiting"] == 5  # 3 satellites of A, 2 of B
    # No confidence on these labels: the largest cluster's (A) oldest satellite first.
    o = item["object"]
    assert o["id"] in ids["A"]
    assert o["label_source"] == "propagated"
    assert o["label"] == "mug"
    assert item["reason"] == "uncertain"
    assert item["cluster"]["size"] == 4
    assert item["cluster"]["label"] == "mug"
    assert item["cluster"]["label_source"] == "human"
    assert item["cluster"]["views"], "the center's pictures, to compare with"
    assert o["views"]
    assert o["views"][0]["url"].startswith(f"/api/v1/objects/{o['id']}/")
    assert [d["name"] for d in got["labels"]["labels"]] == ["mug", "cup"]
    # Asking again shows the same object (nothing was decided).
    assert _next(svc, sup)["item"]["object"]["id"] == o["id"]


def test_agree_makes_the_label_human_and_counts_in_the_rate(
    svc: Service, robot: dict[str, str], sup: dict[str, str]
) -> None:
    _labelled(svc, robot, sup)
    item = _next(svc, sup)["item"]
    oid = item["object"]["id"]
    out = _verdict(svc, sup, item, "agree")
    assert (out["verdict"], out["shown_label"], out["shown_source"]) == (
        "agree",
        "mug",
        "propagated",
    )
    assert out["by"] == "sup1"
    assert out["label"] is None
    assert out["created_at"]
    got = svc.obj(sup, oid)
    assert (got["label"], got["label_source"]) == ("mug", "human")
    # It left the queue; the rate is 1 of 1, and says so.
    assert _next(svc, sup)["item"]["object"]["id"] != oid
    s = _stats(svc, sup)
    assert s["overall"]["reviews"] == 1
    assert s["overall"]["agreed"] == 1
    assert s["overall"]["rate"] == 1.0
    assert s["overall"]["low"] < 0.5
    assert s["by_source"]["propagated"]["reviews"] == 1
    assert s["by_reason"]["uncertain"]["reviews"] == 1
    assert s["by_reason"]["sampled"]["reviews"] == 0
    assert s["by_reason"]["sampled"]["rate"] is None
    assert s["waiting"] == 4
    # The verdict is listed, newest first.
    listed = svc.get(sup, "/api/v1/review", stream="default")
    assert listed["count"] == 1
    assert listed["data"][0]["object_id"] == oid


def test_correct_relabels_the_object_and_lowers_the_rate(
    svc: Service, robot: dict[str, str], sup: dict[str, str]
) -> None:
    _labelled(svc, robot, sup)
    first = _next(svc, sup)["item"]
    _verdict(svc, sup, first, "agree")
    item = _next(svc, sup)["item"]
    oid = item["object"]["id"]
    # Through an alias-free open set: the label is stored as typed, a human relabel.
    out = _verdict(svc, sup, item, "correct", label="CUP")
    assert out["label"] == "cup"  # the set's name for it (case-insensitive)
    assert out["object"]["label"] == "cup"
    assert out["object"]["label_source"] == "human"
    got = svc.obj(sup, oid)
    assert (got["label"], got["label_source"]) == ("cup", "human")
    history = svc.get(sup, "/api/v1/me/answers")["data"]
    assert history[0]["object_id"] == oid
    assert history[0]["action"] == "relabel"
    s = _stats(svc, sup)["overall"]
    assert (s["reviews"], s["agreed"], s["corrected"], s["rate"]) == (2, 1, 1, 0.5)


def test_skip_passes_over_the_label_without_a_verdict(
    svc: Service, robot: dict[str, str], sup: dict[str, str], sup2: dict[str, str]
) -> None:
    _labelled(svc, robot, sup)
    item = _next(svc, sup)["item"]
    oid = item["object"]["id"]
    _verdict(svc, sup, item, "skip")
    assert svc.obj(sup, oid)["label_source"] == "propagated"
    assert _next(svc, sup)["item"]["object"]["id"] != oid
    assert _next(svc, sup2)["item"]["object"]["id"] == oid  # another reviewer still sees it
    s = _stats(svc, sup)
    assert s["skipped"] == 1
    assert s["overall"]["reviews"] == 0
    assert s["overall"]["rate"] is None


def test_every_fifth_verdict_is_of_a_label_drawn_at_random(
    svc: Service, robot: dict[str, str], sup: dict[str, str]
) -> None:
    for n in "AAAAAAAAAABBBBBBBB":
        svc.post(robot, _vec(n))
    for q in svc.queries(sup):
        svc.answer(sup, q["id"], "thing")
    reasons = []
    for _ in range(SAMPLE_EVERY):
        got = _next(svc, sup)
        head = _next(svc, sup, pick="uncertain")["item"]["object"]["id"]
        item = got["item"]
        reasons.append(item["reason"])
        if item["reason"] == "sampled":
            assert item["object"]["id"] != head  # drawn among the rest, not the head
        _verdict(svc, sup, item, "agree")
    assert reasons == ["uncertain"] * (SAMPLE_EVERY - 1) + ["sampled"]
    s = _stats(svc, sup)["by_reason"]
    assert (s["uncertain"]["reviews"], s["sampled"]["reviews"]) == (SAMPLE_EVERY - 1, 1)
    forced = _next(svc, sup, pick="sampled")["item"]
    assert forced["reason"] == "sampled"


def test_nothing_to_review(svc: Service, robot: dict[str, str], sup: dict[str, str]) -> None:
    svc.post_many(robot, "AAB")  # nothing answered: every label is pending
    got = _next(svc, sup)
    assert got["item"] is None
    assert got["waiting"] == 0
    assert _stats(svc, sup)["waiting"] == 0


def test_streams_never_mix(svc: Service, robot: dict[str, str], sup: dict[str, str]) -> None:
    _labelled(svc, robot, sup)
    for n in "DDD":
        svc.post(robot, _vec(n), stream="other")
    [q] = svc.queries(sup, stream="other")
    svc.answer(sup, q["id"], "box")
    other = svc.get(sup, "/api/v1/review/next", stream="other")
    assert other["item"]["object"]["stream"] == "other"
    assert other["waiting"] == 2
    assert [d["name"] for d in other["labels"]["labels"]] == ["box"]
    _verdict(svc, sup, other["item"], "agree")
    every = {d["stream"]: d for d in svc.get(sup, "/api/v1/review/stats")["data"]}
    assert every["other"]["overall"]["reviews"] == 1
    assert every["default"]["overall"]["reviews"] == 0


def test_bad_input_is_a_4xx_naming_the_problem(
    svc: Service, robot: dict[str, str], sup: dict[str, str]
) -> None:
    ids = _labelled(svc, robot, sup)
    item = _next(svc, sup)["item"]
    oid = item["object"]["id"]
    c = svc.client

    def post(path: str, body: Any) -> Any:
        return c.post(path, json=body, headers=sup)

    r = c.get("/api/v1/review/next", headers=sup)
    assert r.status_code == 422
    assert "stream" in r.text
    r = c.get("/api/v1/review/next", params={"stream": "nope"}, headers=sup)
    assert r.status_code == 404
    assert "no stream 'nope'" in r.text
    r = c.get("/api/v1/review/next", params={"stream": "bad name!"}, headers=sup)
    assert r.status_code == 422
    r = c.get("/api/v1/review/next", params={"stream": "default", "pick": "worst"}, headers=sup)
    assert r.status_code == 422
    assert "pick" in r.text
    assert c.get("/api/v1/review/stats", params={"stream": "nope"}, headers=sup).status_code == 404
    r = post(f"/api/v1/review/{oid}", {"verdict": "correct", "shown_label": "mug"})
    assert r.status_code == 422
    assert "a correction needs 'label'" in r.text
    r = post(f"/api/v1/review/{oid}", {"verdict": "agree", "shown_label": "mug", "label": "x"})
    assert r.status_code == 422
    assert "'label' is for a correction only" in r.text
    r = post(f"/api/v1/review/{oid}", {"verdict": "maybe", "shown_label": "mug"})
    assert r.status_code == 422
    assert "verdict" in r.text
    r = post(f"/api/v1/review/{oid}", {"verdict": "agree"})
    assert r.status_code == 422
    assert "shown_label" in r.text
    r = post(f"/api/v1/review/{oid}", {"verdict": "agree", "shown_label": "mug", "extra": 1})
    assert r.status_code == 422
    assert "extra" in r.text
    r = c.post(f"/api/v1/review/{oid}", content=b"{not json", headers=sup)
    assert 400 <= r.status_code < 500
    r = post(f"/api/v1/review/{oid}", {"verdict": "correct", "shown_label": "mug", "label": "MUG"})
    assert r.status_code == 422
    assert "agree with it instead" in r.text
    r = post(f"/api/v1/review/{oid}", {"verdict": "agree", "shown_label": "cup"})
    assert r.status_code == 409
    assert "not 'cup' as shown" in r.text
    r = post("/api/v1/review/999999", {"verdict": "agree", "shown_label": "mug"})
    assert r.status_code == 404
    assert "no object 999999" in r.text
    r = post(f"/api/v1/review/{2**63}", {"verdict": "agree", "shown_label": "mug"})
    assert r.status_code == 422
    center = next(i for i in ids["A"] if svc.obj(sup, i)["label_source"] == "human")
    r = post(f"/api/v1/review/{center}", {"verdict": "agree", "shown_label": "mug"})
    assert r.status_code == 409
    assert "by a human" in r.text
    pending = ids["C"][0]
    r = post(f"/api/v1/review/{pending}", {"verdict": "agree", "shown_label": "mug"})
    assert r.status_code == 409
    assert "no label yet" in r.text
    # None of it stored a verdict or changed a label.
    assert _stats(svc, sup)["overall"]["reviews"] == 0
    assert _stats(svc, sup)["skipped"] == 0
    assert svc.obj(sup, oid)["label_source"] == "propagated"


def test_who_may_review(svc: Service, robot: dict[str, str], sup: dict[str, str]) -> None:
    _labelled(svc, robot, sup)
    item = _next(svc, sup)["item"]
    oid = item["object"]["id"]
    body = {"verdict": "agree", "shown_label": "mug"}
    c = svc.client
    assert c.get("/api/v1/review/next", params={"stream": "default"}).status_code == 401
    r = c.get("/api/v1/review/next", params={"stream": "default"}, headers=robot)
    assert r.status_code == 403
    assert c.post(f"/api/v1/review/{oid}", json=body, headers=robot).status_code == 403
    assert c.get("/api/v1/review/stats", headers=robot).status_code == 403
    # A browser session: the CSRF token on the verdict, as on every unsafe request.
    r = c.post("/api/v1/auth/session", data={"username": "sup1", "password": PASSWORD})
    assert r.status_code == 200
    csrf = r.json()["csrf_token"]
    r = c.post(f"/api/v1/review/{oid}", json=body)
    assert r.status_code == 403
    assert "X-CSRF-Token" in r.text
    assert svc.obj(sup, oid)["label_source"] == "propagated"
    r = c.post(f"/api/v1/review/{oid}", json=body, headers={"X-CSRF-Token": csrf})
    assert r.status_code == 200, r.text
    assert svc.user("boss", role="admin")  # admins review too
    admin = svc.login("boss")
    assert (
        c.get("/api/v1/review/next", params={"stream": "default"}, headers=admin).status_code == 200
    )


def test_the_order_on_stored_rows(tmp_path: Path) -> None:
    """Lowest confidence first (none counts as the least sure), then the larger
    cluster, then the older object; human and pending labels never come."""
    engine = make_engine(f"sqlite:///{tmp_path / 'r.db'}")
    migrate(engine)
    assert "reviews" in inspect(engine).get_table_names()
    now = utcnow()
    # (id, center, source, confidence)
    rows = [
        (1, 1, "human", None),
        (2, 1, "propagated", 0.9),
        (3, 1, "propagated", 0.4),
        (4, 1, "propagated", 0.4),
        (5, 5, "predicted", 0.4),
        (6, 5, "predicted", None),
        (7, 7, "pending", None),
        (8, 1, "propagated", 0.95),
    ]
    with engine.begin() as conn:
        conn.execute(insert(streams_t).values(id=1, name="s", params="{}", created_at=now, dim=4))
        conn.execute(
            insert(objects_t),
            [
                {
                    "id": i,
                    "stream_id": 1,
                    "vertex": i,
                    "kind": "features",
                    "role": 1 if i == c else 2,
                    "center_id": c,
                    "stored_delta": None,
                    "queried": False,
                    "label": None if src == "pending" else "x",
                    "label_source": src,
                    "label_confidence": conf,
                    "created_at": now,
                }
                for i, c, src, conf in rows
            ],
        )
    reads = ReviewReads(engine)
    order = []
    found = reads.next_item(1, 1, "uncertain")
    queue = reads._queue(1, 1)
    with engine.connect() as conn:
        order = [int(r[0]) for r in conn.execute(queue)]
    # 6 (no confidence), then the 0.4s: 3 and 4 (cluster of 5) before 5 (cluster of 2).
    assert order == [6, 3, 4, 5, 2, 8]
    assert found is not None
    assert found[:2] == (6, "uncertain")
    assert found[3] == 6
    sampled = reads.next_item(1, 1, "sampled")
    assert sampled is not None
    assert sampled[0] in order[1:]
    assert sampled[1] == "sampled"
    engine.dispose()


@pytest.mark.parametrize(
    ("agreed", "corrected", "want"),
    [(0, 0, None), (1, 0, 1.0), (3, 1, 0.75), (0, 4, 0.0)],
)
def test_rate_and_its_interval(agreed: int, corrected: int, want: float | None) -> None:
    r = rate(agreed, corrected)
    assert r["rate"] == want
    assert r["reviews"] == agreed + corrected
    if want is not None:
        assert 0.0 <= r["low"] <= want <= r["high"] <= 1.0
        assert r["high"] - r["low"] > 0  # never a bare 100 %


def test_the_review_page_picks_the_stream_with_most_to_review(
    svc: Service, robot: dict[str, str], sup: dict[str, str]
) -> None:
    r = svc.client.get("/review", headers=sup)
    assert r.status_code == 200
    assert "data-stream=" not in r.text  # no stream yet: the script says so
    _labelled(svc, robot, sup)
    svc.post(robot, _vec("D"), stream="quiet")
    r = svc.client.get("/review", headers=sup)
    assert r.status_code == 200
    assert 'data-stream="default"' in r.text
    assert 'href="/review" aria-current="page"' in r.text
    r = svc.client.get("/review", params={"stream": "quiet"}, headers=sup)
    assert 'data-stream="quiet"' in r.text
    assert '<option value="">' not in r.text  # no "All streams": a review never mixes them
    assert svc.client.get("/review", follow_redirects=False).status_code == 303


def test_an_active_stream_shows_its_least_sure_prediction_first(
    make_service: ServiceFactory,
) -> None:
    import numpy as np

    svc = make_service(learner="active")
    robot, sup = svc.robot(), svc.user("s")
    rng = np.random.default_rng(0)
    ids = [
        svc.post(robot, [float(x) for x in np.array(_vec(n)) + rng.normal(0, 1.5, 4)])["id"]
        for n in "AAAAABBBCCDDEE"
    ]
    queries = svc.queries(sup)
    svc.answer(sup, queries[0]["id"], "mug")
    svc.answer(sup, queries[1]["id"], "cup")
    objects = [svc.obj(sup, i) for i in ids]
    machine = [o for o in objects if o["label_source"] in ("propagated", "predicted")]
    assert machine
    assert all(o["label_confidence"] is not None for o in machine)
    mass = Counter(o["cluster"] for o in objects)
    want = min(machine, key=lambda o: (o["label_confidence"], -mass[o["cluster"]], o["id"]))
    item = _next(svc, sup)["item"]
    assert item["object"]["id"] == want["id"]
    assert item["object"]["label_confidence"] == want["label_confidence"]
    out = _verdict(svc, sup, item, "agree")
    assert out["shown_source"] == want["label_source"]
    assert out["shown_confidence"] == want["label_confidence"]
    got = svc.obj(sup, want["id"])
    assert (got["label"], got["label_source"]) == (want["label"], "human")
    s = _stats(svc, sup)
    assert s["by_source"][want["label_source"]]["agreed"] == 1


def test_next_passes_over_the_objects_a_page_names(
    svc: Service, robot: dict[str, str], sup: dict[str, str]
) -> None:
    _labelled(svc, robot, sup)
    head = _next(svc, sup)["item"]["object"]["id"]
    got = svc.get(sup, "/api/v1/review/next", stream="default", skip=[head, 2**70])
    assert got["item"]["object"]["id"] != head
    assert got["waiting"] == 4
    r = svc.client.get(
        "/api/v1/review/next", params={"stream": "default", "skip": list(range(101))}, headers=sup
    )
    assert r.status_code == 422
    assert "at most 100" in r.text

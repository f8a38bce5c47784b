"""The default learner in the pages: predicted labels, their confidence, accuracy per answer.

A server of its own runs the default learner (``OSCL_LEARNER=active``, a budget of
30 %); a robot posts 32 feature objects of four classes with their ground truth,
one request each, and a supervisor answers two queries on the labelling page. Then
the labelling page, the clusters list, a cluster and the dashboard must show the
``predicted`` source with its confidence (unsure labels flagged) and the accuracy
against the answers given, at a desktop's 1280 × 800 and a tablet's 768 × 1024
without scrolling sideways. A correction on the cluster page then reaches every
badge live and adds a point to the accuracy curve. Screenshots of each page go to
``test-artifacts/screenshots/`` (``predicted-<page>-<width>x<height>.png``).
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from typing import Any

import pytest
from playwright.sync_api import expect

from .conftest import Server, clustered, shot, start_server, stop_server

SIZES = {"1280x800": {"width": 1280, "height": 800}, "768x1024": {"width": 768, "height": 1024}}
STREAM = "act"
PERCENT = re.compile(r"\b\d{1,3} %")


@pytest.fixture(scope="module")
def active_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    srv = start_server(
        tmp_path_factory.mktemp("oscl-active"),
        {"OSCL_LEARNER": "active", "OSCL_BUDGET": "0.3"},
        (("alice", "supervisor"),),
    )
    srv.media_done.set()
    try:
        yield srv
    finally:
        stop_server(srv)


def _no_sideways_scroll(page: Any, name: str) -> None:
    extra = page.evaluate("document.documentElement.scrollWidth - window.innerWidth")
    assert extra <= 0, f"{name}: the page scrolls sideways by {extra} px"


def _post_objects(srv: Server, objects: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One request each, as a robot sends them."""
    out = []
    with srv.robot() as robot:
        for o in objects:
            r = robot.post("/api/v1/objects", json={**o, "stream": STREAM})
            assert r.status_code in (200, 201), r.text
            out.append(r.json())
    return out


def test_predicted_labels_confidence_and_accuracy_per_answer(
    active_server: Server, open_page: Any
) -> None:
    srv = active_server
    # Before any ground truth, the accuracy plot says why it is empty.
    page = open_page("alice", on=srv).page
    page.goto("/dashboard")
    page.wait_for_selector("#updated:has-text('Updated')")
    assert "No object has a ground truth" in page.inner_text("#chart-answers")
    assert page.locator("#chart-answers circle.pt").count() == 0
    _no_sideways_scroll(page, "dashboard without ground truth")
    shot(page, "predicted-dashboard-no-truth-1280x800", full_page=True)

    sent = clustered(8, ["mug", "bowl", "cap", "can"], seed=21)
    posted = _post_objects(srv, sent)
    truth = {o["id"]: s["ground_truth"] for o, s in zip(posted, sent, strict=True)}

    # Two answers on the labelling page, each the object's ground truth.
    page.goto(f"/?stream={STREAM}")
    answered: list[int] = []
    for k in (1, 2):
        page.wait_for_selector("#stage[data-query-id]")
        qid = int(page.get_attribute("#stage", "data-query-id") or 0)
        assert qid not in answered
        with srv.user("alice") as api:
            obj = api.get(f"/api/v1/queries/{qid}").json()["object_id"]
        page.keyboard.press("/")
        page.keyboard.press("Control+A")
        page.keyboard.type(truth[obj])
        page.keyboard.press("Enter")
        expect(page.locator("#session-count")).to_have_text(str(k))
        answered.append(qid)
        page.wait_for_function(
            "q => document.querySelector('#stage').dataset.queryId !== String(q)", arg=qid
        )

    with srv.user("alice") as api:
        objects = api.get("/api/v1/objects", params={"stream": STREAM, "limit": 1000}).json()
        clusters = api.get("/api/v1/clusters", params={"stream": STREAM}).json()["data"]
        timeline = api.get("/api/v1/metrics/timeline").json()
        stats = api.get("/api/v1/stats").json()
    by_id = {o["id"]: o for o in objects["data"]}
    predicted = [o for o in objects["data"] if o["label_source"] == "predicted"]
    assert predicted, "two answers give the other objects predicted labels"
    assert all(o["label_confidence"] is not None for o in predicted)
    assert stats["labels"]["predicted"] == len(predicted)
    assert timeline["now"]["labels"] == stats["labels"]
    assert timeline["answers"] == 2
    assert [p["answers"] for p in timeline["by_answers"]] == [0, 1, 2]

    # The labelling page: the object on screen is labelled by the learner, with its confidence.
    page.wait_for_selector("#stage[data-query-id]")
    qid = int(page.get_attribute("#stage", "data-query-id") or 0)
    with srv.user("alice") as api:
        shown = by_id[api.get(f"/api/v1/queries/{qid}").json()["object_id"]]
    assert shown["label_source"] == "predicted"
    # (Live: the card may have been fetched before the last answer changed its label.)
    want = f"predicted · {round(shown['label_confidence'] * 100)} %"
    expect(page.locator("#current-label .badge.src-predicted")).to_have_text(want)
    expect(page.locator("#current-label .label-text")).to_have_text(shown["label"])
    page.wait_for_load_state("networkidle")
    _no_sideways_scroll(page, "label")
    shot(page, "predicted-label-1280x800")

    # The clusters list: the predicted part of each bar and its count.
    biggest = max(clusters, key=lambda c: (c["by_source"]["predicted"], c["size"]))
    assert biggest["by_source"]["predicted"] > 0
    page.goto(f"/clusters?stream={STREAM}")
    row = page.locator(f"tbody tr[data-id='{biggest['id']}']")
    assert f"{biggest['by_source']['predicted']} predicted" in row.inner_text()
    assert float(row.locator(".seg-predicted").get_attribute("width") or 0) > 0
    assert PERCENT.search(page.locator("tbody .badge.src-predicted").first.inner_text())
    page.wait_for_load_state("networkidle")
    _no_sideways_scroll(page, "clusters")
    shot(page, "predicted-clusters-1280x800")

    # A cluster: its counts, members with their confidence, the unsure ones flagged.
    unsure = [o for o in predicted if o["label_confidence"] < 0.6]
    sure = [o for o in predicted if o["label_confidence"] >= 0.6]
    assert unsure, "with two classes of four answered, some predictions are unsure"
    unsure_sat = [o for o in unsure if o["role"] == "satellite"]
    assert unsure_sat, "some unsure objects are satellites"
    target = unsure_sat[0]["cluster"]
    page.goto(f"/clusters/{target}")
    counts = next(c for c in _all_clusters(srv) if c["id"] == target)["by_source"]
    assert page.inner_text("#count-predicted") == str(counts["predicted"])
    assert float(page.locator("#breakdown .seg-predicted").get_attribute("width") or 0) > 0
    badges = page.locator(".member .badge.src-predicted, #center-source .badge.src-predicted")
    assert badges.count() >= 1
    assert all(PERCENT.search(t) for t in badges.all_inner_texts())
    flagged = {
        int(x)
        for x in page.locator(".member[data-unsure]").evaluate_all(
            "els => els.map(e => e.dataset.id)"
        )
    }
    in_page = {
        int(x) for x in page.locator(".member").evaluate_all("els => els.map(e => e.dataset.id)")
    }
    assert unsure_sat[0]["id"] in flagged
    assert flagged == {o["id"] for o in unsure if o["id"] in in_page}
    assert not flagged & {o["id"] for o in sure}
    for oid in flagged:
        assert page.locator(f"#object-{oid} .flag-unsure").inner_text() == "low confidence"
    page.wait_for_load_state("networkidle")
    _no_sideways_scroll(page, "cluster")
    shot(page, "predicted-cluster-1280x800", full_page=True)

    # The dashboard: the predicted share and one point per answer count.
    page.goto("/dashboard")
    page.wait_for_selector("#updated:has-text('Updated')")
    assert page.inner_text("#t-predicted").startswith(f"{len(predicted)} (")
    assert page.locator("#chart-answers circle.pt").count() == len(timeline["by_answers"]) == 3
    assert page.locator("#chart-labels polygon.f4").count() == 1
    _no_sideways_scroll(page, "dashboard")
    shot(page, "predicted-dashboard-1280x800", full_page=True)

    # The same pages on a tablet.
    tablet = open_page("alice", viewport=SIZES["768x1024"], on=srv).page
    for path, name, ready in (
        (f"/?stream={STREAM}", "label", "#stage[data-query-id]"),
        (f"/clusters?stream={STREAM}", "clusters", "tbody tr"),
        (f"/clusters/{target}", "cluster", ".member"),
        ("/dashboard", "dashboard", "#updated:has-text('Updated')"),
    ):
        tablet.goto(path)
        tablet.wait_for_selector(ready)
        tablet.wait_for_load_state("networkidle")
        if name == "label":
            tablet.locator("#current-label .badge.src-predicted").wait_for()
            assert PERCENT.search(tablet.inner_text("#current-label"))
        if name == "dashboard":
            assert tablet.locator("#chart-answers circle.pt").count() == 3
        _no_sideways_scroll(tablet, f"{name} at 768 px")
        shot(tablet, f"predicted-{name}-768x1024", full_page=name != "label")

    # Live: a correction on the cluster page re-votes the neighbours; every badge follows.
    page.goto(f"/clusters/{target}")
    fixed = unsure_sat[0]["id"]
    item = page.locator(f"#object-{fixed}")
    item.get_by_role("button", name=f"Relabel object {fixed}").click()
    page.get_by_label(f"New label for object {fixed}").fill(truth[fixed])
    page.get_by_label(f"New label for object {fixed}").press("Enter")
    expect(item.locator(".badge")).to_have_text("human")
    expect(item.locator(".flag-unsure")).to_have_count(0)
    with srv.user("alice") as api:
        members = api.get(f"/api/v1/objects/{target}/cluster").json()["data"]
    for m in members[1:]:
        expect(page.locator(f"#object-{m['id']} .badge")).to_have_text(_badge(m))
        flags = page.locator(f"#object-{m['id']} .flag-unsure")
        expect(flags).to_have_count(int(_unsure(m)))
    expect(page.locator("#center-source .badge")).to_have_text(_badge(members[0]))
    humans = sum(m["label_source"] == "human" for m in members)
    expect(page.locator("#count-human")).to_have_text(str(humans))
    # A correction is an answer too: one more point against answers.
    page.goto("/dashboard")
    expect(page.locator("#chart-answers circle.pt")).to_have_count(4)


def _unsure(obj: dict[str, Any]) -> bool:
    c = obj["label_confidence"]
    return obj["label_source"] in ("propagated", "predicted") and c is not None and c < 0.6


def _badge(obj: dict[str, Any]) -> str:
    """The badge text of an object's label: its source, with the learner's confidence."""
    source, confidence = obj["label_source"], obj["label_confidence"]
    if source in ("human", "pending") or confidence is None:
        return str(source)
    return f"{source} · {round(confidence * 100)} %"


def _all_clusters(srv: Server) -> list[dict[str, Any]]:
    with srv.user("alice") as api:
        data: list[dict[str, Any]] = api.get(
            "/api/v1/clusters", params={"stream": STREAM, "limit": 500}
        ).json()["data"]
        return data

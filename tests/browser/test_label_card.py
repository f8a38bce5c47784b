"""The labelling page's card and its races: two supervisors, layout, the card's parts."""

from __future__ import annotations

import base64
import re
from typing import Any

import numpy as np
import pytest

from .conftest import REPO, Server, clustered, shot
from .test_labelling import shown_query, wait_for_other_query

ISO_TIME = re.compile(r"\d{4}-\d\d-\d\dT\d\d:\d\d")


def _answer(page: Any, label: str) -> None:
    page.keyboard.press("/")
    page.keyboard.type(label)
    page.keyboard.press("Enter")


def test_two_supervisors_a_card_taken_meanwhile_never_sticks(
    server: Server, open_page: Any
) -> None:
    """Alice's prefetched runner-up is claimed by bob's browser; alice answers her card
    and, at once, the runner-up it shows next. That answer is refused (bob holds the
    lease); her status line says so in words, never stays "Saving…", and she gets a
    free card; bob keeps his."""
    server.post("duo", clustered(4, ["plate", "cup", "pan", "kettle"], seed=43))
    alice = open_page("alice").page
    alice.goto("/?stream=duo")
    alice.wait_for_selector("#live-state[data-state=live]")
    mine = shown_query(alice)
    alice.wait_for_load_state("networkidle")  # the runner-up is prefetched

    bob = open_page("bob").page
    bob.goto("/?stream=duo")
    his = shown_query(bob)  # the best query alice does not hold: her runner-up
    assert his != mine
    bob.wait_for_load_state("networkidle")

    # Alice's lease of the runner-up is held back until her second key press is in.
    held: list[Any] = []
    alice.route(f"**/api/v1/queries/{his}/lease", lambda route: held.append(route))
    _answer(alice, "plate")
    assert wait_for_other_query(alice, mine) == his, "the prefetched runner-up is shown"
    _answer(alice, "cup")
    for _ in range(50):
        if held:
            break
        alice.wait_for_timeout(100)
    assert held, "the page asked to lease the card it shows"
    held[0].continue_()

    alice.wait_for_selector("#outcome:has-text('Taken by another supervisor')")
    outcome = alice.inner_text("#outcome")
    assert f"query #{his}" in outcome
    assert "cup was not saved" in outcome
    assert "Saving" not in outcome
    notice = alice.inner_text("#notice")
    assert "Taken by another supervisor" in notice
    assert not ISO_TIME.search(outcome + notice), (outcome, notice)
    now = shown_query(alice)
    assert now not in (mine, his)
    alice.wait_for_load_state("networkidle")
    with server.user("bob") as api:
        first = api.get(f"/api/v1/queries/{mine}").json()
        assert (first["status"], first["answer"]) == ("answered", "plate")
        taken = api.get(f"/api/v1/queries/{his}").json()
        assert (taken["status"], taken["leased_by"]) == ("pending", "bob")
        assert api.get(f"/api/v1/queries/{now}").json()["leased_by"] == "alice"
    assert shown_query(bob) == his
    # The status line stays resolved (nothing is left "Saving").
    alice.wait_for_timeout(500)
    assert "Saving" not in alice.inner_text("#outcome")


TABLET_PORTRAIT = {"width": 768, "height": 1024}
SIZES = ({"width": 1280, "height": 800}, TABLET_PORTRAIT)


def _no_sideways_scroll(page: Any, what: str) -> None:
    overflow = page.evaluate("document.documentElement.scrollWidth - window.innerWidth")
    assert overflow <= 0, f"{what}: the page scrolls sideways by {overflow} px"


def test_the_label_page_never_scrolls_sideways(server: Server, open_page: Any) -> None:
    """At 1280 × 800 and 768 × 1024, with a LiDAR card (three views) and with a card of
    feature vectors whose cluster fills the members' strip: every control is on screen."""
    assert server.media_done.wait(180), "the LiDAR object was posted"
    assert "error" not in server.media, server.media.get("error")
    server.post("wide", clustered(14, ["mug"], seed=44))
    with server.user("alice") as api:
        long_label = "a label long enough to widen a shortcut button " * 3
        objs = api.get("/api/v1/objects", params={"stream": "wide", "limit": 1}).json()["data"]
        api.post(f"/api/v1/objects/{objs[0]['id']}/label", json={"label": long_label})
    for size in SIZES:
        page = open_page("alice", viewport=size).page
        for stream in ("lidar", "wide"):
            page.goto(f"/?stream={stream}")
            shown_query(page)
            page.wait_for_load_state("networkidle")
            what = f"{stream} at {size['width']}×{size['height']}"
            _no_sideways_scroll(page, what)
            for sel in ("#undo-btn", "#skip-btn", "#answer-btn", ".views figure:last-of-type"):
                box = page.locator(sel).first.bounding_box()
                assert box is not None, (what, sel)
                assert box["x"] >= 0, (what, sel, box)
                assert box["x"] + box["width"] <= size["width"], (what, sel, box)
            # The answer is in reach without scrolling, however tall the card.
            for sel in ("#label-input", "#answer-btn"):
                box = page.locator(sel).bounding_box()
                assert box is not None
                assert 0 <= box["y"] <= size["height"] - box["height"], (what, sel, box)
        page.locator(".help summary").click()
        assert "r" in page.locator(".keys kbd").all_inner_texts()
        assert "revisit" in page.inner_text(".keys")


KITTI = REPO.parent / "shared" / "data" / "kitti_raw_2011_09_26_drive_0001" / "derived_object_crops"

# Counts the pixels of the viewer's canvas that differ from its background (#0b0c0f).
LIT_PIXELS = """() => {
  const c = document.querySelector('.viewer canvas');
  const copy = document.createElement('canvas');
  copy.width = c.width; copy.height = c.height;
  const g = copy.getContext('2d');
  g.drawImage(c, 0, 0);
  const px = g.getImageData(0, 0, c.width, c.height).data;
  let lit = 0, hash = 0;
  for (let i = 0; i < px.length; i += 4) {
    const d = Math.abs(px[i] - 11) + Math.abs(px[i + 1] - 12) + Math.abs(px[i + 2] - 15);
    if (d > 24) { lit += 1; hash = (hash * 31 + i) % 1000000007; }
  }
  return [lit, hash];
}"""


def _kitti_crop(name: str) -> dict[str, Any]:
    pts = np.fromfile(KITTI / name, dtype="<f4").reshape(-1, 4)
    return {
        "points_f32": base64.b64encode(pts.astype("<f4").tobytes()).decode(),
        "point_fields": 4,
        "ground_truth": name.split("_")[-1].removesuffix(".bin"),
        "source_ref": name,
    }


def test_the_3d_viewer_draws_a_kitti_crop(server: Server, open_page: Any) -> None:
    """A real KITTI LiDAR crop (340 points of a car) in the 3D viewer: pixels drawn with
    WebGL by three.js from /media/points; turning, zooming and larger points redraw it."""
    if not (KITTI / "index.csv").exists():
        pytest.skip(f"the KITTI crops are not here ({KITTI}); see ../shared/data/README.md")
    [car] = server.post("kitti3d", [_kitti_crop("0000000000_00_Car.bin")])
    page = open_page("alice").page
    page.goto("/?stream=kitti3d")
    assert shown_query(page) == car["query_id"]
    page.wait_for_selector(".viewer[data-state=drawn]", timeout=30_000)
    assert page.get_attribute(".viewer", "data-renderer") == "webgl"
    assert page.get_attribute(".viewer", "data-points") == "340"
    lit, first = page.evaluate(LIT_PIXELS)
    assert lit >= 300, f"only {lit} pixels drawn for 340 points"
    page.get_by_role("button", name="Larger points").click()
    page.get_by_role("button", name="Larger points").click()
    bigger, _ = page.evaluate(LIT_PIXELS)
    assert bigger > lit, (bigger, lit)
    box = page.locator(".viewer canvas").bounding_box()
    assert box is not None
    page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    page.mouse.down()
    page.mouse.move(box["x"] + box["width"] / 2 + 80, box["y"] + box["height"] / 2 + 20, steps=5)
    page.mouse.up()
    _, turned = page.evaluate(LIT_PIXELS)
    assert turned != first, "dragging turns the cloud"
    page.mouse.wheel(0, -600)
    zoomed, _ = page.evaluate(LIT_PIXELS)
    assert zoomed != bigger, "the wheel zooms"
    # The keyboard still labels: the viewer's buttons take no keys from the page.
    page.locator("#stage").focus()
    page.keyboard.press("/")
    page.keyboard.type("Car")
    page.keyboard.press("Enter")
    page.wait_for_selector("#outcome:has-text('Labelled 1 +')")


def test_split_a_mixed_cluster(server: Server, open_page: Any) -> None:
    """Select two members in the mosaic, label them otherwise in one action; the answer
    then labels the rest of the cluster, and the two keep their label."""
    server.post("split", clustered(10, ["plate"], seed=45))
    page = open_page("alice").page
    page.goto("/?stream=split")
    qid = shown_query(page)
    page.wait_for_load_state("networkidle")
    tiles = page.locator("#strip .sat-pick")
    n = tiles.count()
    assert n >= 2, "a cluster with satellites to split"
    k = min(2, n - 1)  # at least one satellite is left for the answer
    picked = [int(page.locator("#strip li.sat").nth(i).get_attribute("data-id")) for i in range(k)]
    for i in range(k):
        tiles.nth(i).click()
    assert tiles.nth(0).get_attribute("aria-pressed") == "true"
    page.wait_for_selector("#split-form:not([hidden])")
    what = "2 members" if k == 2 else "1 member"
    assert f"{what} selected" in page.inner_text("#split-count")
    page.fill("#split-input", "saucer")
    page.click("#split-btn")
    page.wait_for_selector(f"#outcome:has-text('Labelled {what} as saucer')")
    page.wait_for_selector("#split-form[hidden]", state="attached")
    assert shown_query(page) == qid, "the card stays for the rest of the cluster"
    for oid in picked:
        page.wait_for_selector(f"#strip li[data-id='{oid}'] .sat-caption:has-text('saucer')")
    page.locator("#stage").focus()
    page.keyboard.press("/")
    page.keyboard.type("plate")
    page.keyboard.press("Enter")
    page.wait_for_selector("#outcome:has-text('Labelled 1 +')")
    with server.user("alice") as api:
        q = api.get(f"/api/v1/queries/{qid}").json()
        assert q["answer"] == "plate"
        members = api.get(f"/api/v1/objects/{q['object_id']}/cluster").json()["data"]
        for m in members:
            want = ("saucer", "human") if m["id"] in picked else ("plate", None)
            assert m["label"] == want[0], m
            if want[1]:
                assert m["label_source"] == want[1]


def test_a_pre_annotated_object_says_a_label_import_suggested_it(
    server: Server, open_page: Any
) -> None:
    """An object pre-annotated by a label import: its card says where the guess comes
    from (not the learner), Enter confirms it; the next card's guess is the learner's."""
    server.post("pre", clustered(4, ["mug", "bowl"], seed=47))
    with server.user("alice") as api:
        pending = api.get("/api/v1/queries", params={"stream": "pre", "status": "pending"})
        top = pending.json()["data"][0]
        rows = f"object_id,label,kind\n{top['object_id']},car,suggestion\n"
        r = api.post("/api/v1/streams/pre/labels:import", content=rows.encode())
        assert r.status_code == 200, r.text
        assert r.json()["suggestions"] == 1
        page = open_page("alice").page
        page.goto("/?stream=pre")
        assert shown_query(page) == top["id"]
        note = page.locator("#suggestion-note")
        assert note.get_attribute("data-source") == "preannotation"
        text = note.inner_text()
        assert text.startswith("Pre-annotated as car by a label import, not by the learner")
        assert "most similar" not in text
        assert page.input_value("#label-input") == "car"
        page.keyboard.press("Enter")
        wait_for_other_query(page, top["id"])
        page.wait_for_selector("#outcome:has-text('as car')")
        q = api.get(f"/api/v1/queries/{top['id']}").json()
        assert (q["status"], q["answer"], q["answered_by"]) == ("answered", "car", "alice")
        # The next guess comes from that answer: the learner's, worded as such.
        page.wait_for_selector("#suggestion-note[data-source=learner]")
        assert page.inner_text("#suggestion-note").startswith("Suggested car")


def test_my_answers_survive_a_reload_and_undo_from_the_list(server: Server, open_page: Any) -> None:
    server.post("hist", clustered(4, ["fork", "knife", "spoon"], seed=46))
    page = open_page("bob").page
    page.goto("/?stream=hist")
    first = shown_query(page)
    _answer(page, "fork")
    second = wait_for_other_query(page, first)
    _answer(page, "knife")
    wait_for_other_query(page, second)
    page.wait_for_function("() => document.querySelectorAll('#mine li').length === 2")
    page.reload()
    shown_query(page)
    page.wait_for_function("() => document.querySelectorAll('#mine li').length === 2")
    texts = page.locator("#mine li .label-text").all_inner_texts()
    assert texts == ["knife", "fork"], "newest first, from the server"
    assert not page.is_disabled("#undo-btn"), "undo works after a reload"
    page.get_by_role("button", name=re.compile("^Undo fork")).click()
    page.wait_for_selector("#outcome:has-text('Undid fork')")
    assert shown_query(page) == first, "the undone query is back on screen"
    page.wait_for_selector("#mine li.state-undone")
    with server.user("bob") as api:
        assert api.get(f"/api/v1/queries/{first}").json()["status"] == "pending"
        assert api.get(f"/api/v1/queries/{second}").json()["answer"] == "knife"
    # Correct the other from the list.
    page.get_by_role("button", name=re.compile("^Correct knife")).click()
    page.get_by_label(re.compile("New label for object")).fill("spoon")
    page.get_by_label(re.compile("New label for object")).press("Enter")
    page.wait_for_selector("#outcome:has-text('Corrected object')")
    with server.user("bob") as api:
        q = api.get(f"/api/v1/queries/{second}").json()
        assert api.get(f"/api/v1/objects/{q['object_id']}").json()["label"] == "spoon"


def test_zz_screenshots_of_the_label_page(server: Server, open_page: Any) -> None:
    """The label page at 1280 × 800 and 768 × 1024, a card of feature vectors (a mixed
    cluster: one member relabelled) and a LiDAR card, into test-artifacts/screenshots/."""
    assert server.media_done.wait(180)
    made = server.post("shots", clustered(8, ["mug", "bowl"], seed=47))
    with server.user("alice") as api:
        api.post(f"/api/v1/objects/{made[2]['id']}/label", json={"label": "bowl"})
    lidar = "lidar"
    if (KITTI / "index.csv").exists():
        lidar = "kittishots"
        names = sorted(p.name for p in KITTI.glob("000000000[0-2]_*.bin"))
        server.post(lidar, [_kitti_crop(n) for n in names])
    for size, tag in ((SIZES[0], "desktop"), (SIZES[1], "tablet-portrait")):
        page = open_page("bob", viewport=size).page
        for stream, name in (("shots", "label-card"), (lidar, "label-lidar")):
            page.goto(f"/?stream={stream}")
            try:
                page.wait_for_selector("#stage[data-query-id]", timeout=30_000)
            except Exception:
                shot(page, f"{name}-{tag}-failed")
                raise
            page.wait_for_load_state("networkidle")
            if page.locator(".viewer").count():
                page.wait_for_selector(".viewer[data-state=drawn]", timeout=30_000)
            _no_sideways_scroll(page, f"{name} {tag}")
            shot(page, f"{name}-{tag}")
            shot(page, f"{name}-{tag}-full", full_page=True)

"""The review page: agree with a propagated label, correct another (pushed to a second
browser's cluster page), skip one, the agreement rate on the review page and the
dashboard; at 1280 × 800 and 768 × 1024 without sideways scrolling."""

from __future__ import annotations

from typing import Any

import pytest

from .conftest import DESKTOP, Server, clustered, shot
from .test_label_card import KITTI, LIT_PIXELS, _kitti_crop

TABLET = {"width": 768, "height": 1024}


def _answered(server: Server, stream: str, seed: int) -> None:
    """Two clusters (cup, plate) whose centers are answered: their satellites carry
    propagated labels, the review queue's."""
    objects = clustered(4, ["cup", "plate"], seed=seed)
    server.post(stream, objects)
    with server.user("alice") as api:
        queries = api.get("/api/v1/queries", params={"stream": stream}).json()["data"]
        assert queries, "clusters formed"
        for q in queries:
            o = api.get(f"/api/v1/objects/{q['object_id']}").json()
            r = api.post(f"/api/v1/queries/{q['id']}/answer", json={"label": o["ground_truth"]})
            r.raise_for_status()


def _shown(page: Any) -> tuple[int, str]:
    page.wait_for_selector("#stage[data-object-id][aria-busy='false']")
    return int(page.get_attribute("#stage", "data-object-id")), page.inner_text("#shown-label")


def _next_shown(page: Any, before: int) -> tuple[int, str]:
    page.wait_for_function(
        "(id) => { const s = document.querySelector('#stage');"
        " return s.dataset.objectId && s.dataset.objectId !== String(id)"
        " && s.getAttribute('aria-busy') === 'false'; }",
        arg=before,
    )
    return _shown(page)


def _no_sideways_scroll(page: Any) -> None:
    assert page.evaluate("document.documentElement.scrollWidth <= window.innerWidth")


def test_review_agree_correct_and_the_rate(server: Server, open_page: Any) -> None:
    stream = "review-a"
    _answered(server, stream, seed=31)
    page = open_page("alice").page
    page.goto(f"/review?stream={stream}")
    first, label = _shown(page)
    assert label in ("cup", "plate")
    assert page.get_attribute("#stage", "data-reason") == "uncertain"
    assert "propagated" in page.inner_text("#review-shown")
    assert page.locator("#views img").count() >= 1
    assert page.locator("#center-views img").count() == 1  # its center, to compare
    assert page.locator("nav a[href='/review'][aria-current='page']").count() == 1
    _no_sideways_scroll(page)
    shot(page, "review-1280x800")

    # Agree with the keyboard: the label becomes a human one.
    page.keyboard.press("a")
    page.wait_for_selector("#outcome:has-text('Agreed')")
    second, label2 = _next_shown(page, first)
    with server.user("alice") as api:
        got = api.get(f"/api/v1/objects/{first}").json()
    assert (got["label"], got["label_source"]) == (label, "human")
    page.wait_for_selector("#rate-overall:has-text('100 %')")
    assert "of 1" in page.inner_text("#rate-overall")

    # Bob watches the cluster of the next object; alice corrects its label there.
    with server.user("alice") as api:
        center = api.get(f"/api/v1/objects/{second}").json()["cluster"]
    bob = open_page("bob").page
    bob.goto(f"/clusters/{center}")
    bob.wait_for_selector(f"#object-{second}")
    bob.wait_for_selector("#live-state[data-state='live']")
    other = "plate" if label2 == "cup" else "cup"
    page.keyboard.press("c")
    page.keyboard.type(other)
    page.keyboard.press("Enter")
    page.wait_for_selector("#outcome:has-text('Corrected')")
    bob.wait_for_function(
        "([id, want]) => document.querySelector(`#object-${id} .member-label`)"
        ".textContent.trim() === want",
        arg=[second, other],
    )
    assert "human" in bob.inner_text(f"#object-{second} .member-source")
    third, _ = _next_shown(page, second)
    page.wait_for_selector("#rate-overall:has-text('50 %')")
    assert "of 2" in page.inner_text("#rate-overall")
    recent = page.inner_text("#recent")
    assert f"#{second}" in recent
    assert "corrected" in recent
    assert f"#{first}" in recent

    # Skip: no verdict counted, another label shown.
    page.get_by_role("button", name="Skip").click()
    page.wait_for_selector("#outcome:has-text('Skipped')")
    _next_shown(page, third)
    with server.user("alice") as api:
        stats = api.get("/api/v1/review/stats", params={"stream": stream}).json()["data"][0]
    assert (stats["overall"]["reviews"], stats["skipped"]) == (2, 1)

    # The dashboard: the stream's agreement rate with its number of reviews.
    page.goto(f"/dashboard?stream={stream}")
    page.wait_for_selector("#t-agreement:has-text('50 %')")
    assert "1 of 2 reviews agreed" in page.inner_text("#t-agreement-sub")
    _no_sideways_scroll(page)
    page.goto("/dashboard")
    page.wait_for_selector(f"#t-agreement-streams li:has-text('{stream}: 50 % of 2')")


def test_review_on_a_tablet(server: Server, open_page: Any) -> None:
    stream = "review-b"
    _answered(server, stream, seed=32)
    page = open_page("bob", viewport=TABLET).page
    page.goto(f"/review?stream={stream}")
    first, label = _shown(page)
    _no_sideways_scroll(page)
    assert page.get_by_role("button", name="Agree").is_visible()
    shot(page, "review-768x1024", full_page=True)
    # A key of the label set corrects to that label (the one shown agrees).
    keys = page.locator("#review-keys button")
    assert keys.count() == 2
    names = [keys.nth(i).get_attribute("data-label") for i in range(keys.count())]
    other = next(n for n in names if n != label)
    page.locator(f"#review-keys button[data-label='{other}']").click()
    page.wait_for_selector("#outcome:has-text('Corrected')")
    _next_shown(page, first)
    with server.user("bob") as api:
        got = api.get(f"/api/v1/objects/{first}").json()
    assert (got["label"], got["label_source"]) == (other, "human")
    _no_sideways_scroll(page)
    page.goto(f"/dashboard?stream={stream}")
    page.wait_for_selector("#t-agreement:has-text('0 %')")
    _no_sideways_scroll(page)
    shot(page, "dashboard-review-768x1024", full_page=True)


def test_review_with_nothing_to_review(server: Server, open_page: Any) -> None:
    server.post("review-c", clustered(2, ["lamp"], seed=33))  # nothing answered
    page = open_page("alice").page
    page.goto("/review?stream=review-c")
    page.wait_for_selector("#empty:not([hidden])")
    assert page.get_by_role("button", name="Agree").is_disabled()
    assert "–" in page.inner_text("#rate-overall")


def test_review_shows_a_kitti_crop_in_the_3d_viewer(server: Server, open_page: Any) -> None:
    """A car tracked over six KITTI frames: the answered center propagates to the other
    frames, and the review card draws the one under review with the label page's viewer."""
    if not (KITTI / "index.csv").exists():
        pytest.skip(f"the KITTI crops are not here ({KITTI}); see ../shared/data/README.md")
    stream = "review-kitti"
    server.post(stream, [_kitti_crop(f"000000000{i}_00_Car.bin") for i in range(6)])
    with server.user("alice") as api:
        for q in api.get("/api/v1/queries", params={"stream": stream}).json()["data"]:
            api.post(f"/api/v1/queries/{q['id']}/answer", json={"label": "Car"}).raise_for_status()
        item = api.get("/api/v1/review/next", params={"stream": stream}).json()["item"]
    assert item is not None, "a frame carries a propagated label"
    for size in (DESKTOP, TABLET):
        page = open_page("alice", viewport=size).page
        page.goto(f"/review?stream={stream}")
        oid, label = _shown(page)
        assert (oid, label) == (item["object"]["id"], "Car")
        page.wait_for_selector("#views .viewer[data-state=drawn]", timeout=30_000)
        assert page.get_attribute(".viewer", "data-points") == str(item["object"]["points"])
        lit, _ = page.evaluate(LIT_PIXELS)
        assert lit >= 100, f"only {lit} pixels drawn"
        assert page.locator("#views img").count() == 3  # top, side, front
        _no_sideways_scroll(page)
        agree = page.locator("#agree-btn").bounding_box()
        assert agree is not None
        assert agree["y"] + agree["height"] <= size["height"], ("agree out of reach", size, agree)
        shot(page, f"review-kitti-{size['width']}x{size['height']}")

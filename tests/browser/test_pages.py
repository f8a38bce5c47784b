"""Clusters, dashboard, admin and the server-rendered views, against what the API reports."""

from __future__ import annotations

import io
import re
from typing import Any

import numpy as np
import pytest
from PIL import Image
from sklearn.metrics import v_measure_score

from .conftest import PASSWORD, TABLET, Server, clustered, shot


def _all_objects(api: Any) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []
    after = 0
    while True:
        page = api.get("/api/v1/objects", params={"after": after, "limit": 1000}).json()["data"]
        out += page
        if len(page) < 1000:
            return out
        after = page[-1]["id"]


def _media(server: Server) -> dict[str, Any]:
    assert server.media_done.wait(180), "the RGB-D and LiDAR objects were never stored"
    assert "error" not in server.media, server.media.get("error")
    return server.media


def test_relabel_a_cluster_and_one_of_its_objects(server: Server, open_page: Any) -> None:
    server.post("rl", clustered(6, ["cup", "saucer"], seed=11))
    w = open_page("alice")
    page = w.page
    page.goto("/clusters?stream=rl")
    rows = page.locator("table.clusters-table tbody tr")
    assert rows.count() >= 1
    sizes = [int(t) for t in page.locator("tbody td.num").all_inner_texts()]
    assert sizes == sorted(sizes, reverse=True), "largest first"
    center = int(rows.first.get_attribute("data-id") or 0)
    rows.first.get_by_role("link", name="Open").click()
    page.wait_for_url(f"**/clusters/{center}")

    with server.user("alice") as api:
        members = api.get(f"/api/v1/objects/{center}/cluster").json()["data"]
        assert page.inner_text("#cluster-size") == str(len(members))
        page.get_by_label("Label the whole cluster").fill("cup")
        page.get_by_role("button", name="Relabel cluster").click()
        page.wait_for_selector("#outcome:has-text('Relabelled the cluster')")
        n_sat = len(members) - 1
        assert f"1 + {n_sat} satellite" in page.inner_text("#outcome")
        members = api.get(f"/api/v1/objects/{center}/cluster").json()["data"]
        assert members[0]["id"] == center
        assert (members[0]["label"], members[0]["label_source"]) == ("cup", "human")
        assert {(m["label"], m["label_source"]) for m in members[1:]} <= {("cup", "propagated")}
        page.wait_for_function("() => document.querySelector('#count-human').textContent === '1'")

        assert n_sat > 0, "the fixture stream must give the largest cluster satellites"
        one = members[1]["id"]
        item = page.locator(f"#object-{one}")
        # The propagated label reached the satellites on the page too (live event).
        item.locator(".badge.src-propagated").wait_for()
        item.get_by_role("button", name=f"Relabel object {one}").click()
        page.get_by_label(f"New label for object {one}").fill("saucer")
        page.get_by_label(f"New label for object {one}").press("Enter")
        item.locator(".badge.src-human").wait_for()
        got = api.get(f"/api/v1/objects/{one}").json()
        assert (got["label"], got["label_source"]) == ("saucer", "human")
        assert api.get(f"/api/v1/objects/{center}").json()["label"] == "cup"
        shot(page, "cluster")

        # Removing the correction hands the satellite back to its center's label.
        item.get_by_role("button", name=f"Remove the human label of object {one}").click()
        item.locator(".badge.src-propagated").wait_for()
        got = api.get(f"/api/v1/objects/{one}").json()
        assert (got["label"], got["label_source"]) == ("cup", "propagated")

    # The list filters by label source.
    page.goto("/clusters?stream=rl")
    page.get_by_label("Label", exact=True).select_option("human")
    page.wait_for_url(re.compile(r".*label_source=human.*"))
    ids = [int(r.get_attribute("data-id") or 0) for r in page.locator("tbody tr").all()]
    assert center in ids
    assert page.locator("tbody .cell-label .badge.src-pending").count() == 0


def test_dashboard_shows_what_the_api_counts(server: Server, open_page: Any) -> None:
    _media(server)
    with server.user("alice") as api:
        stats = api.get("/api/v1/stats").json()
        timeline = api.get("/api/v1/metrics/timeline").json()
        objects = _all_objects(api)
    now = timeline["now"]
    # The replayed history ends where the store is.
    assert now["total_objects"] == stats["objects"] == len(objects)
    assert now["labels"] == stats["labels"]
    assert now["clusters"] == stats["clusters"]
    assert now["pending"] == stats["queries"]["pending"]
    assert sum(b["objects"] for b in timeline["buckets"]) == stats["objects"]
    assert sum(b["asked"] for b in timeline["buckets"]) == stats["queries"]["asked"]
    truth = [o for o in objects if o["ground_truth"] is not None]
    assert now["ground_truth"] == len(truth)
    accuracy = sum(o["label"] == o["ground_truth"] for o in truth) / len(truth)
    assert now["accuracy"] == pytest.approx(accuracy)
    vm = v_measure_score([o["ground_truth"] for o in truth], [o["cluster"] for o in truth])
    assert now["v_measure"] == pytest.approx(vm)

    page = open_page("alice").page
    page.goto("/dashboard")
    page.wait_for_selector("#updated:has-text('Updated')")
    assert page.inner_text("#t-objects") == str(stats["objects"])
    assert page.inner_text("#t-pending") == str(stats["queries"]["pending"])
    assert page.inner_text("#t-asked") == str(stats["queries"]["asked"])
    shown = float(page.inner_text("#t-accuracy").rstrip("%"))
    assert shown == pytest.approx(accuracy * 100, abs=0.051)
    assert page.locator(".chart svg[role=img]").count() == 6
    assert page.locator("#chart-quality").is_visible()
    label = page.get_attribute("#chart-queries svg", "aria-label") or ""
    assert f"{stats['queries']['asked']} asked" in label

    # It follows the stream live: a new object shows up without a reload.
    server.post("dash", clustered(1, ["lamp"], seed=12))
    page.wait_for_function(
        "n => document.querySelector('#t-objects').textContent === String(n)",
        arg=stats["objects"] + 1,
    )
    shot(page, "dashboard", full_page=True)


def _png(resp: Any) -> Image.Image:
    assert resp.status_code == 200, resp.text
    assert resp.headers["content-type"] == "image/png"
    return Image.open(io.BytesIO(resp.content))


def _opaque_box(img: Image.Image) -> tuple[int, int]:
    alpha = np.asarray(img.convert("RGBA"))[..., 3] > 0
    rows, cols = np.nonzero(alpha)
    return int(cols.max() - cols.min() + 1), int(rows.max() - rows.min() + 1)


def test_pictures_of_rgbd_and_lidar_objects(server: Server, open_page: Any) -> None:
    media = _media(server)
    rgbd, pts = media["rgbd"]["id"], media["points"]["id"]
    with server.user("alice") as api:
        depth = _png(api.get(f"/api/v1/objects/{rgbd}/views/depth.png"))
        assert depth.size == (48, 48)
        px = np.asarray(depth.convert("RGBA")).astype(int)
        assert px[0, 0, 3] == 0, "no reading is transparent"
        near, far = px[24, 24, :3].sum(), px[45, 45, :3].sum()
        assert near > far, "the disc in front is brighter than the wall behind"
        assert _png(api.get(f"/api/v1/objects/{rgbd}/views/preview.png")).size == (48, 48)

        # A box 4 m long (x), 1.8 m wide (y), 1.5 m high (z), seen from three sides.
        w, h = _opaque_box(_png(api.get(f"/api/v1/objects/{pts}/views/top.png")))
        assert h > 1.8 * w  # forward is up: 4 m tall, 1.8 m wide
        w, h = _opaque_box(_png(api.get(f"/api/v1/objects/{pts}/views/side.png")))
        assert w > 2 * h  # 4 m wide, 1.5 m tall
        w, h = _opaque_box(_png(api.get(f"/api/v1/objects/{pts}/views/front.png")))
        assert 1.0 < w / h < 1.5  # 1.8 m wide, 1.5 m tall
        assert api.get(f"/api/v1/objects/{rgbd}/views/top.png").status_code == 404
        assert api.get(f"/api/v1/objects/{pts}/views/depth.png").status_code == 404

    page = open_page("alice").page
    page.goto("/?stream=lidar")
    page.wait_for_selector("#stage[data-query-id]")
    for view in ("top", "side", "front"):
        img = page.locator(f".view-{view} img")
        img.wait_for()
        assert img.evaluate("i => i.complete && i.naturalWidth") == 240
    size = re.search(
        r"size \(x × y × z\) ([\d.]+) × ([\d.]+) × ([\d.]+) m", page.inner_text("#views")
    )
    assert size is not None
    assert [float(v) for v in size.groups()] == pytest.approx([4.0, 1.8, 1.5], abs=0.1)
    shot(page, "label-lidar")
    page.goto("/?stream=rgbd")
    page.wait_for_selector("#stage[data-query-id]")
    for view in ("rgb", "depth"):
        img = page.locator(f".view-{view} img")
        img.wait_for()
        assert img.evaluate("i => i.complete && i.naturalWidth") == 48
        assert img.get_attribute("alt")
    shot(page, "label-rgbd")


def test_admin_manages_accounts_and_robot_keys(server: Server, open_page: Any) -> None:
    page = open_page("root").page
    page.goto("/admin")
    page.get_by_label("User name").fill("carol")
    page.get_by_label("Password (at least 8 characters)").fill("carol-password")
    page.get_by_role("button", name="Create account").click()
    page.wait_for_selector("#users-body tr:has-text('carol')")
    with server.user("root") as api:
        users = {u["name"]: u for u in api.get("/api/v1/users").json()["data"]}
        assert (users["carol"]["role"], users["carol"]["disabled"]) == ("supervisor", False)

        page.get_by_label("Robot name").fill("robot-2")
        page.get_by_role("button", name="Create key").click()
        page.wait_for_selector("#new-key:not([hidden])")
        key = page.inner_text("#new-key-value").strip()
        assert key.startswith("oscl_")
        obj = {"features": [1.0] * 16, "stream": "admin"}
        with server.robot() as robot:
            robot.headers["X-API-Key"] = key
            assert robot.post("/api/v1/objects", json=obj).status_code == 201

            revoke = page.get_by_role("button", name="Revoke key robot-2")
            revoke.click()
            revoke.click()  # the second press confirms
            page.wait_for_selector("#keys-body tr:has-text('robot-2') .badge.off")
            keys = {k["name"]: k for k in api.get("/api/v1/keys").json()["data"]}
            assert keys["robot-2"]["revoked_at"] is not None
            assert robot.post("/api/v1/objects", json=obj).status_code == 401

        disable = page.get_by_role("button", name="Disable carol")
        disable.click()
        disable.click()
        page.wait_for_selector("#users-body tr:has-text('carol') .badge.off")
        users = {u["name"]: u for u in api.get("/api/v1/users").json()["data"]}
        assert users["carol"]["disabled"] is True
    shot(page, "admin")

    alice = open_page("alice").page
    assert alice.request.get("/admin").status == 403, "admins only"


def _no_sideways_scroll(page: Any) -> None:
    assert page.evaluate("document.scrollingElement.scrollWidth <= window.innerWidth")


def _in_view(page: Any, selector: str) -> None:
    box = page.locator(selector).bounding_box()
    vp = page.viewport_size
    assert box is not None, selector
    assert box["x"] >= 0
    assert box["y"] >= 0
    assert box["x"] + box["width"] <= vp["width"]
    assert box["y"] + box["height"] <= vp["height"], selector


def test_usable_at_1280x800_and_on_a_tablet(server: Server, open_page: Any) -> None:
    server.post("fit", clustered(4, ["mug", "bowl"], seed=13))
    for viewport, name in ((None, "desktop"), (TABLET, "tablet")):
        page = open_page("bob", viewport=viewport).page
        page.goto("/?stream=fit")
        page.wait_for_selector("#stage[data-query-id]")
        _no_sideways_scroll(page)
        for sel in ("#label-input", "#answer-btn", "#skip-btn", ".views .view:first-child img"):
            _in_view(page, sel)
        # Every control is named for assistive technology.
        unnamed = page.evaluate(
            """() => [...document.querySelectorAll('button, input, select, a[href]')]
                .filter(e => e.offsetParent !== null)
                .filter(e => !(e.getAttribute('aria-label') || e.labels?.length
                               || e.textContent.trim() || e.getAttribute('title')))
                .map(e => e.outerHTML.slice(0, 80))"""
        )
        assert unnamed == []
        if name == "tablet":
            shot(page, "label-tablet")
            for path in ("/clusters", "/dashboard"):
                page.goto(path)
                page.wait_for_load_state("networkidle")
                _no_sideways_scroll(page)
            shot(page, "dashboard-tablet", full_page=True)


@pytest.mark.parametrize(
    "viewport",
    [{"width": 1280, "height": 800}, {"width": 768, "height": 1024}],
    ids=["1280x800", "768x1024"],
)
def test_no_page_scrolls_sideways_and_admin_keeps_its_buttons(
    server: Server, open_page: Any, viewport: dict[str, int]
) -> None:
    size = f"{viewport['width']}x{viewport['height']}"
    stream = f"wide{viewport['width']}"
    server.post(stream, clustered(4, ["mug", "bowl"], seed=14))
    name = f"dora{viewport['width']}"
    with server.user("root") as api:
        body = {"name": name, "role": "supervisor", "password": PASSWORD}
        assert api.post("/api/v1/users", json=body).status_code == 201
        assert api.post("/api/v1/keys", json={"name": f"arm{viewport['width']}"}).status_code == 201
        clusters = api.get("/api/v1/clusters", params={"stream": stream}).json()["data"]
        center = max(clusters, key=lambda c: c["size"])["id"]
        # A history line on the cluster page, whose time is shown for people.
        relabel = api.post(f"/api/v1/objects/{center}/label", json={"label": "mug"})
        assert relabel.status_code == 200, relabel.text

    def fits(page: Any, what: str) -> None:
        extra = page.evaluate("document.documentElement.scrollWidth - window.innerWidth")
        assert extra <= 0, f"{what} at {size} scrolls sideways by {extra} px"

    anonymous = open_page(viewport=viewport).page
    anonymous.goto("/login")
    anonymous.get_by_role("button", name="Sign in").wait_for()
    fits(anonymous, "/login")
    shot(anonymous, f"login-{size}")

    page = open_page("root", viewport=viewport).page
    for path, ready, shot_name in (
        ("/admin", "#users-body", "admin"),
        (f"/clusters?stream={stream}", "table.clusters-table tbody tr", "clusters"),
        (f"/clusters/{center}", "#members .member", "cluster"),
        ("/dashboard", "#updated:has-text('Updated')", "dashboard"),
    ):
        page.goto(path)
        page.wait_for_selector(ready)
        page.wait_for_load_state("networkidle")
        fits(page, path)
        if path.startswith("/clusters/"):
            when = page.locator(".history time").first
            page.wait_for_function(
                "t => t.title.endsWith('Z')", arg=when.element_handle()
            )  # rewritten in the browser's time zone, the UTC instant in the title
            text = when.inner_text()
            assert re.search(r"\d{4}", text), text
            assert not re.search(r"\d\.\d|T\d\d:|\+00:00", text), f"a raw timestamp: {text}"
        if path == "/admin":
            # Below 900 px the clusters table hides its stream column; /admin keeps its actions.
            for button in (f"Disable {name}", f"Revoke key arm{viewport['width']}"):
                b = page.get_by_role("button", name=button)
                assert b.is_visible(), f"{button} is hidden at {size}"
                box = b.bounding_box()
                assert box is not None
                assert box["x"] >= 0
                assert box["x"] + box["width"] <= viewport["width"], f"{button} is off-screen"
        shot(page, f"{shot_name}-{size}", full_page=True)

"""The dashboard's stream selector: one stream's tiles and plots, live, and its export."""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any

from .conftest import Server, clustered, shot


def test_the_dashboard_shows_one_stream_and_follows_it_live(
    server: Server, open_page: Any, tmp_path: Path
) -> None:
    server.post("dash-a", clustered(4, ["cup", "plate"], seed=21))
    server.post("dash-b", clustered(3, ["lamp"], seed=22))
    with server.user("alice") as api:
        b_stats = api.get("/api/v1/stats", params={"stream": "dash-b"}).json()
        everything = api.get("/api/v1/stats").json()
    assert b_stats["objects"] == 3
    assert everything["objects"] > 3

    w = open_page("alice")
    page = w.page
    page.goto("/dashboard")
    page.wait_for_selector("#updated:has-text('Updated')")
    assert int(page.inner_text("#t-objects")) >= everything["objects"]
    page.select_option("#stream-select", "dash-b")
    page.wait_for_url("**/dashboard?stream=dash-b")
    page.wait_for_selector("#updated:has-text('Updated')")
    assert page.inner_text("#t-objects") == "3"
    assert page.inner_text("#t-asked") == str(b_stats["queries"]["asked"])
    label = page.get_attribute("#chart-queries svg", "aria-label") or ""
    assert f"{b_stats['queries']['asked']} asked" in label
    assert page.evaluate("document.documentElement.scrollWidth <= window.innerWidth")

    # Another stream's object changes nothing here; one of this stream shows up live.
    server.post("dash-a", clustered(1, ["cup"], seed=23))
    server.post("dash-b", clustered(1, ["lamp"], seed=24))
    page.wait_for_function("() => document.querySelector('#t-objects').textContent === '4'")
    shot(page, "dashboard-one-stream-1280x800", full_page=True)

    # Its labels, as a download.
    with page.expect_download() as info:
        page.get_by_role("link", name="CSV").click()
    path = tmp_path / "dash-b.csv"
    info.value.save_as(path)
    rows = list(csv.DictReader(io.StringIO(path.read_text())))
    assert len(rows) == 4
    assert {r["stream"] for r in rows} == {"dash-b"}


def test_the_stream_selector_fits_a_tablet(server: Server, open_page: Any) -> None:
    server.post("dash-a", clustered(1, ["cup"], seed=25))
    server.post("dash-b", clustered(1, ["lamp"], seed=26))
    page = open_page("alice", viewport={"width": 768, "height": 1024}).page
    page.goto("/dashboard?stream=dash-a")
    page.wait_for_selector("#updated:has-text('Updated')")
    assert page.locator("#stream-select").is_visible()
    assert page.evaluate("document.documentElement.scrollWidth <= window.innerWidth")
    shot(page, "dashboard-one-stream-768x1024", full_page=True)

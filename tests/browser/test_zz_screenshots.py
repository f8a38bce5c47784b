"""A screenshot of every page, after the other tests (the file sorts last): CI keeps them.

They land in ``test-artifacts/screenshots/`` at 1280 × 800 and, for the pages a
supervisor uses most, at a tablet's 820 × 1180.
"""

from __future__ import annotations

from typing import Any

from .conftest import PASSWORD, TABLET, Server, clustered, shot


def test_screenshots_of_every_page(server: Server, open_page: Any) -> None:
    server.post("gallery", clustered(8, ["mug", "bowl", "cap", "can"], seed=21))
    w = open_page()
    page = w.page
    page.goto("/login")
    page.get_by_label("User name").fill("alice")
    shot(page, "login")
    page.get_by_label("Password").fill(PASSWORD)
    page.get_by_role("button", name="Sign in").click()
    page.wait_for_url("**/")

    page.goto("/?stream=gallery")
    page.wait_for_selector("#stage[data-query-id]")
    page.keyboard.press("/")
    page.keyboard.type("mug")
    page.keyboard.press("Enter")
    page.wait_for_selector("#outcome:has-text('Labelled 1 +')")
    page.wait_for_load_state("networkidle")
    shot(page, "label")
    page.keyboard.press("/")
    page.keyboard.type("m")
    page.wait_for_selector("#label-options:not([hidden])")
    shot(page, "label-typeahead")
    page.keyboard.press("Escape")

    page.goto("/clusters?stream=gallery")
    page.wait_for_load_state("networkidle")
    shot(page, "clusters")
    page.locator("tbody tr").first.get_by_role("link", name="Open").click()
    page.wait_for_load_state("networkidle")
    shot(page, "cluster", full_page=True)

    page.goto("/dashboard")
    page.wait_for_selector("#updated:has-text('Updated')")
    shot(page, "dashboard", full_page=True)

    admin = open_page("root").page
    admin.goto("/admin")
    admin.wait_for_load_state("networkidle")
    shot(admin, "admin")

    tablet = open_page("bob", viewport=TABLET).page
    tablet.goto("/?stream=gallery")
    tablet.wait_for_selector("#stage[data-query-id]")
    tablet.wait_for_load_state("networkidle")
    shot(tablet, "label-tablet")
    tablet.goto("/clusters")
    tablet.wait_for_load_state("networkidle")
    shot(tablet, "clusters-tablet")

"""A screenshot of every page, after the other tests (the file sorts last): CI keeps them.

They land in ``test-artifacts/screenshots/`` at 1280 × 800 and, for the pages a
supervisor uses most, at a tablet's 820 × 1180. Each is checked as it is taken: the
page does not scroll sideways at that width, and the file is a PNG of the viewport's
size (a full-page one at least as tall) that shows more than a blank page.
"""

from __future__ import annotations

from typing import Any

from PIL import Image

from .conftest import PASSWORD, SCREENSHOTS, TABLET, Server, clustered, shot

SHOTS = (
    "login",
    "label",
    "label-typeahead",
    "clusters",
    "cluster",
    "dashboard",
    "review",
    "admin",
    "label-tablet",
    "clusters-tablet",
    "review-tablet",
)


def _shoot(page: Any, name: str, full_page: bool = False) -> None:
    overflow = page.evaluate("document.documentElement.scrollWidth - window.innerWidth")
    assert overflow <= 0, f"{name}: the page scrolls sideways by {overflow} px"
    shot(page, name, full_page=full_page)
    viewport = page.viewport_size
    with Image.open(SCREENSHOTS / f"{name}.png") as im:
        assert im.format == "PNG", name
        width, height = im.size
        assert width == viewport["width"], (name, im.size, viewport)
        if full_page:
            assert height >= viewport["height"], (name, im.size, viewport)
        else:
            assert height == viewport["height"], (name, im.size, viewport)
        colours = im.convert("RGB").getcolors(maxcolors=width * height)
    assert colours is not None
    # A blank or half-drawn page is a few flat colours; text and pictures are many (the
    # sparsest page, the sign-in form, had ~800 colours, its background 86 % of it).
    assert len(colours) >= 64, f"{name}: only {len(colours)} colours"
    assert max(n for n, _ in colours) < 0.95 * width * height, f"{name}: one colour fills it"


def test_screenshots_of_every_page(server: Server, open_page: Any) -> None:
    server.post("gallery", clustered(8, ["mug", "bowl", "cap", "can"], seed=21))
    w = open_page()
    page = w.page
    page.goto("/login")
    page.get_by_label("User name").fill("alice")
    _shoot(page, "login")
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
    _shoot(page, "label")
    page.keyboard.press("/")
    page.keyboard.type("m")
    page.wait_for_selector("#label-options:not([hidden])")
    _shoot(page, "label-typeahead")
    page.keyboard.press("Escape")

    page.goto("/clusters?stream=gallery")
    page.wait_for_load_state("networkidle")
    _shoot(page, "clusters")
    page.locator("tbody tr").first.get_by_role("link", name="Open").click()
    page.wait_for_load_state("networkidle")
    _shoot(page, "cluster", full_page=True)

    page.goto("/dashboard")
    page.wait_for_selector("#updated:has-text('Updated')")
    _shoot(page, "dashboard", full_page=True)

    page.goto("/review?stream=gallery")  # the answer above propagated labels to review
    page.wait_for_selector("#stage[data-object-id][aria-busy='false']")
    page.wait_for_load_state("networkidle")
    _shoot(page, "review")

    admin = open_page("root").page
    admin.goto("/admin")
    admin.wait_for_load_state("networkidle")
    _shoot(admin, "admin")

    tablet = open_page("bob", viewport=TABLET).page
    tablet.goto("/?stream=gallery")
    tablet.wait_for_selector("#stage[data-query-id]")
    tablet.wait_for_load_state("networkidle")
    _shoot(tablet, "label-tablet")
    tablet.goto("/clusters")
    tablet.wait_for_load_state("networkidle")
    _shoot(tablet, "clusters-tablet")
    tablet.goto("/review?stream=gallery")
    tablet.wait_for_selector("#stage[data-object-id][aria-busy='false']")
    tablet.wait_for_load_state("networkidle")
    _shoot(tablet, "review-tablet", full_page=True)
    assert {p.stem for p in SCREENSHOTS.glob("*.png")} >= set(SHOTS)

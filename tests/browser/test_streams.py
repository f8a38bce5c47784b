"""The /streams page (admins): list with counts, create with a label set, edit keys and
aliases, archive; a merge made in one browser reaches a second one, and the label page."""

from __future__ import annotations

from typing import Any

import pytest

from .conftest import DESKTOP, Server, clustered, shot

TABLET_PORTRAIT = {"width": 768, "height": 1024}


def _no_sideways_scroll(page: Any, name: str) -> None:
    extra = page.evaluate("document.documentElement.scrollWidth - window.innerWidth")
    assert extra <= 0, f"{name}: the page scrolls sideways by {extra} px"


def _answer_all(server: Server, stream: str, names: dict[str, str]) -> None:
    """Answer every query of ``stream`` over the API: each center's true class, renamed."""
    with server.user("alice") as api:
        while True:
            r = api.post("/api/v1/queries/next", params={"stream": stream})
            if r.status_code == 204:
                return
            q = r.json()
            truth = api.get(f"/api/v1/objects/{q['object_id']}").json()["ground_truth"]
            a = api.post(f"/api/v1/queries/{q['id']}/answer", json={"label": names[truth]})
            assert a.status_code == 200, a.text


@pytest.mark.parametrize(
    ("viewport", "size"), [(DESKTOP, "1280x800"), (TABLET_PORTRAIT, "768x1024")]
)
def test_an_admin_creates_a_stream_with_a_label_set_edits_it_and_archives_it(
    server: Server, open_page: Any, viewport: dict[str, int], size: str
) -> None:
    listed = f"sp-{size}"
    server.post(listed, clustered(3, ["cup", "plate"], seed=21))
    _answer_all(server, listed, {"cup": "Cup", "plate": "plate"})
    w = open_page("root", viewport=viewport)
    page = w.page
    page.goto("/streams")
    row = page.locator(f"#streams-body tr[data-name='{listed}']")
    row.wait_for()
    cells = row.locator("td").all_inner_texts()
    assert cells[2] == "6"  # objects
    assert cells[5] == "2"  # labels in its set, grown from the answers
    _no_sideways_scroll(page, f"/streams {size}")

    new = f"sn-{size}"
    page.get_by_label("Name", exact=True).fill(new)
    page.get_by_label("Learner").select_option("active")
    page.get_by_label("Budget (active: share of objects asked, 0–1)").fill("0.2")
    page.get_by_label("Labels, one per line (aliases after commas)").fill(
        "Car, auto\nTram\nCyclist, bike"
    )
    page.get_by_role("button", name="Create stream").click()
    page.wait_for_selector(f"#outcome:has-text('Stream {new} created.')")
    page.wait_for_selector("#editor-stream:has-text('" + new + "')")
    names = page.locator("#labels-body .label-name")
    assert [names.nth(i).input_value() for i in range(names.count())] == ["Car", "Tram", "Cyclist"]
    keys = page.locator("#labels-body .label-key")
    assert [keys.nth(i).input_value() for i in range(keys.count())] == ["1", "2", "3"]
    assert page.get_by_label("Aliases of Car").input_value() == "auto"

    # Edit: Tram onto key 9 with an alias, a new label, a colour; saved as one set.
    page.get_by_label("Key of Tram").select_option("9")
    page.get_by_label("Aliases of Tram").fill("streetcar, TRAMWAY")
    page.get_by_label("Colour of Car").fill("#d62728")
    page.get_by_role("button", name="Add label").click()
    page.get_by_label("Name of the new label").fill("Van")
    page.get_by_role("button", name="Save labels").click()
    page.wait_for_selector(f"#outcome:has-text('Labels of {new} saved.')")
    page.get_by_label("Budget (share of objects asked)").fill("0.25")
    page.get_by_role("button", name="Set budget").click()
    page.wait_for_selector(f"#outcome:has-text('Stream {new} now asks about 25 %')")
    with server.user("root") as api:
        s = api.get(f"/api/v1/streams/{new}").json()
    assert (s["learner"], s["budget"]) == ("active", 0.25)
    got = [(d["name"], d["aliases"], d["key"]) for d in s["label_set"]["labels"]]
    assert got == [
        ("Car", ["auto"], 1),
        ("Tram", ["streetcar", "TRAMWAY"], 9),
        ("Cyclist", ["bike"], 3),
        ("Van", [], None),
    ]
    assert s["label_set"]["labels"][0]["colour"] == "#d62728"
    # A refusal is said in words, and the editor keeps what was typed.
    page.get_by_label("Name of Van").fill("auto")
    page.get_by_role("button", name="Save labels").click()
    page.wait_for_selector("#outcome:has-text('Not saved')")
    assert "names both" in page.inner_text("#outcome")
    # (Chromium logs the refused request; the page handled it.)
    w.errors[:] = [e for e in w.errors if not ("422" in e and "/labels" in e)]
    _no_sideways_scroll(page, f"/streams editor {size}")
    shot(page, f"streams-{size}", full_page=True)

    # Archive (asks twice): hidden from the list, refuses objects, comes back.
    page.get_by_role("button", name=f"Archive stream {new}").click()
    page.get_by_role("button", name="Confirm archive").click()
    page.wait_for_selector(f"#outcome:has-text('Stream {new} archived')")
    with server.robot() as robot:
        r = robot.post("/api/v1/objects", json={"features": [1.0] * 16, "stream": new})
        assert r.status_code == 409
        assert "archived" in r.json()["detail"]
    page.goto("/streams")
    page.locator(f"#streams-body tr[data-name='{listed}']").wait_for()
    assert page.locator(f"#streams-body tr[data-name='{new}']").count() == 0
    page.get_by_label("Show archived streams").check()
    page.locator(f"#streams-body tr[data-name='{new}'] .badge:has-text('archived')").wait_for()
    page.locator(f"#streams-body tr[data-name='{new}'] .stream-link").click()
    page.get_by_role("button", name=f"Un-archive stream {new}").click()
    page.wait_for_selector(f"#outcome:has-text('Stream {new} un-archived')")
    with server.robot() as robot:
        r = robot.post("/api/v1/objects", json={"features": [1.0] * 16, "stream": new})
        assert r.status_code == 201, r.text


def test_a_label_merge_reaches_a_second_browser_and_the_label_page(
    server: Server, open_page: Any
) -> None:
    stream = "merge-live"
    server.post(stream, clustered(4, ["car", "tram", "van"], seed=22))
    _answer_all(server, stream, {"car": "Car", "tram": "tram", "van": "van"})
    a = open_page("root").page
    b = open_page("root", viewport=TABLET_PORTRAIT).page
    c = open_page("alice").page
    for p in (a, b):
        p.goto(f"/streams?stream={stream}")
        p.wait_for_selector("#labels-body .label-name")
    c.goto(f"/?stream={stream}")
    c.wait_for_selector("#shortcuts .shortcut:has-text('tram')")
    assert b.locator("#labels-body .label-name").count() == 3

    a.get_by_label("Label", exact=True).select_option("tram")
    a.get_by_label("New name, or the label to merge into").fill("car")
    a.get_by_role("button", name="Merge into").click()
    a.get_by_role("button", name="Confirm merge").click()
    a.wait_for_selector("#outcome:has-text('Merged tram into car')")

    # The second browser shows the new set and says what happened, without a reload.
    b.wait_for_function("() => document.querySelectorAll('#labels-body .label-name').length === 2")
    assert "merged elsewhere (tram → Car)" in b.inner_text("#outcome")
    assert b.get_by_label("Aliases of Car").input_value() == "tram"
    # The supervisor's label page drops the merged label from its shortcuts.
    c.wait_for_function(
        "() => ![...document.querySelectorAll('#shortcuts .shortcut')]"
        ".some((s) => s.textContent.includes('tram'))"
    )
    with server.user("alice") as api:
        objs = api.get("/api/v1/objects", params={"stream": stream, "limit": 100}).json()["data"]
        label_set = api.get(f"/api/v1/streams/{stream}").json()["label_set"]
    assert {o["label"] for o in objs if o["ground_truth"] in ("car", "tram")} == {"Car"}
    # The label page puts each label of the set on the set's own key, in its colour
    # (not on the key its frequency would give it).
    for d in label_set["labels"]:
        button = c.locator(f"#shortcuts .shortcut[data-slot='{d['key']}']")
        button.wait_for()
        assert button.locator(".label-text").inner_text() == d["name"]
        colour = button.evaluate("(b) => getComputedStyle(b).borderLeftColor")
        r, g, b_ = (int(d["colour"][i : i + 2], 16) for i in (1, 3, 5))
        assert colour == f"rgb({r}, {g}, {b_})"
    shot(b, "streams-merged-second-browser-768x1024", full_page=True)

"""The labelling page, driven with the keyboard, checked against what the API then reports."""

from __future__ import annotations

import json
import re
import time
from typing import Any

from .conftest import Server, clustered, login, shot

STAGE = "#stage[data-query-id]"


def shown_query(page: Any) -> int:
    page.wait_for_selector(STAGE)
    return int(page.get_attribute("#stage", "data-query-id"))


def wait_answered(page: Any, n: int) -> None:
    """Until the page counts ``n`` answers saved (the display moves on before that)."""
    page.wait_for_function(
        "n => document.querySelector('#session-count').textContent === String(n)", arg=n
    )


def wait_for_other_query(page: Any, old: int) -> int:
    page.wait_for_function(
        "old => { const v = document.querySelector('#stage').dataset.queryId;"
        " return v !== undefined && Number(v) !== old; }",
        arg=old,
    )
    return shown_query(page)


def test_sign_in_is_required_and_sign_out_ends_the_session(server: Server, open_page: Any) -> None:
    w = open_page()
    page = w.page
    page.goto("/clusters?sort=recent")
    assert re.search(r"/login\?next=/clusters", page.url)
    page.get_by_label("User name").fill("alice")
    page.get_by_label("Password").fill("not the password")
    page.get_by_role("button", name="Sign in").click()
    page.wait_for_selector("#login-error")
    assert "Wrong user name or password" in page.inner_text("#login-error")
    assert page.get_by_label("User name").input_value() == "alice"
    w.errors.clear()  # the 401 of the refused form is logged by the browser, as it should be
    page.get_by_label("Password").fill("correct horse battery")
    page.get_by_role("button", name="Sign in").click()
    page.wait_for_url("**/clusters?sort=recent")
    me = page.request.get("/api/v1/auth/me").json()
    assert (me["name"], me["role"], me["via"]) == ("alice", "supervisor", "cookie")
    assert page.get_by_role("link", name="Admin").count() == 0  # not for supervisors

    page.get_by_role("button", name="Sign out").click()
    page.wait_for_url("**/login")
    assert page.request.get("/api/v1/auth/me").status == 401
    page.goto("/dashboard")
    assert "/login" in page.url


def test_answer_with_the_keyboard_undo_and_skip(server: Server, open_page: Any) -> None:
    server.post("kb", clustered(6, ["mug", "bowl", "cap"], seed=1))
    with server.user("alice") as api:
        _keyboard_flow(api, open_page("alice"))


def _keyboard_flow(api: Any, w: Any) -> None:
    page = w.page
    page.goto("/?stream=kb")
    page.evaluate("window.__noReload = true")
    first = shown_query(page)
    pending = api.get("/api/v1/queries", params={"stream": "kb"}).json()
    assert first == pending["data"][0]["id"], "the most valuable query comes first"
    page.wait_for_function(
        "n => document.querySelector('#pending-count').textContent === String(n)",
        arg=pending["total"],
    )
    shot(page, "label-first-query")

    # Type a new label: / enters the field, Enter answers.
    page.keyboard.press("/")
    page.keyboard.type("mug")
    page.keyboard.press("Enter")
    page.wait_for_selector("#outcome:has-text('Labelled 1 +')")
    q = api.get(f"/api/v1/queries/{first}").json()
    assert (q["status"], q["answer"], q["answered_by"]) == ("answered", "mug", "alice")
    center = q["object_id"]
    members = api.get(f"/api/v1/objects/{center}/cluster").json()["data"]
    assert {m["label"] for m in members} == {"mug"}
    n_sat = len(members) - 1
    assert re.search(rf"Labelled 1 \+ {n_sat} satellites? as mug", page.inner_text("#outcome"))

    # The next query is already there, pre-filled with the suggestion: Enter accepts it.
    second = wait_for_other_query(page, first)
    suggested = api.get(f"/api/v1/queries/{second}").json()["suggested"]
    assert suggested is not None
    assert suggested["label"] == "mug"
    page.wait_for_function("() => document.querySelector('#label-input').value === 'mug'")
    page.keyboard.press("Enter")
    third = wait_for_other_query(page, second)
    wait_answered(page, 2)
    assert api.get(f"/api/v1/queries/{second}").json()["answer"] == "mug"

    # Key 1 is the most frequent label.
    assert page.inner_text("#shortcuts li:first-child .label-text") == "mug"
    page.keyboard.press("1")
    fourth = wait_for_other_query(page, third)
    wait_answered(page, 3)
    assert api.get(f"/api/v1/queries/{third}").json()["answer"] == "mug"

    # u undoes the last answer: the query is back, on the page and in the queue.
    page.keyboard.press("u")
    page.wait_for_selector("#outcome:has-text('Undid')")
    assert shown_query(page) == third  # shown before the outcome says so
    q3 = api.get(f"/api/v1/queries/{third}").json()
    assert q3["status"] == "pending"
    assert q3["answer"] is None
    assert api.get(f"/api/v1/objects/{q3['object_id']}").json()["label_source"] == "pending"

    # Type over the suggestion with another label.
    page.keyboard.press("/")
    page.keyboard.type("bowl")
    page.keyboard.press("Enter")
    after_bowl = wait_for_other_query(page, third)
    page.wait_for_selector("#outcome:has-text('as bowl')")
    wait_answered(page, 3)
    assert api.get(f"/api/v1/queries/{third}").json()["answer"] == "bowl"
    assert after_bowl == fourth, "the query shown before the undo comes back next"

    # s skips: another query appears, the skipped one stays pending.
    page.keyboard.press("s")
    skipped_to = wait_for_other_query(page, fourth)
    assert skipped_to != fourth
    assert api.get(f"/api/v1/queries/{fourth}").json()["status"] == "pending"

    # The page never reloaded, and the type-ahead offers the labels given so far.
    assert page.evaluate("window.__noReload") is True
    page.keyboard.press("/")
    page.keyboard.type("b")
    page.wait_for_selector("#label-options:not([hidden]) [role=option]")
    assert page.locator("#label-options [role=option]").all_inner_texts()[0] == "bowl"
    page.keyboard.press("Escape")
    page.keyboard.press("Escape")
    assert page.evaluate("document.activeElement.id") == "stage"
    shot(page, "label")


def test_the_open_type_ahead_offers_a_label_that_arrives_meanwhile(
    server: Server, open_page: Any
) -> None:
    """A label that reaches the page while the field is open (here another supervisor's
    answer; on a slow link, the server's counts after one's own answer) is offered at
    once, without typing again, and what was typed stays."""
    server.post("ta", clustered(4, ["yak", "emu"], seed=48))
    page = open_page("alice").page
    page.goto("/?stream=ta")
    page.wait_for_selector("#live-state[data-state=live]")
    mine = shown_query(page)
    page.wait_for_load_state("networkidle")
    page.keyboard.press("/")
    page.keyboard.type("y")
    assert page.locator("#label-options [role=option]").count() == 0, "no label yet"
    with server.user("bob") as api:
        q = api.post("/api/v1/queries/next", params={"stream": "ta"}).json()
        assert q["id"] != mine
        r = api.post(f"/api/v1/queries/{q['id']}/answer", json={"label": "yak"})
        assert r.status_code == 200, r.text
    page.wait_for_selector("#label-options:not([hidden]) [role=option]:has-text('yak')")
    assert page.input_value("#label-input") == "y"
    assert page.evaluate("document.activeElement.id") == "label-input"


def test_the_next_query_shows_before_the_answer_is_saved(server: Server, open_page: Any) -> None:
    """The next card is prefetched: it appears while the answer is still on the wire."""
    server.post("pf", clustered(5, ["fork", "knife", "spoon"], seed=2))
    page = open_page("alice").page
    page.goto("/?stream=pf")
    first = shown_query(page)
    page.wait_for_load_state("networkidle")  # the prefetch is done
    held: list[Any] = []
    cards: list[str] = []
    page.on("request", lambda r: cards.append(r.url) if "/card" in r.url else None)
    page.route(f"**/api/v1/queries/{first}/answer", lambda route: held.append(route))
    page.keyboard.press("/")
    page.keyboard.type("fork")
    page.keyboard.press("Enter")
    second = wait_for_other_query(page, first)
    assert held, "the answer request was sent"
    assert cards == [], "the next card was shown from the prefetch, without a request"
    assert "Saving" in page.inner_text("#outcome")
    held[0].continue_()
    page.wait_for_selector("#outcome:has-text('Labelled 1 +')")
    assert second != first


def test_queries_answered_in_another_browser_disappear_live(server: Server, open_page: Any) -> None:
    server.post("live", clustered(5, ["plate", "cup", "pan"], seed=3))
    with server.user("bob") as api:
        _live_flow(server, api, open_page)


def _live_flow(server: Server, api: Any, open_page: Any) -> None:
    alice = open_page("alice").page
    alice.goto("/?stream=live")
    alice.wait_for_selector("#live-state[data-state=live]")
    mine = shown_query(alice)
    alice.wait_for_load_state("networkidle")  # the runner-up is prefetched

    # Bob gets the best query alice does not hold (her runner-up) and answers it.
    bob = open_page("bob").page
    bob.goto("/?stream=live")
    his = shown_query(bob)
    assert his != mine
    bob.keyboard.press("/")
    bob.keyboard.type("cup")
    bob.keyboard.press("Enter")
    bob.wait_for_selector("#outcome:has-text('Labelled 1 +')")
    bob.wait_for_load_state("networkidle")  # bob holds the lease of his next query
    q = api.get(f"/api/v1/queries/{his}").json()
    assert (q["status"], q["answer"], q["answered_by"]) == ("answered", "cup", "bob")

    # Alice answers hers: what comes next is never the query bob answered.
    alice.keyboard.press("/")
    alice.keyboard.type("plate")
    alice.keyboard.press("Enter")
    wait_for_other_query(alice, mine)
    alice.wait_for_load_state("networkidle")  # the lease has followed
    following = shown_query(alice)
    assert following != his
    assert api.get(f"/api/v1/queries/{following}").json()["status"] == "pending"

    # The query on alice's screen, answered from her second window: it goes away.
    server.post("live2", clustered(4, ["plate", "cup"], seed=31))
    alice.goto("/?stream=live2")
    following = shown_query(alice)
    second = open_page("alice").page
    second.goto("/?stream=live2")
    assert shown_query(second) == following  # her own lease
    second.keyboard.press("/")
    second.keyboard.type("pan")
    second.keyboard.press("Enter")
    second.wait_for_selector("#outcome:has-text('Labelled 1 +')")
    alice.wait_for_selector("#notice:has-text('was answered')")
    wait_for_other_query(alice, following)
    assert api.get(f"/api/v1/queries/{following}").json()["answer"] == "pan"
    shot(alice, "label-after-live-answer")

    # A new query arrives without a reload: the pending count follows the API.
    pending = "n => document.querySelector('#pending-count').textContent === String(n)"
    before = api.get("/api/v1/queries", params={"stream": "live2"}).json()["total"]
    alice.wait_for_function(pending, arg=before)
    count = before
    for obj in clustered(6, ["kettle"], seed=30):  # a new kind of object, until it is asked about
        server.post("live2", [obj])
        count = api.get("/api/v1/queries", params={"stream": "live2"}).json()["total"]
        if count != before:
            break
    assert count > before
    alice.wait_for_function(pending, arg=count)


def test_a_prefetched_query_leased_by_another_is_never_answered_here(
    server: Server, open_page: Any
) -> None:
    """Alice's runner-up is leased by bob before she gets to it: when she answers, the
    page tries to lease the runner-up it shows, is refused, and moves on to a free one."""
    server.post("race", clustered(4, ["plate", "cup", "pan", "kettle"], seed=41))
    with server.user("bob") as api:
        alice = open_page("alice").page
        alice.goto("/?stream=race")
        alice.wait_for_selector("#live-state[data-state=live]")
        mine = shown_query(alice)
        alice.wait_for_load_state("networkidle")  # the runner-up is prefetched
        queue = api.get("/api/v1/queries", params={"stream": "race"}).json()["data"]
        runner_up = next(q["id"] for q in queue if q["id"] != mine)
        r = api.post(f"/api/v1/queries/{runner_up}/lease")
        assert r.status_code == 200, r.text

        alice.keyboard.press("/")
        alice.keyboard.type("plate")
        alice.keyboard.press("Enter")
        alice.wait_for_selector("#notice:has-text('Taken by another supervisor')")
        alice.wait_for_selector("#notice:has-text('showing the next card')")
        now = shown_query(alice)
        assert now not in (mine, runner_up)
        alice.wait_for_load_state("networkidle")
        q = api.get(f"/api/v1/queries/{now}").json()
        assert (q["status"], q["leased_by"]) == ("pending", "alice")
        held = api.get(f"/api/v1/queries/{runner_up}").json()
        assert (held["status"], held["leased_by"]) == ("pending", "bob")


def test_a_withdrawn_query_leaves_the_screen(eager_server: Server, open_page: Any) -> None:
    """A center the clusterer dissolves takes its query with it; the page moves on."""
    srv = eager_server
    [a] = srv.post("wd", [{"features": [0.0] * 16}])
    page = open_page("alice", on=srv).page
    page.goto("/?stream=wd")
    page.wait_for_selector("#live-state[data-state=live]")
    assert shown_query(page) == a["query_id"]
    # Three of another kind: the third makes them a cluster and leaves A without
    # satellites, so Recluster dissolves A into it (Eq. 8).
    b = srv.post("wd", [{"features": [10.0] * 16}] * 3)
    with srv.user("alice") as api:
        assert api.get(f"/api/v1/queries/{a['query_id']}").json()["status"] == "withdrawn"
    page.wait_for_selector("#notice:has-text('withdrawn')")
    assert f"object #{b[2]['id']}" in page.inner_text("#notice")
    assert wait_for_other_query(page, a["query_id"]) == b[2]["query_id"]


def test_the_live_connection_reconnects_after_the_last_event(
    server: Server, open_page: Any
) -> None:
    assert server.media_done.wait(180)  # no other robot posts meanwhile
    server.post("rc", clustered(3, ["a", "b"], seed=4))
    w = open_page()
    page = w.page
    urls: list[str] = []
    pages: list[Any] = []

    def route(ws: Any) -> None:
        urls.append(ws.url)
        pages.append(ws)
        ws.connect_to_server()

    page.route_web_socket(re.compile(r".*/api/v1/events.*"), route)
    seen: list[int] = []

    def frames(ws: Any) -> None:
        def got(payload: Any) -> None:
            event = json.loads(payload)
            if isinstance(event.get("id"), int):
                seen.append(event["id"])

        ws.on("framereceived", got)

    page.on("websocket", frames)
    login(page, "alice", "/?stream=rc")
    page.wait_for_selector("#live-state[data-state=live]")
    shown_query(page)
    # Events while connected, so that the page has a last id to resume from.
    with server.user("alice") as api:
        server.post("rc", [{"features": [9.0] + [0.0] * 15}])
        last = api.get("/api/v1/stats").json()["last_event_id"]
    page.wait_for_function("() => true")
    deadline = time.monotonic() + 10
    while (not seen or seen[-1] < last) and time.monotonic() < deadline:
        page.wait_for_timeout(50)
    assert seen
    assert seen[-1] == last
    pages[0].close(code=1011, reason="test: the connection dropped")
    page.wait_for_selector("#live-state:not([data-state=live])")
    assert "Live updates" in (page.get_attribute("#live-state", "aria-label") or "")
    page.wait_for_selector("#live-state[data-state=live]", timeout=20_000)
    assert len(urls) >= 2
    assert re.search(rf"[?&]after={last}(&|$)", urls[-1]), urls


def test_a_label_is_text_never_markup(server: Server, open_page: Any) -> None:
    evil = "<script>alert(1)</script><img src=x onerror=alert(2)>"
    [obj, *_] = server.post("xss", clustered(3, ["x"], seed=5))
    with server.user("alice") as api:
        r = api.post(f"/api/v1/objects/{obj['id']}/label", json={"label": evil})
        assert r.status_code == 200, r.text
        center = api.get(f"/api/v1/objects/{obj['id']}").json()["cluster"]
    w = open_page("alice")
    page = w.page
    for path in ("/?stream=xss", "/clusters?stream=xss", f"/clusters/{center}"):
        page.goto(path)
        page.get_by_text(evil).first.wait_for()
        assert page.locator("script:not([src]):not([type='application/json'])").count() == 0
        assert page.locator("img[src=x]").count() == 0
    assert w.dialogs == []

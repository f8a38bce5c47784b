"""The labelling page's card and its races: two supervisors, layout, the card's parts."""

from __future__ import annotations

import re
from typing import Any

from .conftest import Server, clustered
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

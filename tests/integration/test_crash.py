"""Many SIGKILLs at random moments of one ``oscl serve`` while robots post and supervisors answer.

One ``oscl serve`` (SQLite and PostgreSQL) is killed with SIGKILL ``OSCL_CRASH_KILLS``
times (20 by default) and restarted on the same store after each kill; about one
restart in four is itself killed at a random moment of its start-up, and started
again. Between two kills the harness's robots and supervisors work against it
(:mod:`tests.integration._crash`, which also lists what is checked after every
restart); the kill ends every client. One process numbers everything it stores, so
object, query and event ids are 1..N with no hole.

At the end a clean restart (SIGTERM) shows the very same state, events included.
"""

from __future__ import annotations

import random
import signal
import time
from typing import TYPE_CHECKING

import pytest

from tests.support.api import state

from ._crash import (
    STARTUP_KILL_P,
    STARTUP_KILL_S,
    SUPERVISORS,
    WAIT_S,
    Ledger,
    Life,
    Reference,
    check_did_its_job,
    check_restarted,
    plan_of,
    pools_of,
    settings,
    warm_up,
)

if TYPE_CHECKING:
    from .conftest import Live

pytestmark = pytest.mark.slow


def test_random_sigkills_lose_nothing_acknowledged(live: Live) -> None:
    seed, kills = plan_of("OSCL_CRASH_KILLS", 20)
    rng = random.Random(seed)
    server = live.server(**settings())
    key = server.add_key("robot")
    for name in SUPERVISORS:
        server.add_user(name)
    server.start()
    tokens = {name: server.token(name) for name in SUPERVISORS}  # they outlive every kill
    led = Ledger()
    warm_up(server, key, led, rng)
    pools = pools_of(rng, kills)
    reference = Reference()
    plans: list[str] = []
    startup_kills = 0
    try:
        for _ in range(kills):
            life = Life(lambda _slot, headers: server.client(headers), key, tokens, led, pools, rng)
            after = led.events[-1]["id"] if led.events else 0
            with server.events(key, after=after) as watcher:
                plans.append(life.run(server.kill9))
                assert watcher.closed.wait(WAIT_S), "the WebSocket outlived the server"
                pushed = [*watcher.replayed, *watcher.events]
            if rng.random() < STARTUP_KILL_P:
                delay = rng.uniform(*STARTUP_KILL_S)
                server.start(wait=False)
                time.sleep(delay)
                server.kill9()
                startup_kills += 1
                plans[-1] += f", then {delay:.2f} s into the restart"
            server.start()
            sup = server.client({"Authorization": f"Bearer {tokens['sup']}"})
            check_restarted(server, sup, key, led, life, pushed, reference)
    except BaseException as exc:
        exc.add_note(
            f"crash harness: seed {seed}, kill {len(plans)} of {kills}; plans so far {plans}; "
            f"rerun with OSCL_CRASH_SEED={seed}"
        )
        raise

    # A clean restart shows the very same state: the graph is loaded, never recomputed.
    sup = server.client({"Authorization": f"Bearer {tokens['sup']}"})
    before = state(server, sup, key)
    # uvicorn shuts down gracefully, then re-raises the signal it caught.
    assert server.stop() in (0, -signal.SIGTERM)
    assert "Traceback" not in server.log_text()
    server.start()
    sup = server.client({"Authorization": f"Bearer {tokens['sup']}"})
    assert state(server, sup, key) == before

    check_did_its_job(
        kills, plans, led, before["events"][0], f"{startup_kills} kills during a restart; "
    )
    assert server.starts >= kills + startup_kills + 2  # more if a port was taken meanwhile
    assert led.counts["cut stored"] + led.counts["cut lost"] > 0

"""The crash harness against the roles deployment: two api replicas, two writers (PostgreSQL).

``oscl serve --role writer`` processes own the streams by lease (2 s, renewed every
0.5 s); ``--role api`` replicas forward each write through the store's inbox and
answer only once the owner committed it, or 503 with ``Retry-After`` after 1.5 s
without one (the row is then cancelled: not stored). The harness's robots and
supervisors (:mod:`tests.integration._crash`) are spread over both replicas, each
client on one replica per life, drawn at random. At the moment the plan draws, a
writer that owns a stream is SIGKILLed (one round in four both writers, so that
writes find no owner at all), and one round in three an api replica too (each of
these at least once in a run of three kills or more). The clients keep working for
up to 3 s (through the takeover: the survivor claims the dead writer's streams once
their leases expire, and loads their graphs from the store), then the dead
processes are started again — a writer's restart itself killed at a random moment
of its start-up one time in four — the robots finish their budget, the supervisors
stop, the inbox drains (a forwarded write whose api replica died is still applied
by the owner), and the harness's checks run. ``OSCL_CRASH_ROLES_KILLS`` rounds (5
by default: two to three minutes on two loaded cores); ``OSCL_CRASH_SEED`` replays
a plan (the processes' timing aside).

What differs from one process, and how it is handled:

* **503 + Retry-After** is an answer here: the write was not stored. A robot's
  503'd object goes to the ledger's ``never`` (it must never appear, then or later)
  and the robot posts its next one; a supervisor's 503'd answer is tried again
  (its lease still holds); a 503'd lease changes nothing the ledger knows; a 503'd
  correction leaves the answer as it was. One process never answers 503 here.
* **Ids have gaps.** The writers reserve ids from shared sequences in blocks, and a
  killed writer (or a load of a stream) leaves the rest of its blocks unused: object
  ids only increase with each stream's vertices, query ids are distinct, and event
  ids only increase; the log must still only grow at its end (no event may appear
  below one already seen, which the relay's gap-free push relies on) and fold into
  exactly the stored state. Vertices still have no holes.
* **A client whose api replica died** ends its life, as every client does when the
  one process dies; what it had in flight may still be applied by the stream's
  owner, so the ledger resolves cut requests only once the inbox is drained.
* **The WebSocket watcher** is on one api replica, which outlives writer kills: it
  must have been pushed every event up to the log's last (unless its own replica
  was killed, then a run of the log from where it started).
* The clean restart at the end stops all four processes with SIGTERM.
"""

from __future__ import annotations

import random
import signal
import time
from collections import Counter
from typing import TYPE_CHECKING

import httpx
import pytest

from tests.integration._fleet import sql, start_all
from tests.support.api import state

from ._crash import (
    ROBOTS,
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
    from .conftest import Backend, Live, LiveServer

pytestmark = [pytest.mark.slow, pytest.mark.parametrize("backend", ["postgres"], indirect=True)]

LEASE_S, HEARTBEAT_S, FORWARD_TIMEOUT_S = "2", "0.5", "1.5"
BOTH_WRITERS_P = 0.25  # both writers killed: writes meet no owner until a restart
API_KILL_P = 0.33  # an api replica killed as well
TAKEOVER_S = 3.0  # the clients work on this long after the kill, before the restarts
DRAIN_S = 120.0  # the inbox is empty within this after the restarts


class Fleet:
    """The four processes and the store they share."""

    def __init__(self, backend: Backend, writers: list[LiveServer], apis: list[LiveServer]):
        self.backend = backend
        self.writers = writers
        self.apis = apis
        self.dead: list[LiveServer] = []  # killed, not started again yet
        self.killed: list[LiveServer] = []  # killed in this round
        self.rounds = 0
        self.counts: Counter[str] = Counter()

    def owned(self) -> dict[int, list[str]]:
        """pid → the streams whose live lease it holds."""
        rows = sql(
            self.backend,
            "SELECT stream, owner FROM stream_leases WHERE expires > clock_timestamp()",
        )
        out: dict[int, list[str]] = {}
        for stream, owner in rows:
            out.setdefault(int(owner.split(" pid ")[1].split()[0]), []).append(str(stream))
        return out

    def kill(self, rng: random.Random) -> str:
        """SIGKILL an owning writer (sometimes both), sometimes an api replica; what died."""
        owned = self.owned()
        owners = [w for w in self.writers if w.proc is not None and w.proc.pid in owned]
        self.rounds += 1
        # Each at random, and each at least once in a run of 3 kills or more.
        both = rng.random() < BOTH_WRITERS_P or (self.rounds == 2 and not self.counts["both"])
        api = rng.random() < API_KILL_P or (self.rounds == 3 and not self.counts["api"])
        victims = list(self.writers) if both else [rng.choice(owners or self.writers)]
        self.counts["both"] += both
        if api:
            victims.append(rng.choice(self.apis))
            self.counts["api"] += 1
        said = []
        for v in victims:
            streams = owned.get(v.proc.pid, []) if v.proc is not None else []
            v.kill9()
            said.append(f"{v.data_dir.name}{sorted(streams) if streams else ''}")
        self.dead = list(victims)
        self.killed = list(victims)
        return "killed " + " ".join(said)

    def restart(self, rng: random.Random) -> str:
        """Start the dead again (a writer's start-up itself killed now and then)."""
        said = ""
        writers = [d for d in self.dead if d in self.writers]
        if writers and rng.random() < STARTUP_KILL_P:
            w = rng.choice(writers)
            delay = rng.uniform(*STARTUP_KILL_S)
            w.start(wait=False)
            time.sleep(delay)
            w.kill9()
            self.counts["start-up"] += 1
            said = f", {w.data_dir.name} again {delay:.2f} s into its restart"
        start_all(*self.dead)
        self.dead = []
        return said

    def undone(self) -> int:
        [(n,)] = sql(self.backend, "SELECT count(*) FROM inbox WHERE done_at IS NULL")
        return int(n)

    def drain(self) -> None:
        """Wait until every forwarded write is applied (or was cancelled by its caller)."""
        deadline = time.monotonic() + DRAIN_S
        while (n := self.undone()) > 0:
            assert time.monotonic() < deadline, (
                f"{n} inbox rows still undone after {DRAIN_S:.0f} s; leases "
                f"{sql(self.backend, 'SELECT * FROM stream_leases')}"
            )
            time.sleep(0.1)

    def last_event_id(self) -> int:
        [(n,)] = sql(self.backend, "SELECT coalesce(max(id), 0) FROM events")
        return int(n)


def test_random_sigkills_of_writers_and_replicas_lose_nothing_acknowledged(
    backend: Backend, live: Live
) -> None:
    seed, kills = plan_of("OSCL_CRASH_ROLES_KILLS", 5)
    rng = random.Random(seed)
    role = {"stream_lease_s": LEASE_S, "heartbeat_s": HEARTBEAT_S, **settings()}
    writers = [live.server(f"w{i}", role="writer", **role) for i in (1, 2)]
    apis = [
        live.server(f"a{i}", role="api", forward_timeout_s=FORWARD_TIMEOUT_S, **role)
        for i in (1, 2)
    ]
    fleet = Fleet(backend, writers, apis)
    key = apis[0].add_key("robot")
    for name in SUPERVISORS:
        apis[0].add_user(name)
    start_all(*writers, *apis)
    tokens = {name: apis[0].token(name) for name in SUPERVISORS}  # valid on every replica
    led = Ledger()
    warm_up(apis[0], key, led, rng)
    pools = pools_of(rng, kills)
    reference = Reference()
    plans: list[str] = []
    took: list[float] = []
    try:
        for _ in range(kills):
            t0 = time.monotonic()
            home = [rng.randrange(len(apis)) for _ in range(len(ROBOTS) + len(SUPERVISORS))]

            def connect(slot: int, headers: dict[str, str], home: list[int] = home) -> httpx.Client:
                return apis[home[slot]].client(headers)

            def settle(life: Life) -> None:
                life.wait_robots(TAKEOVER_S)  # the writes meet the takeover (or no owner)
                plans[-1] += fleet.restart(rng)
                assert life.wait_robots(WAIT_S), "the robots never ran through their budget"

            life = Life(connect, key, tokens, led, pools, rng, unavailable=True)
            watched = apis[rng.randrange(len(apis))]
            after = led.events[-1]["id"] if led.events else 0
            with watched.events(key, after=after) as watcher:
                plans.append("")
                plans[-1] = life.run(lambda: fleet.kill(rng), settle) + plans[-1]
                fleet.drain()
                last = fleet.last_event_id()
                watching = watched not in fleet.killed  # (else its socket closed)
                if watching and last > after:
                    watcher.wait_for_id(last, timeout=WAIT_S)
                pushed = [*watcher.replayed, *watcher.events]
            if watching:
                assert [e["id"] for e in pushed[-1:]] == ([last] if last > after else [])
            sup = apis[0].client({"Authorization": f"Bearer {tokens['sup']}"})
            check_restarted(apis[0], sup, key, led, life, pushed, reference, dense=False)
            took.append(time.monotonic() - t0)
    except BaseException as exc:
        exc.add_note(
            f"crash harness (roles): seed {seed}, kill {len(plans)} of {kills}; plans so far "
            f"{plans}; rerun with OSCL_CRASH_SEED={seed}"
        )
        raise

    # A clean restart of all four shows the very same state.
    sup = apis[0].client({"Authorization": f"Bearer {tokens['sup']}"})
    before = state(apis[0], sup, key)
    for s in [*apis, *writers]:
        assert s.stop() in (0, -signal.SIGTERM), s.data_dir.name
        assert "Traceback" not in s.log_text(), s.log_text()
    start_all(*writers, *apis)
    sup = apis[0].client({"Authorization": f"Bearer {tokens['sup']}"})
    assert state(apis[0], sup, key) == before

    [(epoch,)] = sql(backend, "SELECT max(epoch) FROM stream_leases")
    check_did_its_job(
        kills,
        plans,
        led,
        before["events"][0],
        f"{fleet.counts['both']} kills of both writers, {fleet.counts['api']} of an api "
        f"replica, {fleet.counts['start-up']} during a writer's restart; highest lease "
        f"epoch {epoch}; "
        f"rounds took {', '.join(f'{t:.0f}' for t in took)} s; ",
    )
    assert int(epoch) >= 2, "no stream ever changed hands"
    if kills >= 3:
        assert fleet.counts["both"], fleet.counts
        assert fleet.counts["api"], fleet.counts

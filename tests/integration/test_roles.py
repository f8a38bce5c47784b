"""Roles on PostgreSQL with real processes: api replicas forward to writers that own streams.

``oscl serve --role writer`` processes own streams by lease (``app.db.leases``);
``--role api`` processes keep no graph and forward each write through the store's
inbox to its stream's owner, acknowledging only after the owner's commit
(``app.services.forward``, ``app.services.owner``). Robots post on several streams
through both API processes; the store is then read directly: every acknowledged
object is stored exactly once, under its acknowledged id, and nothing else is.
A writer SIGKILLed mid-burst has its streams taken over by the other, and a writer
stopped (SIGSTOP) past its lease commits nothing once it runs again.
"""

from __future__ import annotations

import os
import signal
import threading
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import httpx
import pytest

from tests.integration._fleet import sql, start_all
from tests.support.api import OBJECTS, clustered

if TYPE_CHECKING:
    from .conftest import Backend, Live, LiveServer

pytestmark = [pytest.mark.slow, pytest.mark.parametrize("backend", ["postgres"], indirect=True)]

STREAMS = [f"s{i}" for i in range(6)]
LEASE_S = "2"
HEARTBEAT_S = "0.5"


def _writer(live: Live, name: str) -> LiveServer:
    return live.server(name, role="writer", stream_lease_s=LEASE_S, heartbeat_s=HEARTBEAT_S)


def _api(live: Live, name: str, timeout_s: str = "20") -> LiveServer:
    return live.server(name, role="api", forward_timeout_s=timeout_s)


def _stored(backend: Backend) -> dict[str, list[int]]:
    """source_ref → the ids of the stored objects that carry it."""
    out: dict[str, list[int]] = {}
    for ref, oid in sql(backend, "SELECT source_ref, id FROM objects ORDER BY id"):
        out.setdefault(ref, []).append(int(oid))
    return out


def _owners(backend: Backend) -> dict[str, tuple[str, int]]:
    rows = sql(
        backend,
        "SELECT stream, owner, epoch FROM stream_leases WHERE expires > clock_timestamp()",
    )
    return {r[0]: (r[1], int(r[2])) for r in rows}


def _pid_of(owner: str) -> int:
    return int(owner.split(" pid ")[1].split()[0])


@dataclass
class Robots:
    """Robots posting objects, each through the api processes in turn, until stopped.

    Each object has its own ``source_ref``; a 503 is retried (the same object) after
    its ``Retry-After`` (at most 1 s here). Every answer is recorded.
    """

    apis: list[LiveServer]
    key: str
    streams: list[str]
    acks: dict[str, int] = field(default_factory=dict)  # source_ref → acknowledged id
    refused: list[tuple[str, int, str | None]] = field(default_factory=list)  # 503s
    other: list[tuple[str, int, str]] = field(default_factory=list)  # anything else
    stop: threading.Event = field(default_factory=threading.Event)
    threads: list[threading.Thread] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def start(self, robots: int, per_robot: int | None = None) -> None:
        for k in range(robots):
            t = threading.Thread(target=self._run, args=(k, per_robot), daemon=True)
            t.start()
            self.threads.append(t)

    def join(self) -> None:
        self.stop.set()
        for t in self.threads:
            t.join(120)

    def _run(self, k: int, per_robot: int | None) -> None:
        items = clustered(per_robot or 2000, seed=100 + k, dim=8)
        clients = [
            httpx.Client(base_url=a.url, headers={"X-API-Key": self.key}, timeout=60)
            for a in self.apis
        ]
        try:
            for i, item in enumerate(items):
                if self.stop.is_set():
                    return
                ref = f"r{k}-{i}"
                body = {
                    **item,
                    "source_ref": ref,
                    "stream": self.streams[(k + i) % len(self.streams)],
                }
                while not self.stop.is_set() or per_robot is not None:
                    c = clients[(i + k) % len(clients)]
                    try:
                        r = c.post(OBJECTS, json=body)
                    except httpx.TransportError as exc:
                        with self.lock:
                            self.other.append((ref, 0, repr(exc)))
                        return
                    if r.status_code == 201:
                        with self.lock:
                            self.acks[ref] = int(r.json()["id"])
                        break
                    if r.status_code == 503:
                        with self.lock:
                            self.refused.append((ref, 503, r.headers.get("retry-after")))
                        time.sleep(min(1.0, float(r.headers.get("retry-after") or 1)))
                        continue
                    with self.lock:
                        self.other.append((ref, r.status_code, r.text))
                    return
        finally:
            for c in clients:
                c.close()

    def wait_for(self, n: int, timeout: float = 120) -> None:
        deadline = time.monotonic() + timeout
        while len(self.acks) < n:
            assert time.monotonic() < deadline, f"only {len(self.acks)} acks of {n}"
            assert not self.other, self.other
            time.sleep(0.05)


def _check_exactly_once(backend: Backend, robots: Robots) -> None:
    """Every acknowledged object stored once under its id; nothing stored unacknowledged."""
    assert not robots.other, robots.other[:5]
    stored = _stored(backend)
    assert {ref: ids for ref, ids in stored.items() if len(ids) > 1} == {}
    assert {
        ref: stored.get(ref) for ref in robots.acks if stored.get(ref) != [robots.acks[ref]]
    } == {}
    # A 503 means "not stored": nothing is stored that was never acknowledged.
    assert set(stored) - set(robots.acks) == set()
    for ref, status, retry_after in robots.refused:
        assert status == 503, ref
        assert retry_after is not None, ref
        assert int(retry_after) >= 1, ref
    # Each stream's graph is one sequence of vertices (two owners would repeat some).
    rows = sql(
        backend,
        "SELECT stream_id, count(*), count(DISTINCT vertex), max(vertex) FROM objects "
        "GROUP BY stream_id",
    )
    for sid, n, distinct, top in rows:
        assert n == distinct == top + 1, (sid, n, distinct, top)


def _answer_all(leaser: httpx.Client, answerer: httpx.Client) -> list[tuple[int, str]]:
    """Lease through one replica, answer through the other, until no query is left."""
    done: list[tuple[int, str]] = []
    for _ in range(1000):
        r = leaser.post("/api/v1/queries/next")
        if r.status_code == 204:
            return done
        assert r.status_code == 200, r.text
        q = r.json()
        center = answerer.get(f"{OBJECTS}/{q['object_id']}").json()
        a = answerer.post(
            f"/api/v1/queries/{q['id']}/answer", json={"label": center["ground_truth"]}
        )
        assert a.status_code == 200, a.text
        assert a.json()["query"]["status"] == "answered"
        done.append((int(q["id"]), str(center["stream"])))
    raise AssertionError("the queue never emptied")


@pytest.fixture
def roles(live: Live) -> tuple[list[LiveServer], list[LiveServer], str]:
    w1, w2 = _writer(live, "w1"), _writer(live, "w2")
    a1 = _api(live, "a1")
    a2 = _api(live, "a2")
    key = w1.add_key("robots")
    w1.add_user("sup")
    start_all(w1, w2, a1, a2)
    return [w1, w2], [a1, a2], key


def test_two_api_and_two_writers_store_every_acknowledged_object_once(
    backend: Backend, roles: tuple[list[LiveServer], list[LiveServer], str]
) -> None:
    writers, apis, key = roles
    robots = Robots(apis, key, STREAMS)
    robots.start(4, per_robot=60)
    for t in robots.threads:
        t.join(300)
    assert len(robots.acks) == 240, (len(robots.acks), robots.other[:3])
    _check_exactly_once(backend, robots)
    owners = _owners(backend)
    assert set(owners) == set(STREAMS)
    pids = {w.proc.pid for w in writers if w.proc is not None}
    assert {_pid_of(o) for o, _ in owners.values()} <= pids
    # Reads on either api process see every stream the writers built.
    for a in apis:
        sup = a.robot(key)
        r = sup.get("/api/v1/stats")
        assert r.status_code == 200, r.text
        assert r.json()["objects"] == 240
    # A supervisor on one replica leases the best query of any stream (forwarded to
    # that stream's owner) and answers each through the other replica; every answer
    # is stored once and propagated.
    answered = _answer_all(apis[0].supervisor("sup"), apis[1].supervisor("sup"))
    assert len(answered) >= len(STREAMS)  # at least one cluster per stream
    assert len({q for q, _ in answered}) == len(answered)
    rows = sql(backend, "SELECT query_id, count(*) FROM answers GROUP BY query_id")
    assert {int(q): int(n) for q, n in rows} == {q: 1 for q, _ in answered}
    [(pending,)] = sql(backend, "SELECT count(*) FROM queries WHERE status = 'pending'")
    assert pending == 0
    [(unlabelled,)] = sql(backend, "SELECT count(*) FROM objects WHERE label IS NULL")
    assert unlabelled == 0
    # A request that spans streams is refused whole behind an api process.
    r = (
        apis[0]
        .robot(key)
        .post(
            f"{OBJECTS}/batch",
            json={
                "objects": [
                    {"stream": "s0", "features": [0.0] * 8},
                    {"stream": "s1", "features": [0.0] * 8},
                ]
            },
        )
    )
    assert r.status_code == 422, r.text
    assert "one request changes one stream" in r.json()["detail"]


def test_a_writer_killed_mid_burst_loses_nothing_acknowledged_and_its_streams_move(
    backend: Backend, live: Live
) -> None:
    w1, w2 = _writer(live, "w1"), _writer(live, "w2")
    # One api with a short bound: writes during the takeover may get 503 + Retry-After.
    a1, a2 = _api(live, "a1", timeout_s="1.5"), _api(live, "a2")
    key = w1.add_key("robots")
    start_all(w1, w2, a1, a2)
    robots = Robots([a1, a2], key, STREAMS)
    robots.start(4)
    robots.wait_for(80)
    owners = _owners(backend)
    by_pid: dict[int, list[str]] = {}
    for stream, (owner, _) in owners.items():
        by_pid.setdefault(_pid_of(owner), []).append(stream)
    victim = (
        w1
        if w1.proc is not None
        and len(by_pid.get(w1.proc.pid, [])) >= len(by_pid.get(w2.proc.pid if w2.proc else -1, []))
        else w2
    )
    survivor = w2 if victim is w1 else w1
    assert victim.proc is not None
    assert survivor.proc is not None
    moved = by_pid.get(victim.proc.pid, [])
    before = len(robots.acks)
    victim.kill9()
    t_kill = time.monotonic()
    # Its streams are the survivor's within a few seconds (lease 2 s, heartbeat 0.5 s).
    while True:
        owners = _owners(backend)
        if all(_pid_of(owners[s][0]) == survivor.proc.pid for s in moved if s in owners) and all(
            s in owners for s in moved
        ):
            break
        assert time.monotonic() - t_kill < 15, owners
        time.sleep(0.1)
    takeover_s = time.monotonic() - t_kill
    robots.wait_for(len(robots.acks) + 80)
    robots.join()
    assert len(robots.acks) > before
    _check_exactly_once(backend, robots)
    print(f"takeover of {moved} in {takeover_s:.1f} s; {len(robots.refused)} answers 503")


def test_a_writer_stopped_past_its_lease_cannot_commit_after_it_resumes(
    backend: Backend, live: Live
) -> None:
    w1, w2, a1 = _writer(live, "w1"), _writer(live, "w2"), _api(live, "a1")
    key = w1.add_key("robots")
    start_all(w1, a1)
    robots = Robots([a1], key, ["s0"])
    robots.start(1)
    robots.wait_for(20)
    assert w1.proc is not None
    assert _pid_of(_owners(backend)["s0"][0]) == w1.proc.pid
    start_all(w2)
    os.kill(w1.proc.pid, signal.SIGSTOP)  # mid-burst: it may hold a batch in hand
    try:
        time.sleep(float(LEASE_S) + 2.0)
        robots.wait_for(len(robots.acks) + 10)  # acknowledged by w2 meanwhile
        assert w2.proc is not None
        owner, epoch = _owners(backend)["s0"]
        assert _pid_of(owner) == w2.proc.pid
        assert epoch >= 2
    finally:
        os.kill(w1.proc.pid, signal.SIGCONT)
    time.sleep(2.0)  # w1 runs again: its heartbeat and any commit it had in hand
    robots.wait_for(len(robots.acks) + 10)
    robots.join()
    _check_exactly_once(backend, robots)
    assert _pid_of(_owners(backend)["s0"][0]) == w2.proc.pid
    log = w1.log_text()
    assert "stream leases lost: s0" in log or "no longer holds the lease of stream(s) 's0'" in log
    assert w1.running  # fenced for that stream, not crashed

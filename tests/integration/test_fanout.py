"""Events across processes, live: a WebSocket client on any process sees every stream.

Two ``oscl serve --role writer`` processes own the streams and one ``--role api``
process writes nothing; robots post on two streams through the api process (its
writes are forwarded to the owners). Each process's hub is fed from the store's
event log by its relay (``app.services.relay``: LISTEN/NOTIFY, then the rows in id
order), so WebSocket clients on the api process and on a writer see the same
sequence, every event of every stream once, in id order, equal to the log; a client
that connects later with ``?after=`` replays the log and joins the live sequence
without a gap. Two supervisors, on the api process and on a writer, claim and answer
at the same time: no query is handed to both or answered twice.
"""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING, Any

import pytest

from tests.integration._fleet import sql, start_all
from tests.support.api import OBJECTS, clustered

if TYPE_CHECKING:
    from .conftest import Backend, Live

pytestmark = [pytest.mark.slow, pytest.mark.parametrize("backend", ["postgres"], indirect=True)]

STREAMS = ["s0", "s1"]
PER_STREAM = 40
WAIT_S = 120.0


def _stored_events(backend: Backend) -> list[tuple[int, str | None, str]]:
    """(id, stream, type) of every logged event, in id order."""
    rows = sql(
        backend,
        "SELECT e.id, s.name, e.type FROM events e LEFT JOIN streams s ON s.id = e.stream_id "
        "ORDER BY e.id",
    )
    return [(int(r[0]), r[1], str(r[2])) for r in rows]


def _seen(events: list[dict[str, Any]]) -> list[tuple[int, str | None, str]]:
    return [(int(e["id"]), e.get("stream"), str(e["type"])) for e in events]


def test_clients_on_every_process_see_every_event_gap_free(backend: Backend, live: Live) -> None:
    w1 = live.server("w1", role="writer", stream_lease_s="2", heartbeat_s="0.5")
    w2 = live.server("w2", role="writer", stream_lease_s="2", heartbeat_s="0.5")
    api = live.server("a1", role="api", forward_timeout_s="30")
    key = w1.add_key("robots")
    w1.add_user("ann")
    w1.add_user("bob")
    start_all(w1, w2, api)

    with (
        api.events(key, after=0) as on_api,
        w1.events(key, after=0) as on_writer,
        api.events(key, after=0, stream="s1") as s1_only,
    ):
        robot = api.robot(key)
        refused: list[str] = []

        def post(stream: str, seed: int) -> None:
            for i, item in enumerate(clustered(PER_STREAM, seed=seed, dim=8)):
                body = {**item, "stream": stream, "source_ref": f"{stream}-{i}"}
                r = robot.post(OBJECTS, json=body)
                if r.status_code != 201:
                    refused.append(f"{stream}-{i}: {r.status_code} {r.text}")
                    return

        robots = [threading.Thread(target=post, args=(s, k)) for k, s in enumerate(STREAMS)]
        for t in robots:
            t.start()
        # Midway, a client connects with ?after= and joins the live sequence.
        on_api.wait_for(lambda ev: len(ev) >= 20, WAIT_S)
        cursor = int(on_api.events[9]["id"])
        with api.events(key, after=cursor) as late:
            for t in robots:
                t.join(WAIT_S)
            assert refused == []
            stored = _stored_events(backend)
            assert len({s for _, s, _ in stored}) == 2
            last = stored[-1][0]
            for reader in (on_api, on_writer, late):
                reader.wait_for_id(last, WAIT_S)
            assert _seen(late.replayed + late.events) == [e for e in stored if e[0] > cursor]
        s1_only.wait_for_id(max(i for i, s, _ in stored if s == "s1"), WAIT_S)
    # Every event of every stream once, in id order, on the api process and on a writer.
    assert _seen(on_api.replayed + on_api.events) == stored
    assert _seen(on_writer.replayed + on_writer.events) == stored
    assert _seen(s1_only.replayed + s1_only.events) == [e for e in stored if e[1] == "s1"]
    assert any(t == "query.created" for _, _, t in stored)

    # Two supervisors on two processes claim and answer at once, until the queue is empty.
    answered: dict[str, list[int]] = {"ann": [], "bob": []}
    problems: list[str] = []

    def supervise(name: str, server: Any) -> None:
        sup = server.supervisor(name)
        for _ in range(200):
            r = sup.post("/api/v1/queries/next")
            if r.status_code == 204:
                return
            if r.status_code != 200:
                problems.append(f"{name} next: {r.status_code} {r.text}")
                return
            qid = int(r.json()["id"])
            a = sup.post(f"/api/v1/queries/{qid}/answer", json={"label": f"by-{name}"})
            if a.status_code == 200:
                answered[name].append(qid)
            elif a.status_code != 409:  # withdrawn meanwhile (its center moved): fine
                problems.append(f"{name} answer {qid}: {a.status_code} {a.text}")

    sups = [
        threading.Thread(target=supervise, args=("ann", api)),
        threading.Thread(target=supervise, args=("bob", w1)),
    ]
    for t in sups:
        t.start()
    for t in sups:
        t.join(WAIT_S * 2)
    assert problems == []
    assert set(answered["ann"]) & set(answered["bob"]) == set()
    done = sql(backend, "SELECT id FROM queries WHERE status = 'answered' ORDER BY id")
    assert sorted(answered["ann"] + answered["bob"]) == [int(r[0]) for r in done]
    rows = sql(
        backend,
        "SELECT query_id, count(*) FROM answers WHERE action = 'answer' GROUP BY query_id "
        "HAVING count(*) > 1",
    )
    assert rows == []
    pending = sql(backend, "SELECT count(*) FROM queries WHERE status = 'pending'")
    assert pending == [(0,)]
    # The log replays whole from the api process, the supervisors' events included.
    replay, newest = api.replay(key, after=0)
    assert _seen(replay) == _stored_events(backend)
    assert newest == _stored_events(backend)[-1][0]

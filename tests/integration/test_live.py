"""The labelling loop against a real ``oscl serve``: HTTP, WebSocket, SIGKILL, restarts.

Every test runs on SQLite and on PostgreSQL (the ``backend`` fixture). Robots post
well separated clusters of float32 vectors; a supervisor answers the queue with each
center's true class; the assertions are the service's contracts (DESIGN.md): labels
propagate to satellites, events are pushed in id order and replay without gap or
duplicate, an acknowledged object or answer survives ``kill -9``, a restart reloads the
graph it had (it never re-runs insertions), bad input changes nothing.
"""

from __future__ import annotations

import contextlib
import signal
import sqlite3
import threading
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING, Any

import pytest
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from tests.support.api import (
    DIM,
    OBJECTS,
    all_objects,
    all_queries,
    answer_all,
    burst,
    check_acknowledged,
    check_consistent,
    clustered,
    credentials,
    ok,
    post_all,
    post_concurrently,
    reference_pair,
    state,
    stats,
    stripped,
    with_refs,
)

if TYPE_CHECKING:
    from .conftest import EventReader, Live, LiveServer

pytestmark = pytest.mark.slow


def test_answers_propagate_to_every_satellite(live: Live) -> None:
    server = live.server(omega="3")
    keys = [credentials(server), server.add_key("robot-2")]
    server.start()
    items = with_refs(clustered(60, seed=1), "r")

    recs = post_concurrently(server, keys, items)

    assert sorted(r["id"] for r in recs) == list(range(1, 61))
    assert {r["stream"] for r in recs} == {"default"}
    assert sorted(r["vertex"] for r in recs) == list(range(60))
    sup = server.supervisor("sup")
    s = stats(sup)
    assert s["objects"] == 60
    assert s["labels"] == {"human": 0, "propagated": 0, "predicted": 0, "pending": 60}
    pending = all_queries(sup, "pending")
    objs = all_objects(sup)
    centers = {o["id"] for o in objs if o["role"] == "center"}
    assert len(pending) == s["queries"]["pending"] == s["clusters"] == len(centers) >= 4
    assert {q["object_id"] for q in pending} == centers
    sizes = [q["cluster_size"] for q in pending]
    assert sizes == sorted(sizes, reverse=True), "the queue is not most valuable first"

    answered = answer_all(sup)

    assert {a["center"] for a in answered} == centers
    assert sup.post("/api/v1/queries/next").status_code == 204
    s = stats(sup)
    assert s["queries"]["pending"] == 0
    assert s["queries"]["answered"] == len(centers)
    assert s["labels"] == {
        "human": len(centers),
        "propagated": 60 - len(centers),
        "predicted": 0,
        "pending": 0,
    }
    label_of = {a["center"]: a["label"] for a in answered}
    right = 0
    for rec in recs:
        o = ok(sup.get(f"{OBJECTS}/{rec['id']}"))
        assert o["created_at"] == rec["created_at"]
        if o["role"] == "center":
            assert (o["label_source"], o["label"]) == ("human", o["ground_truth"])
        else:
            assert o["label_source"] == "propagated", o
            assert o["label"] == label_of[o["cluster"]], o
        right += o["label"] == o["ground_truth"]
    # Well separated clusters: the propagated labels are (nearly) all true.
    assert right >= 0.9 * len(recs)
    check_consistent(sup)


def test_websocket_pushes_every_committed_event_in_order(live: Live) -> None:
    server = live.server(omega="3")
    key = credentials(server)
    server.start()
    token = server.token("sup")
    items = clustered(40, seed=2)

    with (
        server.events(key) as robot_ws,
        server.events_with({"Authorization": f"Bearer {token}"}) as sup_ws,
    ):
        assert robot_ws.ready == {"type": "ready", "last_event_id": None}
        assert robot_ws.replayed == []
        recs = post_concurrently(server, [key, key], items)
        sup = server.supervisor("sup")
        answered = answer_all(sup)
        last = stats(sup)["last_event_id"]
        events = robot_ws.wait_for_id(last)
        assert sup_ws.wait_for_id(last) == events

    ids = [e["id"] for e in events]
    assert ids == list(range(1, last + 1)), "pushed events are not 1..N in order"
    created = [e["data"] for e in events if e["type"] == "object.created"]
    assert sorted(d["id"] for d in created) == sorted(r["id"] for r in recs)
    by_rec = {r["id"]: r for r in recs}
    fields = ("stream", "vertex", "role", "cluster", "label", "label_source", "query_id")
    for d in created:
        assert {f: d[f] for f in fields} == {f: by_rec[d["id"]][f] for f in fields}
    queries = [e["data"] for e in events if e["type"] == "query.created"]
    assert {q["id"] for q in queries} >= {a["id"] for a in answered}
    assert {q["object_id"] for q in queries} >= {a["center"] for a in answered}
    for a in answered:
        [change] = [
            e["data"]
            for e in events
            if e["type"] == "labels.changed" and e["data"]["query_id"] == a["id"]
        ]
        assert change["cause"] == "answer"
        got = {c["object_id"]: (c["label"], c["source"]) for c in change["changes"]}
        members = ok(sup.get(f"{OBJECTS}/{a['center']}/cluster", params={"limit": 1000}))["data"]
        want = {
            m["id"]: (a["label"], "human" if m["id"] == a["center"] else "propagated")
            for m in members
        }
        assert got == want
        [done] = [
            e for e in events if e["type"] == "query.answered" and e["data"]["query_id"] == a["id"]
        ]
        data = dict(done["data"])
        assert isinstance(data.pop("user_id"), int)  # who answered
        assert data == {"query_id": a["id"], "object_id": a["center"], "label": a["label"]}
    # What was pushed is what the log replays.
    logged, ready_last = server.replay(key, after=0)
    assert ready_last == last
    assert logged == events


def test_reconnect_with_after_replays_exactly_the_missed_events(live: Live) -> None:
    server = live.server(omega="3")
    key = credentials(server)
    server.start()
    stream = clustered(90, seed=3)
    post_all(server, key, stream[:15])

    with server.events(key, after=0) as first:
        seen = first.replayed
        assert [e["id"] for e in seen] == list(range(1, len(seen) + 1))
        assert first.ready is not None
        assert first.ready["last_event_id"] == seen[-1]["id"]
        post_all(server, key, stream[15:30])
        live_events = first.wait_for_id(stats(server.supervisor("sup"))["last_event_id"])
    seen = seen + live_events
    k = seen[-1]["id"]
    assert [e["id"] for e in seen] == list(range(1, k + 1))

    # Missed while away: objects, queries, answers.
    post_all(server, key, stream[30:50])
    sup = server.supervisor("sup")
    assert answer_all(sup, at_most=3)
    n = stats(sup)["last_event_id"]
    assert n > k

    with server.events(key, after=k) as again:
        assert again.ready == {"type": "ready", "last_event_id": n}
        missed = again.replayed
        assert [e["id"] for e in missed] == list(range(k + 1, n + 1))
        full, full_last = server.replay(key, after=0)
        assert full_last == n
        assert full[:k] == seen
        assert full[k:] == missed
        # Live events follow the replay without a gap.
        post_all(server, key, stream[50:52])
        m = stats(sup)["last_event_id"]
        assert [e["id"] for e in again.wait_for_id(m)] == list(range(n + 1, m + 1))

    # Clients that connect while objects are committed see no gap and no duplicate.
    extra = clustered(120, seed=33)
    posters = [threading.Thread(target=post_all, args=(server, key, extra[j::3])) for j in range(3)]
    for t in posters:
        t.start()
    readers: list[tuple[int | None, EventReader]] = []
    try:
        while any(t.is_alive() for t in posters) and len(readers) < 40:
            after = (0, None, m, m + 5)[len(readers) % 4]
            readers.append((after, server.events(key, after=after).__enter__()))
    finally:
        for t in posters:
            t.join(120)
    assert len(readers) >= 4
    post_all(server, key, stream[:1])  # every reader gets at least one live event
    end = stats(sup)["last_event_id"]
    for after, r in readers:
        got = [e["id"] for e in [*r.replayed, *r.wait_for_id(end)]]
        r.__exit__(None, None, None)
        assert r.ready is not None
        if r.ready.get("reset"):
            # ``after`` was beyond the log when it connected (m + 5): not our log's id,
            # so it starts from our newest event instead of skipping until ``after``.
            assert after is not None
            assert after > (r.ready["last_event_id"] or 0)
            start = (r.ready["last_event_id"] or 0) + 1
        else:
            start = (after + 1) if after is not None else got[0]
        assert got == list(range(start, end + 1)), f"after={after}, ready={r.ready}"


def test_kill9_mid_burst_loses_no_acknowledged_object(live: Live) -> None:
    server = live.server(omega="3")
    key = credentials(server)
    server.start()
    token = server.token("sup")
    sup = server.client({"Authorization": f"Bearer {token}"})
    post_all(server, key, with_refs(clustered(30, seed=4), "warm"))
    answered = answer_all(sup)
    assert answered
    human = {o["id"]: o["label"] for o in all_objects(sup) if o["label_source"] == "human"}
    assert len(human) == len(answered)

    # (a) Four robots, two streams (16- and 8-dimensional), killed in mid-burst.
    shares = [
        with_refs(clustered(80, seed=10 + k), f"b{k}")
        if k < 2
        else with_refs(clustered(80, seed=10 + k, dim=8, prefix="belt"), f"b{k}", stream="belt")
        for k in range(4)
    ]
    with server.events(key, after=0) as watcher:
        acked, unknown, _ = burst(server, key, shares, 60, server.kill9)
        assert watcher.closed.wait(30), "the WebSocket outlived the server"
        pushed = [*watcher.replayed, *watcher.events]
    server.start()

    # (b) Every acknowledged object is there, as it was acknowledged.
    sup = server.client({"Authorization": f"Bearer {token}"})  # the token outlives the crash
    s1 = state(server, sup, key)
    objs = {o["id"]: o for o in s1["objects"]}
    check_acknowledged(s1["objects"], acked)
    # Beyond the acknowledged, only a request cut off by the kill may have been stored.
    refs = {o["source_ref"] for o in s1["objects"]}
    maybe = {p["source_ref"] for p, _ in acked} | {p["source_ref"] for p in unknown}
    assert refs - maybe == {f"warm-{i}" for i in range(30)}
    for oid, label in human.items():
        assert (objs[oid]["label_source"], objs[oid]["label"]) == ("human", label)
    # The event log holds exactly the stored objects' creations, with ids 1..N.
    events, last = s1["events"]
    assert [e["id"] for e in events] == list(range(1, len(events) + 1))
    assert last == len(events) == s1["stats"]["last_event_id"]
    created = sorted(e["data"]["id"] for e in events if e["type"] == "object.created")
    assert created == sorted(objs)
    # An event is pushed only once committed: all that the watcher saw survived.
    assert events[: len(pushed)] == pushed
    asked = {e["data"]["id"] for e in events if e["type"] == "query.created"}
    assert asked == {q["id"] for qs in s1["queries"].values() for q in qs}
    check_consistent(sup)

    # (c) A clean restart shows the very same graph: it is loaded, not recomputed.
    # uvicorn shuts down gracefully, then re-raises the signal it caught.
    assert server.stop() in (0, -signal.SIGTERM)
    assert "Traceback" not in server.log_text()
    server.start()
    sup = server.client({"Authorization": f"Bearer {token}"})
    assert state(server, sup, key) == s1

    # (d) The loop goes on; ids continue; an answer acknowledged just before a
    # SIGKILL is there after it, with its propagated labels.
    more = post_all(server, key, with_refs(clustered(20, seed=20), "after"))
    more += post_all(
        server,
        key,
        with_refs(clustered(20, seed=21, dim=8, prefix="belt"), "after-b", stream="belt"),
    )
    assert [r["id"] for r in more] == list(range(len(objs) + 1, len(objs) + 41))
    answered = answer_all(sup)
    assert answered
    server.kill9()
    server.start()
    sup = server.client({"Authorization": f"Bearer {token}"})
    for a in answered:
        q = ok(sup.get(f"/api/v1/queries/{a['id']}"))
        assert (q["status"], q["answer"]) == ("answered", a["label"])
        members = ok(sup.get(f"{OBJECTS}/{a['center']}/cluster", params={"limit": 1000}))["data"]
        assert members[0]["id"] == a["center"]
        assert (members[0]["label_source"], members[0]["label"]) == ("human", a["label"])
        for m in members[1:]:
            assert m["label_source"] in ("propagated", "human")
            if m["label_source"] == "propagated":
                assert m["label"] == a["label"]
    stored = check_consistent(sup)
    assert stats(sup)["labels"]["pending"] == 0
    assert stats(sup)["last_event_id"] == server.replay(key, after=0)[1]
    assert len(stored) == len(s1["objects"]) + 40


def test_sigterm_mid_burst_drains_and_loses_nothing(live: Live) -> None:
    server = live.server(omega="3")
    key = credentials(server)
    server.start()
    shares = [with_refs(clustered(100, seed=50 + k), f"t{k}") for k in range(4)]

    acked, unknown, rc = burst(server, key, shares, 40, server.stop, unavailable_ok=True)

    # uvicorn shuts down gracefully, then re-raises the signal it caught.
    assert rc in (0, -signal.SIGTERM)
    assert "Traceback" not in server.log_text()
    server.start()
    sup = server.supervisor("sup")
    objs = check_consistent(sup)
    check_acknowledged(objs, acked)
    refs = {o["source_ref"] for o in objs}
    assert refs <= {p["source_ref"] for p, _ in acked} | {p["source_ref"] for p in unknown}


def drive(server: LiveServer, key: str, *, restarts: bool) -> dict[str, Any]:
    """One fixed script of posts and answers; with ``restarts``, a SIGKILL and a SIGTERM in it."""
    part = with_refs(clustered(100, seed=30), "d")
    belt = with_refs(clustered(30, seed=31, dim=8, prefix="belt"), "e", stream="belt")
    post_all(server, key, part[:25] + belt[:10])
    token = server.token("sup")
    sup = server.client({"Authorization": f"Bearer {token}"})
    assert len(answer_all(sup, at_most=4)) == 4
    post_all(server, key, part[25:50] + belt[10:20])
    if restarts:
        server.kill9()
        server.start()
        sup = server.client({"Authorization": f"Bearer {token}"})
    post_all(server, key, part[50:75])
    assert len(answer_all(sup, at_most=3)) == 3
    if restarts:
        server.restart()
        sup = server.client({"Authorization": f"Bearer {token}"})
    post_all(server, key, part[75:] + belt[20:])
    answer_all(sup, at_most=2)
    check_consistent(sup)
    return dict(stripped(state(server, sup, key)))


def test_restarts_change_nothing_the_learner_does(live: Live) -> None:
    """A server restarted twice in a script ends as one that ran it without a break.

    The reference runs on SQLite; the restarted one on the backend under test. If a
    restart rebuilt the graph in any way other than loading what was stored (roles,
    assignments, stored similarities, labels, open queries), later insertions would
    go elsewhere.
    """
    restarted = live.server("restarted", omega="3")
    reference = live.server("reference", sqlite=True, omega="3")
    keys = [credentials(restarted), credentials(reference)]
    restarted.start()
    reference.start()

    a = drive(restarted, keys[0], restarts=True)
    b = drive(reference, keys[1], restarts=False)

    assert restarted.starts == 3
    assert a["stats"] == b["stats"]
    assert a["queries"] == b["queries"]
    assert a["objects"] == b["objects"]
    assert a["events"] == b["events"]


@contextlib.contextmanager
def writes_refused(live: Live, server: LiveServer) -> Iterator[None]:
    """The store refuses every new event row (so every insert and answer), until exit.

    A trigger, added from outside the server: its next group commit fails as on a
    full disk, and the writer must rebuild its learners from the store. (Not a
    constraint, which refuses one command's values: that command alone would fail.)
    """
    url = server.env.get("OSCL_DATABASE_URL")
    if url is None:
        db = sqlite3.connect(server.data_dir / "oscl.db", isolation_level=None)
        try:
            db.execute(
                "CREATE TRIGGER refuse BEFORE INSERT ON events "
                "BEGIN INSERT INTO refused_by_the_test VALUES (1); END"
            )
            yield
            db.execute("DROP TRIGGER refuse")
        finally:
            db.close()
        return
    import psycopg

    with psycopg.connect(url.replace("+psycopg", ""), autocommit=True) as pg:
        pg.execute(
            "CREATE FUNCTION refuse() RETURNS trigger LANGUAGE plpgsql AS "
            "$$ BEGIN RAISE EXCEPTION 'refused by the test'; END $$"
        )
        pg.execute(
            "CREATE TRIGGER refuse BEFORE INSERT ON events "
            "FOR EACH STATEMENT EXECUTE FUNCTION refuse()"
        )
        yield
        pg.execute("DROP TRIGGER refuse ON events")
        pg.execute("DROP FUNCTION refuse()")


def test_a_refused_commit_fails_its_commands_and_changes_nothing(live: Live) -> None:
    """After a failed group commit the learners are rebuilt from the store: the refused
    objects and answer leave no trace, and the loop goes on as if they had never come.
    """
    p = reference_pair(live, seed=40)
    failing, reference, keys, sups, items, belt = (
        p.failing,
        p.reference,
        p.keys,
        p.sups,
        p.items,
        p.belt,
    )
    sup, key = sups[0], keys[0]
    before = state(failing, sup, key)
    [top, *_] = before["queries"]["pending"]

    with writes_refused(live, failing):
        robot = failing.robot(key)
        refused = [
            robot.post(OBJECTS, json=items[30]),
            robot.post(f"{OBJECTS}/batch", json={"objects": [items[31], belt[0]]}),
            sup.post(f"/api/v1/queries/{top['id']}/answer", json={"label": "refused"}),
        ]
        for r in refused:
            assert r.status_code == 503, r.text
            assert r.headers["Retry-After"] == "1"
        assert state(failing, sup, key) == before
        assert ok(sup.get("/healthz"))["status"] == "ok"
    assert "Traceback" not in failing.log_text()

    for server, key, s in zip((failing, reference), keys, sups, strict=True):
        post_all(server, key, items[30:] + belt)
        answer_all(s, at_most=4)
    a = stripped(state(failing, sups[0], keys[0]))
    b = stripped(state(reference, sups[1], keys[1]))
    assert a == b
    check_consistent(sups[0])


# -------------------------------------------------------------- bad input
def test_bad_requests_get_4xx_and_change_nothing(live: Live) -> None:
    server = live.server(omega="3")
    key = credentials(server)
    server.start()
    post_all(server, key, clustered(12, seed=5))
    sup = server.supervisor("sup")
    [done] = answer_all(sup, at_most=1)
    robot = server.robot(key)
    before = state(server, sup, key)
    x = clustered(1, seed=6)[0]["features"]
    raw = {"Content-Type": "application/json"}
    mixed_batch = {"objects": [{"features": x}, {"features": x[:3]}]}

    bad = [
        # who
        (server.robot("oscl_not-a-key").post(OBJECTS, json={"features": x}), 401),
        (server.client({}).get("/api/v1/stats"), 401),
        (server.client({"Authorization": "Bearer nope"}).get("/api/v1/queries"), 401),
        (server.client({"Authorization": "Basic c3VwOnB3"}).get("/api/v1/stats"), 401),
        (robot.get("/api/v1/queries"), 403),
        (robot.post("/api/v1/queries/next"), 403),
        (robot.post(f"/api/v1/queries/{done['id']}/answer", json={"label": "x"}), 403),
        (sup.post(OBJECTS, json={"features": x}), 403),
        # what
        (robot.post(OBJECTS, content=b'{"features": [NaN, 1.0]}', headers=raw), 422),
        (robot.post(OBJECTS, content=b'{"features": [1.0, Infinity]}', headers=raw), 422),
        (robot.post(OBJECTS, json={"features": [1e39] * DIM, "stream": "fresh"}), 422),
        (robot.post(OBJECTS, json={"features": x[:8]}), 422),
        (robot.post(OBJECTS, json={"features": []}), 422),
        (robot.post(OBJECTS, json={"features": x, "points": [[0, 0, 0]]}), 422),
        (robot.post(OBJECTS, json={"features": x, "colour": "red"}), 422),
        (robot.post(OBJECTS, json={"features": x, "stream": "no spaces"}), 422),
        (robot.post(OBJECTS, content=b'{"features": [1.0, ', headers=raw), 422),
        (robot.post(f"{OBJECTS}/batch", json=mixed_batch), 422),
        (robot.post(f"{OBJECTS}/batch", json={"objects": []}), 422),
        (sup.post(f"/api/v1/queries/{done['id']}/answer", json={"label": "again"}), 409),
        (sup.post("/api/v1/queries/99999/answer", json={"label": "x"}), 404),
        (sup.post(f"/api/v1/queries/{done['id']}/answer", json={"label": "   "}), 422),
        (sup.get(f"{OBJECTS}/99999"), 404),
        (sup.get(OBJECTS, params={"limit": 0}), 422),
    ]
    for r, status in bad:
        assert r.status_code == status, f"{r.request.method} {r.request.url}: {r.text}"
        assert "detail" in r.json()
    with pytest.raises(InvalidStatus) as refused:
        connect(server.ws_url(after=0), additional_headers={"X-API-Key": "wrong"}).__enter__()
    assert refused.value.response.status_code == 403

    assert state(server, sup, key) == before

    # Refused objects amid good ones, in the same group commits: only the good are stored.
    good = clustered(20, seed=7)
    bad_dim = [{"features": p["features"][:5]} for p in good]
    with ThreadPoolExecutor(4) as pool:
        oks = pool.submit(post_all, server, key, good)
        codes = list(pool.map(lambda p: robot.post(OBJECTS, json=p).status_code, bad_dim))
        recs = oks.result()
    assert set(codes) == {422}
    after = state(server, sup, key)
    n = before["stats"]["objects"]
    assert [o["id"] for o in after["objects"]] == list(range(1, n + 21))
    assert sorted(r["id"] for r in recs) == list(range(n + 1, n + 21))
    assert after["stats"]["streams"] == before["stats"]["streams"] == 1
    events, _ = after["events"]
    assert events[: len(before["events"][0])] == before["events"][0]
    assert [e["id"] for e in events] == list(range(1, len(events) + 1))
    check_consistent(sup)

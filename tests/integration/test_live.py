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
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING, Any

import httpx
import numpy as np
import pytest
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

if TYPE_CHECKING:
    from .conftest import Live, LiveServer

pytestmark = pytest.mark.slow

OBJECTS = "/api/v1/objects"
DIM = 16


# ---------------------------------------------------------------- the data
def clustered(
    n: int, *, seed: int, classes: int = 4, dim: int = DIM, prefix: str = "class"
) -> list[dict[str, Any]]:
    """``n`` object payloads from ``classes`` well separated float32 clusters, shuffled.

    The class means are fixed by ``dim`` and ``prefix`` (not by ``seed``), so streams
    drawn with different seeds share their clusters.
    """
    means = np.random.default_rng([dim, *prefix.encode()]).uniform(0.0, 10.0, (classes, dim))
    rng = np.random.default_rng(seed)
    y = rng.integers(0, classes, n)
    X = (means[y] + rng.normal(0.0, 0.05, (n, dim))).astype(np.float32)
    return [
        {"features": [float(v) for v in x], "ground_truth": f"{prefix}-{k}"}
        for x, k in zip(X, y, strict=True)
    ]


def with_refs(items: list[dict[str, Any]], tag: str, **extra: Any) -> list[dict[str, Any]]:
    return [{**p, "source_ref": f"{tag}-{i}", **extra} for i, p in enumerate(items)]


# ------------------------------------------------------------- HTTP helpers
def ok(r: httpx.Response, status: int = 200) -> Any:
    assert r.status_code == status, f"{r.request.method} {r.request.url}: {r.status_code} {r.text}"
    return r.json() if r.content else None


def post_all(server: LiveServer, key: str, items: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    """Post in order, one object per request; the acknowledged records."""
    with server.robot(key) as c:
        return [ok(c.post(OBJECTS, json=p), 201) for p in items]


def post_concurrently(
    server: LiveServer, keys: list[str], items: list[dict[str, Any]]
) -> list[dict[str, Any]]:
    """Robot ``k`` posts items ``k, k + R, k + 2R, …`` in order, all robots at once."""
    shares = [items[k :: len(keys)] for k in range(len(keys))]
    with ThreadPoolExecutor(len(keys)) as pool:
        results = list(pool.map(lambda ks: post_all(server, *ks), zip(keys, shares, strict=True)))
    return [rec for share in results for rec in share]


def all_objects(c: httpx.Client, page: int = 1000) -> list[dict[str, Any]]:
    """Every object, paging with ``after``."""
    out: list[dict[str, Any]] = []
    after = 0
    while True:
        data = ok(c.get(OBJECTS, params={"after": after, "limit": page}))["data"]
        out.extend(data)
        if len(data) < page:
            return out
        after = data[-1]["id"]


def all_queries(c: httpx.Client, status: str) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []
    while True:
        body = ok(c.get("/api/v1/queries", params={"status": status, "offset": len(out)}))
        out.extend(body["data"])
        if len(out) >= body["count"] or not body["data"]:
            assert len(out) == body["count"]
            return out


def stats(c: httpx.Client) -> dict[str, Any]:
    s = ok(c.get("/api/v1/stats"))
    # Process state, not stored state.
    s.pop("writer_backlog")
    s.pop("websocket_clients")
    return dict(s)


def answer_next(sup: httpx.Client) -> dict[str, Any] | None:
    """Lease the most valuable query and answer it with its center's true class."""
    r = sup.post("/api/v1/queries/next")
    if r.status_code == 204:
        return None
    q = ok(r)
    assert q["status"] == "pending"
    center = ok(sup.get(f"{OBJECTS}/{q['object_id']}"))
    assert center["role"] == "center"
    label = center["ground_truth"]
    body = ok(sup.post(f"/api/v1/queries/{q['id']}/answer", json={"label": label}))
    assert body["query"]["status"] == "answered"
    assert body["query"]["answer"] == label
    # The query's value is the number of unlabelled members; answering labels all of them.
    assert body["changed"] == q["cluster_size"], (q, body)
    return {"id": q["id"], "center": q["object_id"], "label": label}


def answer_all(sup: httpx.Client, at_most: int = 10_000) -> list[dict[str, Any]]:
    answered = []
    for _ in range(at_most):
        a = answer_next(sup)
        if a is None:
            break
        answered.append(a)
    return answered


def check_consistent(sup: httpx.Client) -> list[dict[str, Any]]:
    """The graph's invariants as the API shows them; returns the objects."""
    objs = all_objects(sup, page=37)  # a page size that really pages
    ids = [o["id"] for o in objs]
    assert ids == sorted(set(ids))
    by_id = {o["id"]: o for o in objs}
    centers = {o["id"] for o in objs if o["role"] == "center"}
    for o in objs:
        assert o["cluster"] in centers, f"object {o['id']} is in cluster {o['cluster']}, no center"
        assert by_id[o["cluster"]]["stream"] == o["stream"]
        if o["role"] == "center":
            assert o["cluster"] == o["id"]
            assert o["label_source"] in ("human", "pending"), o
        elif o["label_source"] != "human":
            c = by_id[o["cluster"]]
            want = ("propagated", c["label"]) if c["label_source"] == "human" else ("pending", None)
            assert (o["label_source"], o["label"]) == want, (o, c)
        if o["label_source"] == "pending":
            assert o["label"] is None
    pending = all_queries(sup, "pending")
    answered = all_queries(sup, "answered")
    withdrawn = all_queries(sup, "withdrawn")
    assert {q["object_id"] for q in pending} <= centers
    assert len({q["object_id"] for q in pending}) == len(pending), "two open queries for a center"
    asked = {q["object_id"] for q in [*pending, *answered, *withdrawn]}
    assert centers <= asked, f"centers never asked about: {sorted(centers - asked)}"
    for q in pending:
        members = [o for o in objs if o["cluster"] == q["object_id"]]
        assert q["cluster_size"] == sum(o["label_source"] != "human" for o in members), q
    for q in answered:
        assert by_id[q["object_id"]]["label_source"] == "human"
    s = stats(sup)
    assert s["objects"] == len(objs)
    assert s["clusters"] == len(centers)
    assert s["streams"] == len({o["stream"] for o in objs})
    assert s["queries"] == {
        "asked": len(pending) + len(answered) + len(withdrawn),
        "answered": len(answered),
        "pending": len(pending),
        "withdrawn": len(withdrawn),
    }
    by_source = Counter(o["label_source"] for o in objs)
    assert s["labels"] == {k: by_source[k] for k in ("human", "propagated", "pending")}
    return objs


def credentials(server: LiveServer) -> str:
    """A robot key and the supervisor ``sup``, made with the CLI before the server starts."""
    key = server.add_key("robot-1")
    server.add_user("sup")
    return key


# ======================================================================= tests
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
    assert s["labels"] == {"human": 0, "propagated": 0, "pending": 60}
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
    assert s["labels"] == {"human": len(centers), "propagated": 60 - len(centers), "pending": 0}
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
    readers = []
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
        start = (after + 1) if after is not None else got[0]
        assert got == list(range(start, end + 1)), f"after={after}"


# ------------------------------------------------------------- durability
def burst(
    server: LiveServer,
    key: str,
    shares: list[list[dict[str, Any]]],
    after_acks: int,
    end: Callable[[], object],
    *,
    unavailable_ok: bool = False,
) -> tuple[list[tuple[dict[str, Any], dict[str, Any]]], list[dict[str, Any]], object]:
    """Post ``shares`` from one thread each; call ``end`` (a kill) after ``after_acks`` acks.

    Returns the acknowledged (payload, record) pairs, the payloads whose outcome is
    unknown (the connection broke) and what ``end`` returned. An answer other than 201
    fails the test, but for 503 (not stored) where ``unavailable_ok``.
    """
    acked: list[tuple[dict[str, Any], dict[str, Any]]] = []
    unknown: list[dict[str, Any]] = []
    refused: list[str] = []
    lock = threading.Condition()

    def robot(share: list[dict[str, Any]]) -> None:
        with server.robot(key) as c:
            for p in share:
                try:
                    r = c.post(OBJECTS, json=p)
                except httpx.TransportError:
                    with lock:
                        unknown.append(p)
                    return
                with lock:
                    if r.status_code == 201:
                        acked.append((p, r.json()))
                    elif not (unavailable_ok and r.status_code == 503):
                        refused.append(f"{r.status_code} {r.text}")
                    lock.notify_all()

    threads = [threading.Thread(target=robot, args=(s,)) for s in shares]
    for t in threads:
        t.start()
    with lock:
        assert lock.wait_for(lambda: len(acked) >= after_acks or refused, timeout=120)
    ended = end()
    for t in threads:
        t.join(120)
    assert not refused, refused
    assert len(acked) < sum(map(len, shares)), "the burst ended before the server"
    return acked, unknown, ended


def check_acknowledged(
    objs: list[dict[str, Any]], acked: list[tuple[dict[str, Any], dict[str, Any]]]
) -> None:
    """Every acknowledged object is stored as it was acknowledged; ids have no holes."""
    by_id = {o["id"]: o for o in objs}
    for p, rec in acked:
        o = by_id.get(rec["id"])
        assert o is not None, f"acknowledged object {rec['id']} is lost"
        assert (o["stream"], o["vertex"], o["source_ref"], o["ground_truth"]) == (
            rec["stream"],
            rec["vertex"],
            p["source_ref"],
            p["ground_truth"],
        )
    # What is stored is a prefix of the commit order: ids and vertices without holes.
    assert sorted(by_id) == list(range(1, len(by_id) + 1))
    for name in {o["stream"] for o in objs}:
        vertices = [o["vertex"] for o in objs if o["stream"] == name]
        assert vertices == list(range(len(vertices))), name
    refs = [o["source_ref"] for o in objs]
    assert len(set(refs)) == len(refs)


def _stripped(value: Any) -> Any:
    """Without the times (two runs of one script differ only there)."""
    times = {"created_at", "answered_at", "lease_expires_at", "time"}
    if isinstance(value, dict):
        return {k: _stripped(v) for k, v in value.items() if k not in times}
    if isinstance(value, list | tuple):
        return [_stripped(v) for v in value]
    return value


def state(server: LiveServer, sup: httpx.Client, key: str) -> dict[str, Any]:
    """Everything the API shows of the stored state."""
    return {
        "objects": all_objects(sup),
        "queries": {s: all_queries(sup, s) for s in ("pending", "answered", "withdrawn")},
        "stats": stats(sup),
        "events": server.replay(key, after=0),
    }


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
    objs = check_consistent(sup)
    assert stats(sup)["labels"]["pending"] == 0
    assert stats(sup)["last_event_id"] == server.replay(key, after=0)[1]
    assert len(objs) == len(s1["objects"]) + 40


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
    return dict(_stripped(state(server, sup, key)))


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
    full disk, and the writer must rebuild its learners from the store.
    """
    url = server.env.get("OSCL_DATABASE_URL")
    if url is None:
        db = sqlite3.connect(server.data_dir / "oscl.db", isolation_level=None)
        try:
            db.execute(
                "CREATE TRIGGER refuse BEFORE INSERT ON events "
                "BEGIN SELECT RAISE(ABORT, 'refused by the test'); END"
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
    failing = live.server("failing", omega="3")
    reference = live.server("reference", sqlite=True, omega="3")
    keys = [credentials(failing), credentials(reference)]
    failing.start()
    reference.start()
    items = with_refs(clustered(60, seed=40), "f")
    belt = with_refs(clustered(10, seed=41, dim=8, prefix="belt"), "g", stream="belt")
    sups = []
    for server, key in zip((failing, reference), keys, strict=True):
        post_all(server, key, items[:30])
        sups.append(server.supervisor("sup"))
        assert len(answer_all(sups[-1], at_most=3)) == 3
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
    a = _stripped(state(failing, sups[0], keys[0]))
    b = _stripped(state(reference, sups[1], keys[1]))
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

"""What the live-server tests share: the data robots post, HTTP helpers, the checks.

Robots post well separated clusters of float32 vectors (:func:`clustered`); a
supervisor answers the queue with each center's true class (:func:`answer_all`);
:func:`check_consistent` checks the graph's invariants as the API shows them and
:func:`check_acknowledged` that every acknowledged object is stored as acknowledged.
"""

from __future__ import annotations

import threading
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import httpx
import numpy as np

if TYPE_CHECKING:
    from tests.integration.conftest import Live, LiveServer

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
        assert body["count"] == len(body["data"])
        if len(out) >= body["total"] or not body["data"]:
            assert len(out) == body["total"]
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
    assert s["labels"] == {k: by_source[k] for k in ("human", "propagated", "predicted", "pending")}
    return objs


def credentials(server: LiveServer) -> str:
    """A robot key and the supervisor ``sup``, made with the CLI before the server starts."""
    key = server.add_key("robot-1")
    server.add_user("sup")
    return key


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
    objs: list[dict[str, Any]],
    acked: list[tuple[dict[str, Any], dict[str, Any]]],
    *,
    dense_ids: bool = True,
) -> None:
    """Every acknowledged object is stored as it was acknowledged, once; each stream's
    vertices have no holes. ``dense_ids``: the ids have none either (one writer hands
    them out in commit order); else (writers that reserve ids in blocks) they are
    distinct and grow with each stream's vertices (a takeover never reuses one)."""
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
    if dense_ids:
        # What is stored is a prefix of the commit order: ids and vertices without holes.
        assert sorted(by_id) == list(range(1, len(by_id) + 1))
        for name in {o["stream"] for o in objs}:
            vertices = [o["vertex"] for o in objs if o["stream"] == name]
            assert vertices == list(range(len(vertices))), name
    else:
        assert len(by_id) == len(objs), "an object id listed twice"
        for name in {o["stream"] for o in objs}:
            mine = sorted((o["vertex"], o["id"]) for o in objs if o["stream"] == name)
            assert [v for v, _ in mine] == list(range(len(mine))), f"{name}: vertices with holes"
            oids = [i for _, i in mine]
            assert oids == sorted(oids), f"{name}: ids that do not grow with the vertices"
    refs = [o["source_ref"] for o in objs]
    assert len(set(refs)) == len(refs), "an object stored twice"


def stripped(value: Any) -> Any:
    """Without the times (two runs of one script differ only there)."""
    times = {"created_at", "answered_at", "lease_expires_at", "time"}
    if isinstance(value, dict):
        return {k: stripped(v) for k, v in value.items() if k not in times}
    if isinstance(value, list | tuple):
        return [stripped(v) for v in value]
    return value


def state(server: LiveServer, sup: httpx.Client, key: str) -> dict[str, Any]:
    """Everything the API shows of the stored state."""
    return {
        "objects": all_objects(sup),
        "queries": {s: all_queries(sup, s) for s in ("pending", "answered", "withdrawn")},
        "stats": stats(sup),
        "events": server.replay(key, after=0),
    }


# ------------------------------------------------------ a failing store
@dataclass
class Pair:
    """A server on the faulty store and a reference fed the same successful requests."""

    failing: LiveServer
    reference: LiveServer
    keys: list[str]
    sups: list[httpx.Client]
    items: list[dict[str, Any]]
    belt: list[dict[str, Any]]

    def both(self) -> Iterator[tuple[LiveServer, str, httpx.Client]]:
        yield from zip((self.failing, self.reference), self.keys, self.sups, strict=True)

    def state(self) -> dict[str, Any]:
        return state(self.failing, self.sups[0], self.keys[0])


def reference_pair(live: Live, *, seed: int, database_url: str | None = None) -> Pair:
    """Both servers started, with 30 objects posted and 3 queries answered on each.

    The failing server is on ``database_url``, else on the test's backend.
    """
    if database_url is None:
        failing = live.server("failing", omega="3")
    else:
        failing = live.server("failing", sqlite=True, omega="3", database_url=database_url)
    reference = live.server("reference", sqlite=True, omega="3")
    keys = [credentials(failing), credentials(reference)]
    failing.start()
    reference.start()
    items = with_refs(clustered(60, seed=seed), "f")
    belt = with_refs(clustered(10, seed=seed + 1, dim=8, prefix="belt"), "g", stream="belt")
    sups = []
    for server, key in zip((failing, reference), keys, strict=True):
        post_all(server, key, items[:30])
        sups.append(server.supervisor("sup"))
        assert len(answer_all(sups[-1], at_most=3)) == 3
    return Pair(failing, reference, keys, sups, items, belt)

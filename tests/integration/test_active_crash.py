"""SIGKILLs at random moments on a stream of the default learner (``OSCL_LEARNER=active``).

Two robots post and a supervisor answers the queue while the server is killed with
SIGKILL ``OSCL_ACTIVE_CRASH_KILLS`` times (6 by default) and restarted on the same
store. The default learner's questions and labels are a function of the stored
vectors, the answers and its novelty threshold θ alone (the clusterer only keeps the
vectors for it), so after every restart the store must show exactly what an
uninterrupted :class:`~oscl_core.ActiveLearner`, fed the stored objects in stream
order, shows:

* every acknowledged object is stored as acknowledged, without holes;
* the objects asked about are the ones the uninterrupted learner asks about — a
  restart that restored a stale θ (the controller is committed with each group
  commit) or lost a pending question asks about other objects from then on;
* every acknowledged answer is stored, and every object's label, source and
  confidence are the uninterrupted learner's given the stored answers.

At the end a clean restart shows the very same state, events included. The plan is
drawn from a seeded ``random.Random``; ``OSCL_CRASH_SEED`` replays it.
"""

from __future__ import annotations

import os
import random
import secrets
import threading
from typing import TYPE_CHECKING, Any

import httpx
import numpy as np
import pytest

from oscl_core import ActiveLearner, ExemplarClusterer
from tests.support.api import (
    OBJECTS,
    all_objects,
    all_queries,
    burst,
    check_acknowledged,
    clustered,
    state,
    with_refs,
)

if TYPE_CHECKING:
    from .conftest import Live

pytestmark = pytest.mark.slow

BUDGET = 0.2
PER_LIFE = 60  # objects offered to the robots between two kills


def _supervise(sup: httpx.Client, answers: dict[int, str], stop: threading.Event) -> None:
    """Lease and answer with the ground truth until the server goes (or ``stop``)."""
    while not stop.is_set():
        try:
            r = sup.post("/api/v1/queries/next")
            if r.status_code == 204:
                stop.wait(0.05)
                continue
            if r.status_code != 200:
                return  # the server is going down (503) or gone
            q = r.json()
            o = sup.get(f"{OBJECTS}/{q['object_id']}")
            if o.status_code != 200:
                return
            label = o.json()["ground_truth"]
            a = sup.post(f"/api/v1/queries/{q['id']}/answer", json={"label": label})
        except httpx.TransportError:
            return
        if a.status_code == 200:
            answers[q["object_id"]] = label


def _reference(objs: list[dict[str, Any]], vectors: dict[str, list[float]]) -> ActiveLearner:
    """An uninterrupted default learner fed the stored objects in stream order."""
    lr = ActiveLearner(ExemplarClusterer(omega=3, dtype="float32"), budget=BUDGET)
    for o in sorted(objs, key=lambda o: o["vertex"]):
        lr.insert(np.asarray(vectors[o["source_ref"]], dtype=np.float32))
    return lr


def _check(sup: httpx.Client, acked: list[Any], answers: dict[int, str], vectors: Any) -> None:
    objs = all_objects(sup)
    check_acknowledged(objs, acked)
    lr = _reference(objs, vectors)
    vertex = {o["id"]: o["vertex"] for o in objs}
    queries = all_queries(sup, "pending") + all_queries(sup, "answered")
    assert sorted(vertex[q["object_id"]] for q in queries) == sorted(
        np.flatnonzero(lr.queried()).tolist()
    ), "the store asked about other objects than an uninterrupted learner"
    for q in queries:
        if q["status"] == "answered":
            lr.answer(vertex[q["object_id"]], q["answer"])
    for object_id, label in answers.items():
        o = next(o for o in objs if o["id"] == object_id)
        assert (o["label"], o["label_source"]) == (label, "human"), "an answer is lost"
    for o in objs:
        want = lr.label(o["vertex"])
        assert (o["label"], o["label_source"], o["label_confidence"]) == (
            want.value,
            want.source,
            want.confidence,
        ), o


def test_random_sigkills_on_an_active_stream_lose_nothing(live: Live) -> None:
    seed = int(os.environ.get("OSCL_CRASH_SEED") or secrets.randbits(32))
    kills = int(os.environ.get("OSCL_ACTIVE_CRASH_KILLS", "6"))
    print(f"active crash harness: seed {seed}, {kills} kills (OSCL_CRASH_SEED={seed} replays)")
    rng = random.Random(seed)
    server = live.server(learner="active", budget=str(BUDGET), lease_s="3600")
    key = server.add_key("robot")
    server.add_user("sup")
    server.start()
    token = server.token("sup")
    items = with_refs(clustered(PER_LIFE * kills, seed=rng.randrange(1 << 30)), "a")
    vectors = {p["source_ref"]: p["features"] for p in items}
    acked: list[Any] = []
    answers: dict[int, str] = {}
    truth: dict[int, str] = {}
    offered = 0
    for life in range(kills):
        share = items[offered : offered + PER_LIFE]
        offered += PER_LIFE
        sup = server.client({"Authorization": f"Bearer {token}"})
        stop = threading.Event()
        done = threading.Thread(target=_supervise, args=(sup, answers, stop))
        halves = [share[::2], share[1::2]]
        truth_before = len(truth)

        def kill() -> None:
            server.kill9()

        done.start()
        try:
            got, _, _ = burst(server, key, halves, rng.randrange(5, PER_LIFE - 10), kill)
        finally:
            stop.set()
            done.join(30)
        acked += got
        server.start()
        sup = server.client({"Authorization": f"Bearer {token}"})
        for o in all_objects(sup):  # the truth of every stored object, also of unknown outcome
            truth[o["id"]] = o["ground_truth"]
        assert len(truth) > truth_before, f"life {life}: nothing was stored"
        _check(sup, acked, answers, vectors)

    # Answer what is left, then a clean restart shows the very same state.
    sup = server.client({"Authorization": f"Bearer {token}"})
    while (r := sup.post("/api/v1/queries/next")).status_code == 200:
        q = r.json()
        label = truth[q["object_id"]]
        assert sup.post(f"/api/v1/queries/{q['id']}/answer", json={"label": label}).is_success
        answers[q["object_id"]] = label
    _check(sup, acked, answers, vectors)
    before = state(server, sup, key)
    server.stop()
    server.start()
    sup = server.client({"Authorization": f"Bearer {token}"})
    assert state(server, sup, key) == before

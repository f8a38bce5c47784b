"""The crash harness: robots and supervisors, a ledger of what they were told, the checks.

Two suites run it: ``test_crash.py`` against one ``oscl serve`` (SQLite and
PostgreSQL), ``test_crash_roles.py`` against two api and two writer processes
(PostgreSQL); each module's docstring says how it kills and restarts. A *life* is the
work between two kills (:class:`Life`): three robots post (two on a 16-dimensional
stream, one on an 8-dimensional stream, alternating single objects and small
batches) and two supervisors lease queries with ``POST /queries/next`` and answer
them with the center's ground truth; now and then a supervisor corrects the answer
just given (``POST /objects/{id}/label``) or withdraws it (``DELETE``, which puts a
center's question back in the queue). Both streams first get 200 objects,
unanswered (:func:`warm_up`), so that the kills come where the clusterer starts
dissolving centers (withdrawing their queries) and the supervisors find a queue. A
kill comes after a random number of acknowledgements, after a random number of
answers, or after a random delay, so that it lands with commands queued, in the
middle of a group commit, of a lease or of an answer. The plan is drawn from a
seeded ``random.Random``: the seed is printed, and ``OSCL_CRASH_SEED`` replays it
(as far as the processes' timing allows).

The clients keep a ledger of what the service told them (acknowledged objects,
answers and leases; requests the kill cut off, whose outcome is unknown; requests
that never reached it; in the roles deployment, writes answered 503 with
``Retry-After``, which means "not stored"). After every restart
(:func:`check_restarted`):

* every acknowledged object is stored as acknowledged, under its acknowledged id,
  exactly once; vertices have no holes (one process: ids neither); a request cut
  off by the kill is stored whole or not at all (a batch is all or nothing), and
  nothing else is stored — neither then nor later (a 503'd object never);
* every acknowledged answer is there: the query answered with that label by that
  supervisor (a correction's label, if one was acknowledged), its center
  human-labelled, the center's members labelled from it; an acknowledged
  withdrawal is kept (the object has no human label, unless answered again);
  an acknowledged lease is still held, and a supervisor holds at most one;
* the event log's ids increase (one process: 1..N), it still starts with the log
  replayed after the previous restart (so it grows only at its end: no event
  appears below one seen before), and the WebSocket watcher was pushed a run of it,
  in order, from where it started (an event is pushed only once committed);
* folding the log (a small replayer below) rebuilds exactly the objects and
  queries the API shows — so no stream's log misses an event — each acknowledged
  object's record equals its ``object.created`` event, an object no event changed
  since its acknowledgement shows what the 201 said, and objects and queries that
  no event touched since the previous restart are as they were in the snapshot
  taken then;
* every center has exactly one pending-or-answered query, no other object has a
  pending one, and query ids (one process: 1..Q) include every id a response named;
* the graph, and the role and cluster each 201 record gave, are those of an
  uninterrupted clusterer fed the stored objects in stream order
  (:class:`Reference`): a restart (or takeover) that loaded anything other than what
  was stored — a role, a center, a stored similarity — sends later insertions
  elsewhere and shows up here, even when the store and its log agree with each other.
"""

from __future__ import annotations

import os
import random
import secrets
import threading
import time
from collections import Counter, defaultdict
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import httpx
import numpy as np

from oscl_core import ExemplarClusterer
from tests.support.api import (
    OBJECTS,
    all_queries,
    check_acknowledged,
    check_consistent,
    clustered,
    ok,
    stats,
    with_refs,
)

if TYPE_CHECKING:
    from .conftest import LiveServer

# The stream parameters, given to the server and to the reference clusterer alike.
OMEGA, Q, TAU, KERNEL, XI, SIGMA = 25, 0.9, 0.0002, "icb", 1e-6, 1.0
SUPERVISORS = ("sup", "sup2")
# stream → (dimension, class prefix, classes); robot k posts to ROBOTS[k].
STREAMS = {"default": (16, "class", 6), "belt": (8, "belt", 5)}
ROBOTS = ("default", "default", "belt")
BATCHING = {2}  # robots that also post batches of 2–4 objects
BUDGET = (4, 14)  # objects one robot posts between two kills, at least and at most
# After an acknowledged answer a supervisor corrects or withdraws it (alternately) with
# this chance; always, until the run has had an acknowledged one of each.
CORRECT_P = 0.3
# After a kill, the restart is itself killed with this chance, at a random moment of
# its start-up (imports, migrations, the store check's write, the graph load: ~3 s).
STARTUP_KILL_P = 0.25
STARTUP_KILL_S = (0.0, 3.0)
# Before the first kill each stream gets this many objects, unanswered: the clusterer
# starts dissolving centers at about 210 (so kills meet withdrawn queries), and the
# supervisors find a queue.
WARM_UP = 200
STATUSES = ("pending", "answered", "withdrawn")
WAIT_S = 60.0
# What the replayer rebuilds of an object and of a query, as the API names it.
OBJECT_FIELDS = ("stream", "vertex", "role", "cluster", "label", "label_source", "query_id")
QUERY_FIELDS = ("stream", "object_id", "status", "cluster_size", "answer")
# A 201 record is the object.created event's data, plus what only the robot sent.
CREATED_FIELDS = (
    "id",
    "stream",
    "vertex",
    "kind",
    "role",
    "cluster",
    "label",
    "label_source",
    "suggested",
    "query_id",
    "source_ref",
    "created_at",
)


# ------------------------------------------------------------------ the ledger
@dataclass
class Ledger:
    """What the clients know of the store, across kills.

    An object is ``stored`` once acknowledged, or once found after the kill that cut
    its request off; it is in ``never`` when its request never reached the server,
    or was cut off and not found. ``lease`` is the query each supervisor holds by
    its last acknowledged command (``None``: none); ``lease_unknown`` names those
    whose last command was cut off.
    """

    payloads: dict[str, dict[str, Any]] = field(default_factory=dict)
    acked: dict[str, dict[str, Any]] = field(default_factory=dict)
    stored: set[str] = field(default_factory=set)
    never: set[str] = field(default_factory=set)
    cut: list[list[str]] = field(default_factory=list)
    answers: dict[int, tuple[str, str]] = field(default_factory=dict)  # query → label, who
    answers_cut: dict[int, tuple[str, str]] = field(default_factory=dict)
    answered: int = 0  # answers acknowledged in the whole run, later undone or not
    changed: dict[int, int] = field(default_factory=dict)  # query → labels its answer changed
    withdrawn: set[int] = field(default_factory=set)  # a 409 said so
    undone: dict[int, int] = field(default_factory=dict)  # query → its object, answer withdrawn
    uncertain: set[int] = field(default_factory=set)  # a correction or withdrawal was cut off
    corrections: int = 0  # tried
    query_ids: set[int] = field(default_factory=set)  # named by some response
    lease: dict[str, int | None] = field(default_factory=lambda: dict.fromkeys(SUPERVISORS))
    lease_unknown: set[str] = field(default_factory=set)
    events: list[dict[str, Any]] = field(default_factory=list)  # the log after the last restart
    objects: dict[int, dict[str, Any]] = field(default_factory=dict)  # the snapshot then
    queries: dict[int, dict[str, Any]] = field(default_factory=dict)
    counts: Counter[str] = field(default_factory=Counter)


# ------------------------------------------------------------- one life
Connect = Callable[[int, dict[str, str]], httpx.Client]


class Life:
    """Robots and supervisors working against the service until the kill (and its aftermath).

    ``connect(slot, headers)``: a client for robot ``slot`` (0, 1, 2) or supervisor
    ``len(ROBOTS) + n``; in the roles deployment each slot is sent to one api replica.
    ``unavailable``: a 503 with ``Retry-After`` is an answer (the write was not stored),
    not a failure; see :meth:`_unavailable`.
    """

    def __init__(
        self,
        connect: Connect,
        key: str,
        tokens: dict[str, str],
        ledger: Ledger,
        pools: list[Iterator[dict[str, Any]]],
        rng: random.Random,
        *,
        unavailable: bool = False,
    ) -> None:
        self.connect = connect
        self.key = key
        self.tokens = tokens
        self.ledger = ledger
        self.pools = pools
        self.rng = rng
        self.unavailable = unavailable
        self.cond = threading.Condition()
        self.stop = threading.Event()  # the clients end their work (after the kill)
        self.acks = 0  # acknowledged writes: posts, leases, answers
        self.answers = 0
        self.robots_left = len(ROBOTS)
        self.errors: list[str] = []
        self.acked_refs: list[str] = []
        self.acked_answers: list[int] = []

    def run(
        self, kill: Callable[[], str | None], settle: Callable[[Life], None] | None = None
    ) -> str:
        """Work, ``kill`` at the moment the plan says; what the plan was.

        ``kill`` may name what it killed (appended to the plan). ``settle`` runs next,
        while the clients still work (the roles deployment: a takeover, the restarts);
        then the clients are stopped. One ``oscl serve`` needs neither: the kill ends
        every client.
        """
        threads = [
            threading.Thread(
                target=self._guarded,
                args=(
                    self._robot,
                    k,
                    self.rng.randint(*BUDGET),
                    k in BATCHING,
                    random.Random(self.rng.getrandbits(64)),
                ),
            )
            for k in range(len(ROBOTS))
        ]
        threads += [
            threading.Thread(
                target=self._guarded,
                args=(self._supervisor, n, random.Random(self.rng.getrandbits(64))),
            )
            for n in SUPERVISORS
        ]
        mode = self.rng.choice(("acks", "answers", "delay"))
        if not self.ledger.answered:
            # Until some answer has been acknowledged, a life lasts until one is: a
            # short run must still test answers across a kill.
            mode = "answers"
        if mode == "delay":
            delay = self.rng.uniform(0.0, 1.0)
            plan = f"after {delay:.3f} s"
        else:
            target = self.rng.randint(1, 30) if mode == "acks" else self.rng.randint(1, 3)
            plan = f"after {target} {mode}"
        for t in threads:
            t.start()
        try:
            if mode == "delay":
                time.sleep(delay)
            else:
                counted = "acks" if mode == "acks" else "answers"
                with self.cond:
                    # Robots that ran through their budget end the wait: the kill then
                    # finds the supervisors alone, or an idle server.
                    reached = self.cond.wait_for(
                        lambda: (
                            getattr(self, counted) >= target
                            or self.robots_left == 0
                            or bool(self.errors)
                        ),
                        timeout=WAIT_S,
                    )
                assert reached, f"{plan}: nothing was acknowledged within {WAIT_S:.0f} s"
            killed = kill()
            if killed:
                plan += f": {killed}"
            if settle is not None:
                settle(self)
        finally:
            self.stop.set()
            for t in threads:
                t.join(WAIT_S)
                assert not t.is_alive(), "a client outlived its life"
        assert not self.errors, self.errors
        return plan

    def wait_robots(self, timeout: float) -> bool:
        """Wait until every robot has run through its budget (or ended); whether they did."""
        with self.cond:
            return self.cond.wait_for(
                lambda: self.robots_left == 0 or bool(self.errors), timeout=timeout
            )

    def _guarded(self, work: Callable[..., None], *args: Any) -> None:
        """Run a client; an exception in it fails the test instead of ending a thread quietly."""
        try:
            work(*args)
        except BaseException as exc:
            self._error(f"{work.__name__}: {exc!r}")

    def _unavailable(self, r: httpx.Response, what: str) -> bool:
        """Whether ``r`` is the roles deployment's "not stored, try again later" (503 with
        ``Retry-After``: no writer owned the stream within the api's bound, e.g. during a
        takeover); then it is counted and waited out (a second at most)."""
        if not self.unavailable or r.status_code != 503:
            return False
        retry = r.headers.get("retry-after")
        if retry is None or int(retry) < 1:
            self._error(f"{what}: a 503 without a Retry-After: {r.headers} {r.text}")
            return False
        with self.cond:
            self.ledger.counts[f"503 {what}"] += 1
        self.stop.wait(min(1.0, float(retry)))
        return True

    # ------------------------------------------------------------ robots
    def _robot(self, k: int, budget: int, batches: bool, rng: random.Random) -> None:
        pool = self.pools[k]
        try:
            with self.connect(k, {"X-API-Key": self.key}) as c:
                while budget > 0 and not self.stop.is_set():
                    n = min(budget, rng.randint(2, 4)) if batches and rng.random() < 0.5 else 1
                    budget -= n
                    if not self._post(c, [next(pool) for _ in range(n)]):
                        return
        finally:
            with self.cond:
                self.robots_left -= 1
                self.cond.notify_all()

    def _post(self, c: httpx.Client, group: list[dict[str, Any]]) -> bool:
        """Post one object or one batch and note the outcome; False once the server is gone."""
        led = self.ledger
        refs = [p["source_ref"] for p in group]
        with self.cond:
            led.payloads.update(zip(refs, group, strict=True))
        try:
            if len(group) == 1:
                r = c.post(OBJECTS, json=group[0])
            else:
                r = c.post(f"{OBJECTS}/batch", json={"objects": group})
        except httpx.ConnectError:  # no connection, so the request was never read
            with self.cond:
                led.never.update(refs)
            return False
        except httpx.TransportError:  # sent, and the answer lost: stored or not
            with self.cond:
                led.cut.append(refs)
            return False
        if self._unavailable(r, "post"):  # not stored: these objects never are
            with self.cond:
                led.never.update(refs)
            return True
        with self.cond:
            if r.status_code != 201:
                self.errors.append(f"POST {r.request.url.path}: {r.status_code} {r.text}")
                self.cond.notify_all()
                return False
            body = r.json()
            records = [body] if len(group) == 1 else body["data"]
            for ref, rec in zip(refs, records, strict=True):
                led.acked[ref] = rec
                led.stored.add(ref)
                if rec["query_id"] is not None:
                    led.query_ids.add(rec["query_id"])
            self.acked_refs += refs
            self.acks += 1
            self.cond.notify_all()
        return True

    # ------------------------------------------------------- supervisors
    def _supervisor(self, name: str, rng: random.Random) -> None:
        led = self.ledger
        slot = len(ROBOTS) + SUPERVISORS.index(name)
        with self.connect(slot, {"Authorization": f"Bearer {self.tokens[name]}"}) as c:
            while not self.stop.is_set():
                try:
                    r = c.post("/api/v1/queries/next")
                except httpx.ConnectError:
                    return
                except httpx.TransportError:
                    with self.cond:
                        led.lease_unknown.add(name)
                    return
                if self._unavailable(r, "lease"):  # nothing leased, nothing given back
                    continue
                if r.status_code == 204:  # no free query; any lease held was given back
                    with self.cond:
                        led.lease[name] = None
                    time.sleep(0.02)
                    continue
                if r.status_code != 200:
                    return self._error(f"POST /queries/next: {r.status_code} {r.text}")
                q = r.json()
                with self.cond:
                    led.lease[name] = q["id"]
                    led.query_ids.add(q["id"])
                    self.acks += 1
                    self.cond.notify_all()
                try:
                    center = c.get(f"{OBJECTS}/{q['object_id']}")
                except httpx.TransportError:
                    return
                if center.status_code != 200:
                    return self._error(f"GET object: {center.status_code} {center.text}")
                label = center.json()["ground_truth"]
                while True:
                    try:
                        r = c.post(f"/api/v1/queries/{q['id']}/answer", json={"label": label})
                    except httpx.ConnectError:
                        return
                    except httpx.TransportError:
                        with self.cond:
                            led.answers_cut[q["id"]] = (label, name)
                            led.undone.pop(q["id"], None)
                            led.changed.pop(q["id"], None)
                            led.lease_unknown.add(name)
                        return
                    if not self._unavailable(r, "answer"):
                        break
                    if self.stop.is_set():  # not answered: the lease is still held
                        return
                answered = False
                with self.cond:
                    if r.status_code == 200:
                        got = r.json()
                        if (got["query"]["status"], got["query"]["answer"]) != ("answered", label):
                            return self._error(f"answered {q['id']} with {label!r}: {got}")
                        led.answers[q["id"]] = (label, name)
                        led.answered += 1
                        led.undone.pop(q["id"], None)
                        led.uncertain.discard(q["id"])  # this answer is the state now
                        led.changed[q["id"]] = got["changed"]
                        self.acked_answers.append(q["id"])
                        self.answers += 1
                        self.acks += 1
                        answered = True
                    elif r.status_code == 409 and "withdrawn" in r.json()["detail"]:
                        # An insertion dissolved the center between the lease and the answer.
                        led.withdrawn.add(q["id"])
                    else:
                        return self._error(f"answer {q['id']}: {r.status_code} {r.text}")
                    led.lease[name] = None
                    self.cond.notify_all()
                if answered and not self._correct(c, q, label, name, rng):
                    return

    def _correct(
        self, c: httpx.Client, q: dict[str, Any], label: str, name: str, rng: random.Random
    ) -> bool:
        """Maybe correct or withdraw the answer just given; False once the server is gone."""
        led, qid, oid = self.ledger, q["id"], q["object_id"]
        with self.cond:
            missing = [k for k in ("undo", "relabel") if not led.counts[k]]
            if not missing and rng.random() >= CORRECT_P:
                return True
            undo = missing[0] == "undo" if missing else led.corrections % 2 == 0
            led.corrections += 1
        fixed = f"{label}-fixed"
        try:
            if undo:
                r = c.delete(f"{OBJECTS}/{oid}/label")
            else:
                r = c.post(f"{OBJECTS}/{oid}/label", json={"label": fixed})
        except httpx.ConnectError:
            return False
        except httpx.TransportError:  # applied or not: this query's label is unknown now
            with self.cond:
                led.answers.pop(qid, None)
                led.undone.pop(qid, None)
                led.uncertain.add(qid)
            return False
        if self._unavailable(r, "undo" if undo else "relabel"):
            return True  # not stored: the answer stands
        with self.cond:
            if r.status_code != 200:
                self._error_locked(
                    f"{'undo' if undo else 'relabel'} {oid}: {r.status_code} {r.text}"
                )
                return False
            if undo:
                # Between the server's undo and this line the other supervisor may have
                # leased and answered the reopened question: its answer is the state then.
                if led.answers.get(qid) == (label, name):
                    led.answers.pop(qid)
                    led.undone[qid] = oid
            else:  # the query keeps its answerer, with the new label
                led.answers[qid] = (fixed, name)
            led.counts["undo" if undo else "relabel"] += 1
            self.acks += 1
            self.cond.notify_all()
        return True

    def _error_locked(self, text: str) -> None:
        self.errors.append(text)
        self.cond.notify_all()

    def _error(self, text: str) -> None:
        with self.cond:
            self.errors.append(text)
            self.cond.notify_all()


# ------------------------------------------------------------ the replayer
@dataclass
class Folded:
    """The objects and queries an event log describes, and which event touched what last."""

    objects: dict[int, dict[str, Any]] = field(default_factory=dict)
    queries: dict[int, dict[str, Any]] = field(default_factory=dict)
    object_touched: dict[int, int] = field(default_factory=dict)  # role, cluster, label
    object_asked: dict[int, int] = field(default_factory=dict)  # a query about it
    query_touched: dict[int, int] = field(default_factory=dict)
    answered: Counter[int] = field(default_factory=Counter)
    reopened: Counter[int] = field(default_factory=Counter)
    label_changes: dict[int, int] = field(default_factory=dict)  # query → changes on answer


def fold(events: list[dict[str, Any]]) -> Folded:
    """Apply the log's events in order (payloads as ``app/services/writer.py`` writes them)."""
    f = Folded()
    objs, qs = f.objects, f.queries
    for e in events:
        d, kind, eid = e["data"], e["type"], e["id"]
        if kind == "object.created":
            assert d["id"] not in objs, f"event {eid}: object {d['id']} created twice"
            objs[d["id"]] = {k: d[k] for k in OBJECT_FIELDS}
            f.object_touched[d["id"]] = eid
        elif kind == "cluster.changed":
            for m in d["moves"]:
                o = objs[m["object_id"]]
                assert m["from"] is None or m["from"] == o["cluster"], (eid, m, o)
                o["cluster"] = m["to"]
                f.object_touched[m["object_id"]] = eid
            for x in d["dissolved"]:
                objs[x["object_id"]].update(role="satellite", cluster=x["into"])
                f.object_touched[x["object_id"]] = eid
            for s in d["queries"]:
                qs[s["query_id"]]["cluster_size"] = s["cluster_size"]
                f.query_touched[s["query_id"]] = eid
        elif kind == "labels.changed":
            for c in d["changes"]:
                objs[c["object_id"]].update(label=c["label"], label_source=c["source"])
                f.object_touched[c["object_id"]] = eid
            if d["cause"] == "answer":
                f.label_changes[d["query_id"]] = len(d["changes"])
            elif d["cause"] == "relabel" and d["query_id"] is not None:
                q = qs[d["query_id"]]  # a correction of that query's answer
                (fixed,) = (c["label"] for c in d["changes"] if c["object_id"] == q["object_id"])
                q["answer"] = fixed
                f.query_touched[d["query_id"]] = eid
        elif kind in ("query.created", "query.reopened"):
            was = qs.get(d["id"])
            assert (was is None) == (kind == "query.created"), (eid, kind, was)
            assert was is None or was["status"] == "answered", (eid, was)
            qs[d["id"]] = {
                "stream": e["stream"],
                "object_id": d["object_id"],
                "status": "pending",
                "cluster_size": d["cluster_size"],
                "answer": None,
            }
            if kind == "query.created":
                objs[d["object_id"]]["query_id"] = d["id"]
            else:
                f.reopened[d["id"]] += 1
            f.query_touched[d["id"]] = f.object_asked[d["object_id"]] = eid
        elif kind in ("query.answered", "query.withdrawn"):
            q = qs[d["query_id"]]
            assert (q["status"], q["object_id"]) == ("pending", d["object_id"]), (eid, d, q)
            if kind == "query.answered":
                q.update(status="answered", answer=d["label"])
                f.answered[d["query_id"]] += 1
            else:
                q["status"] = "withdrawn"
            f.query_touched[d["query_id"]] = eid
        else:
            raise AssertionError(f"event {eid}: a type the replayer does not know: {kind}")
    return f


def _first_difference(want: dict[int, Any], got: dict[int, Any]) -> str:
    for k in sorted(set(want) | set(got)):
        if want.get(k) != got.get(k):
            return f"id {k}: the log says {want.get(k)}, the API {got.get(k)}"
    return "none"


# ----------------------------------------------------------- the reference
class Reference:
    """An uninterrupted clusterer per stream, fed the stored objects in stream order.

    The clusterer does not look at labels, so the graph the service shows, and each
    201 record's role and cluster at the moment it was acknowledged, must be this
    clusterer's, however many kills came in between.
    """

    def __init__(self) -> None:
        self.streams: dict[str, tuple[ExemplarClusterer, list[int]]] = {}
        self.asked: Counter[int] = Counter()  # object id → queries the clusterer raised

    def extend(
        self,
        objs: list[dict[str, Any]],
        payloads: dict[str, dict[str, Any]],
        acked: dict[int, dict[str, Any]],
    ) -> None:
        """Insert the objects not seen yet (``objs`` in id order: vertex order per stream).

        ``acked`` holds the 201 records by object id: each must say what this
        clusterer says right after the same insertion.
        """
        for o in objs:
            if o["stream"] not in self.streams:
                self.streams[o["stream"]] = (
                    ExemplarClusterer(
                        omega=OMEGA,
                        q=Q,
                        tau_omega=TAU,
                        tau_q=TAU,
                        kernel=KERNEL,
                        xi=XI,
                        sigma=SIGMA,
                        dtype="float32",
                    ),
                    [],
                )
            cl, ids = self.streams[o["stream"]]
            if o["vertex"] < len(ids):
                continue
            assert o["vertex"] == len(ids), o
            x = np.asarray(payloads[o["source_ref"]]["features"], dtype=np.float32)
            ev = cl.insert(x)
            ids.append(o["id"])
            self.asked.update(ids[v] for v in ev.queries)
            rec = acked.get(o["id"])
            if rec is not None:
                then = (str(ev.role), ids[ev.center], ev.vertex in ev.queries)
                assert (rec["role"], rec["cluster"], rec["query_id"] is not None) == then, rec

    def expected(self, o: dict[str, Any]) -> tuple[str, int]:
        """The role and cluster (an object id) of ``o``."""
        cl, ids = self.streams[o["stream"]]
        return str(cl.role(o["vertex"])), ids[cl.center_of(o["vertex"])]


# ------------------------------------------------------------- the checks
def check_restarted(
    server: LiveServer,
    sup: httpx.Client,
    key: str,
    led: Ledger,
    life: Life,
    pushed: list[dict[str, Any]],
    reference: Reference,
    *,
    dense: bool = True,
) -> None:
    """Everything the module docstring lists, on a freshly restarted server.

    ``dense``: one process numbers objects, queries and events 1, 2, 3, …; in the roles
    deployment the writers draw ids from shared sequences in blocks, and a writer that
    dies (or loads a stream) leaves the rest of its blocks unused, so ids only increase
    (per stream, in vertex order, for objects) and the event log only grows at its end.
    """
    objs = check_consistent(sup)  # the graph's invariants, and stats that agree
    by_id = {o["id"]: o for o in objs}
    by_ref = {o["source_ref"]: o for o in objs}
    qlist = [q for s in STATUSES for q in all_queries(sup, s)]
    queries = {q["id"]: q for q in qlist}
    events, last = server.replay(key, after=0)

    # Objects: the cut-off requests resolve all or nothing; nothing else appears.
    for group in led.cut:
        found = [r in by_ref for r in group]
        assert all(found) or not any(found), f"a cut-off batch was stored in part: {group}"
        (led.stored if found[0] else led.never).update(group)
        led.counts["cut stored" if found[0] else "cut lost"] += len(group)
    led.cut.clear()
    assert led.stored <= set(by_ref), (
        f"acknowledged objects lost: {sorted(led.stored - set(by_ref))}"
    )
    assert set(by_ref) <= led.stored, f"objects nobody sent: {sorted(set(by_ref) - led.stored)}"
    assert not led.never & set(by_ref)
    pairs = [(led.payloads[r], led.acked.get(r, by_ref[r])) for r in sorted(led.stored)]
    check_acknowledged(objs, pairs, dense_ids=dense)

    # The log: 1..N (increasing ids), append-only, and a superset of what was pushed.
    ids = [e["id"] for e in events]
    if dense:
        assert ids == list(range(1, len(ids) + 1)), "event ids with a gap or out of order"
    else:
        assert ids == sorted(set(ids)), "event ids out of order or repeated"
    assert last == (ids[-1] if ids else None) == (stats(sup)["last_event_id"] or None)
    assert events[: len(led.events)] == led.events, "the log lost or changed committed events"
    start = len(led.events)
    start_id = led.events[-1]["id"] if led.events else 0  # the last event id checked before
    assert pushed == events[start : start + len(pushed)], "pushed an event the log does not hold"

    # The replayed log is the stored state.
    f = fold(events)
    shown = {o["id"]: {k: o[k] for k in OBJECT_FIELDS} for o in objs}
    assert f.objects == shown, _first_difference(f.objects, shown)
    shown_q = {q["id"]: {k: q[k] for k in QUERY_FIELDS} for q in qlist}
    assert f.queries == shown_q, _first_difference(f.queries, shown_q)
    created = {e["data"]["id"]: e for e in events if e["type"] == "object.created"}
    for rec in led.acked.values():
        data = created[rec["id"]]["data"]
        assert {k: rec[k] for k in CREATED_FIELDS} == {k: data[k] for k in CREATED_FIELDS}
    # The last acknowledgements: what no later event changed is as it was acknowledged.
    for ref in life.acked_refs:
        rec = led.acked[ref]
        if f.object_touched[rec["id"]] == created[rec["id"]]["id"]:
            fields = ("role", "cluster", "label", "label_source")
            assert {k: by_id[rec["id"]][k] for k in fields} == {k: rec[k] for k in fields}
    # The snapshot after the previous restart: what no event touched since is unchanged.
    for oid, was in led.objects.items():
        if max(f.object_touched[oid], f.object_asked.get(oid, 0)) <= start_id:
            assert _settled(by_id[oid]) == _settled(was), (was, by_id[oid])
    for qid, was in led.queries.items():
        if f.query_touched[qid] <= start_id:
            assert _settled(queries[qid]) == _settled(was), (was, queries[qid])

    # Queries: none lost, none doubled.
    assert len(queries) == len(qlist), "a query listed twice"
    if dense:
        assert sorted(queries) == list(range(1, len(queries) + 1)), "query ids with a gap"
    assert led.query_ids <= set(queries), sorted(led.query_ids - set(queries))
    asked: defaultdict[int, list[dict[str, Any]]] = defaultdict(list)
    for q in qlist:
        asked[q["object_id"]].append(q)
    for o in objs:
        mine = asked.get(o["id"], [])
        live = [q["id"] for q in mine if q["status"] != "withdrawn"]
        if o["role"] == "center":
            assert live == [o["query_id"]], f"center {o['id']}: queries {mine}"
        else:
            assert all(q["status"] != "pending" for q in mine), f"satellite {o['id']}: {mine}"
    assert all(n <= 1 + f.reopened[qid] for qid, n in f.answered.items()), "answered twice"

    # Answers: acknowledged ones are there with their labels; cut-off ones resolve.
    for qid, (label, who) in led.answers_cut.items():
        q = queries[qid]
        if q["status"] == "answered" and qid not in led.uncertain:
            assert (q["answer"], q["answered_by"]) == (label, who), q
            led.answers[qid] = (label, who)
            led.undone.pop(qid, None)  # it answered the question a withdrawal reopened
            led.counts["cut answers stored"] += 1
        led.counts["cut answers"] += 1
    led.answers_cut.clear()
    for qid, oid in led.undone.items():  # withdrawn answers stay withdrawn
        assert by_id[oid]["label_source"] != "human", (queries[qid], by_id[oid])
    members: defaultdict[int, list[dict[str, Any]]] = defaultdict(list)
    for o in objs:
        members[o["cluster"]].append(o)
    for qid, (label, who) in led.answers.items():
        q = queries[qid]
        assert (q["status"], q["answer"], q["answered_by"]) == ("answered", label, who), q
        center = by_id[q["object_id"]]
        assert (center["label_source"], center["label"]) == ("human", label), center
        if center["role"] == "center":
            for m in members[center["id"]]:
                assert m["label_source"] == "human" or (m["label_source"], m["label"]) == (
                    "propagated",
                    label,
                ), (q, m)
    for qid in life.acked_answers:
        if qid in led.changed:  # not if a later answer to it was cut off
            assert f.label_changes[qid] == led.changed[qid], qid
    for qid in led.withdrawn:
        assert queries[qid]["status"] == "withdrawn", queries[qid]

    # Leases: what was acknowledged is held; one per supervisor.
    for name in SUPERVISORS:
        held = [q["id"] for q in qlist if q["status"] == "pending" and q["leased_by"] == name]
        assert len(held) <= 1, f"{name} holds {held}"
        want = led.lease[name]
        if name not in led.lease_unknown:
            if want is not None and queries[want]["status"] == "withdrawn":
                want = None  # the insertion that dissolved its center ended the lease
            assert held == ([] if want is None else [want]), (name, want, held)
        led.lease[name] = held[0] if held else None
    led.lease_unknown.clear()

    # The graph an uninterrupted clusterer builds from the same objects.
    reference.extend(objs, led.payloads, {rec["id"]: rec for rec in led.acked.values()})
    for o in objs:
        assert (o["role"], o["cluster"]) == reference.expected(o), o
    raised = Counter(q["object_id"] for q in qlist)
    assert raised == reference.asked, "queries differ from those the clusterer raised"

    led.events = events
    led.objects = by_id
    led.queries = queries


def _settled(row: dict[str, Any]) -> dict[str, Any]:
    """A row without what changes with no event: suggestions and leases."""
    return {k: v for k, v in row.items() if k not in ("suggested", "leased_by", "lease_expires_at")}


# ------------------------------------------------------------ the runs
def warm_up(server: LiveServer, key: str, led: Ledger, rng: random.Random) -> None:
    with server.robot(key) as c:
        for name, (dim, prefix, classes) in STREAMS.items():
            items = clustered(
                WARM_UP, seed=rng.getrandbits(32), classes=classes, dim=dim, prefix=prefix
            )
            items = with_refs(items, f"w-{name}", stream=name)
            for i in range(0, WARM_UP, 50):
                group = items[i : i + 50]
                body = ok(c.post(f"{OBJECTS}/batch", json={"objects": group}), 201)
                for p, rec in zip(group, body["data"], strict=True):
                    led.payloads[p["source_ref"]] = p
                    led.acked[p["source_ref"]] = rec
                    led.stored.add(p["source_ref"])
                    if rec["query_id"] is not None:
                        led.query_ids.add(rec["query_id"])


def pools_of(rng: random.Random, kills: int) -> list[Iterator[dict[str, Any]]]:
    """Each robot's payloads, in the order it posts them (more than it can use)."""
    n = (kills + 1) * BUDGET[1]
    pools = []
    for k, name in enumerate(ROBOTS):
        dim, prefix, classes = STREAMS[name]
        items = clustered(n, seed=rng.getrandbits(32), classes=classes, dim=dim, prefix=prefix)
        pools.append(iter(with_refs(items, f"r{k}", stream=name)))
    return pools


def settings() -> dict[str, Any]:
    """The ``OSCL_*`` settings of every process (without the prefix; strings, typed ``Any``
    to pass as ``Live.server``'s keywords)."""
    return {
        "omega": str(OMEGA),
        "q": str(Q),
        "tau": str(TAU),
        "kernel": KERNEL,
        "xi": str(XI),
        "sigma": str(SIGMA),
        "lease_s": "3600",  # no lease runs out during the test: leases are compared exactly
    }


def plan_of(kills_var: str, default: int) -> tuple[int, int]:
    """The seed (``OSCL_CRASH_SEED``, else a random one) and the number of kills."""
    seed = int(os.environ.get("OSCL_CRASH_SEED") or secrets.randbits(32))
    kills = int(os.environ.get(kills_var, str(default)))
    print(f"crash harness: seed {seed}, {kills} kills (OSCL_CRASH_SEED={seed} replays the plan)")
    return seed, kills


def check_did_its_job(
    kills: int, plans: list[str], led: Ledger, events: list[dict[str, Any]], extra: str = ""
) -> None:
    """Print what the run did; fail if it never did what it is for."""
    kinds = Counter(e["type"] for e in events)
    dissolved = sum(len(e["data"]["dissolved"]) for e in events if e["type"] == "cluster.changed")
    print(
        f"crash harness: {kills} kills ({'; '.join(plans)}); {len(led.stored)} objects, "
        f"{len(led.answers)} answers, {len(events)} events, {dissolved} centers dissolved, "
        f"{kinds['query.withdrawn']} queries withdrawn; {extra}{dict(led.counts)}"
    )
    # The harness did what it is for: answers happened, and kills cut requests off.
    assert led.answered, "no answer was acknowledged in the whole run"
    if kills >= 10:  # (a short run may draw too few answers for these)
        assert led.counts["relabel"] > 0, dict(led.counts)
        assert led.counts["undo"] > 0, dict(led.counts)
        # (an undo reopens a question unless the center dissolved just before it)
        assert kinds["query.reopened"] > 0, "no withdrawn answer put a question back"

"""The single writer on a real SQLite file: reload, failed commits, group commit, events.

These tests drive :class:`app.services.writer.Writer` directly (no HTTP). To put
several commands into one group commit deterministically, the writer thread is
held inside ``publish`` (called after a commit) while the next commands queue up.
"""

from __future__ import annotations

import shutil
import sqlite3
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import Future
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sqlalchemy import Engine
from sqlalchemy.exc import OperationalError

from app.db.accounts import Accounts
from app.db.reads import Reads
from app.db.repository import Repository, WriteSet
from app.errors import Conflict, NotFound, Unavailable
from app.services.writer import NewObject, Writer
from app.settings import Settings
from oscl_core.exceptions import DimensionMismatchError
from tests.app.conftest import make_settings, writer_opener

D = 8
STREAM = "s"
WAIT_S = 30.0


class CountingRepository(Repository):
    """A store that counts group commits and can be told to fail the next ones."""

    def __init__(self, engine: Engine) -> None:
        super().__init__(engine)
        self.writes = 0
        self.fail_next = 0

    def write(self, ws: WriteSet) -> None:
        self.writes += 1
        if self.fail_next:
            self.fail_next -= 1
            raise OperationalError(
                "INSERT INTO objects", {}, sqlite3.OperationalError("disk I/O error")
            )
        super().write(ws)


class Gate:
    """A ``publish`` that records every event and can hold the writer thread."""

    def __init__(self) -> None:
        self.events: list[dict[str, Any]] = []
        self._hold = False
        self._held = threading.Event()
        self._release = threading.Event()

    def __call__(self, events: list[dict[str, Any]]) -> None:
        self.events.extend(events)
        if self._hold:
            self._hold = False
            self._held.set()
            assert self._release.wait(WAIT_S)

    def hold_next(self) -> None:
        self._hold = True
        self._held.clear()
        self._release.clear()

    def wait_held(self) -> None:
        assert self._held.wait(WAIT_S), "the writer never reached publish"

    def release(self) -> None:
        self._release.set()


Opener = Callable[..., tuple[Writer, CountingRepository]]


@pytest.fixture
def settings(tmp_path: Path) -> Settings:
    # ω_t grows quickly (τ = 0.05), so the streams below move satellites and dissolve centers.
    return make_settings(tmp_path, omega=4, tau=0.05)


@pytest.fixture
def open_writer(settings: Settings) -> Iterator[Opener]:
    """``open_writer(db_path, publish=None, start=True)``: a loaded writer on a SQLite file."""
    with writer_opener(settings, CountingRepository) as open_:
        yield open_


def _vectors(n: int, seed: int) -> list[np.ndarray]:
    """Noisy draws from five cluster means (the means are fixed, the noise is seeded)."""
    means = np.random.default_rng(7).normal(0.0, 3.0, (5, D))
    rng = np.random.default_rng(seed)
    return [(means[rng.integers(5)] + rng.normal(0.0, 0.5, D)).astype(np.float32) for _ in range(n)]


def _obj(x: np.ndarray, stream: str = STREAM, **kw: Any) -> NewObject:
    return NewObject(stream=stream, vector=x, **kw)


def _insert(w: Writer, *xs: np.ndarray) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = w.insert([_obj(x) for x in xs]).result(WAIT_S)
    return out


def _canon(snap: dict[str, Any]) -> dict[str, Any]:
    """A snapshot with the stored δ as exact bit patterns (NaN for a center compares equal)."""
    return {**snap, "stored": [float(d).hex() for d in snap["stored"]]}


def _records(recs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: v for k, v in r.items() if k != "created_at"} for r in recs]


def _reads(repo: Repository) -> Reads:
    """The store's reads beside the writer's repository (as the app builds them)."""
    return Reads.of(repo.engine)


def _table(repo: Repository, name: str) -> list[dict[str, Any]]:
    from sqlalchemy import text

    with repo.engine.connect() as conn:
        rows = conn.execute(text(f"SELECT * FROM {name} ORDER BY 1")).mappings().all()
    drop = {"created_at", "answered_at", "lease_expires_at"}
    return [{k: v for k, v in r.items() if k not in drop} for r in rows]


def _events(events: list[dict[str, Any]]) -> list[tuple[int, str, Any]]:
    """Events without their wall-clock times."""
    out = []
    for e in events:
        data = {k: v for k, v in e["data"].items() if k != "created_at"}
        out.append((e["id"], e["type"], data))
    return out


def _fill(w: Writer) -> None:
    """Sixty objects in groups of three: a stream with open queries and satellites."""
    X = _vectors(60, seed=8)
    for i in range(0, 60, 3):
        _insert(w, *X[i : i + 3])


def _human_session(w: Writer, repo: Repository) -> int:
    """Answers, corrections and undos on a filled stream; returns the supervisor's id."""
    user = Accounts(repo.engine).add_user("sup", "supervisor", "not-a-real-hash")
    snap = w.snapshot(STREAM)
    open_q = list(snap["open"].items())  # (center object id, query id)
    assert len(open_q) >= 4
    for (_, qid), label in zip(open_q[:3], ("mug", "cup", "bowl"), strict=False):
        w.answer(qid, label, user).result(WAIT_S)
    # Label a pending center directly (answers its query), correct a satellite, undo an answer.
    w.set_label(open_q[3][0], "plate", user).result(WAIT_S)
    centers = set(snap["center"])
    satellite = next(oid for oid in snap["ids"] if oid not in centers)
    w.set_label(satellite, "spoon", user).result(WAIT_S)
    w.set_label(open_q[0][0], None, user).result(WAIT_S)
    # A correction taken back, and a lease.
    other = [oid for oid in snap["ids"] if oid not in centers and oid != satellite][-1]
    w.set_label(other, "fork", user).result(WAIT_S)
    w.set_label(other, None, user).result(WAIT_S)
    assert w.claim(STREAM, user).result(WAIT_S) is not None
    return user


def _copy_db(src: Path, dst: Path) -> None:
    for suffix in ("", "-wal"):
        if Path(f"{src}{suffix}").exists():
            shutil.copyfile(f"{src}{suffix}", f"{dst}{suffix}")


@pytest.mark.parametrize("learner", ["exemplar", "active"])
def test_a_reloaded_writer_has_the_same_graph_and_continues_identically(
    tmp_path: Path, open_writer: Opener, learner: str
) -> None:
    db1, db2 = tmp_path / "one.db", tmp_path / "two.db"
    gate1 = Gate()
    w1, repo1 = open_writer(db1, publish=gate1, learner=learner, budget=0.15)
    xs = _vectors(80, seed=1)
    for i in range(0, 40):
        _insert(w1, xs[i])
    for i in range(40, 80, 5):  # some multi-object inserts too
        _insert(w1, *xs[i : i + 5])
    user = _human_session(w1, repo1)
    snap = _canon(w1.snapshot(STREAM))
    assert len(set(snap["center"])) >= 5
    assert snap["human"]
    assert snap["open"]

    w1.stop()
    repo1.engine.dispose()
    _copy_db(db1, db2)

    # A fresh writer on the stored graph has the same in-memory graph.
    w_check, _ = open_writer(db1, start=False)
    assert _canon(w_check.snapshot(STREAM)) == snap
    gate2 = Gate()
    # Other settings for new streams: the stored stream keeps its own learner and parameters.
    other = "exemplar" if learner == "active" else "active"
    w2, repo2 = open_writer(db2, publish=gate2, omega=25, tau=2e-4, q=0.5, learner=other)
    assert _canon(w2.snapshot(STREAM)) == snap

    # The same next 20 vectors on the original (never reloaded) and on the reloaded one.
    w1.start()
    gate1.events.clear()
    more = _vectors(20, seed=2)
    got1 = [_insert(w1, x) for x in more]
    got2 = [_insert(w2, x) for x in more]
    assert [_records(r) for r in got1] == [_records(r) for r in got2]
    assert any(r[0]["role"] == "center" for r in got1)
    [qid] = list(w1.snapshot(STREAM)["open"].values())[-1:]
    a1 = w1.answer(qid, "knife", user).result(WAIT_S)
    a2 = w2.answer(qid, "knife", user).result(WAIT_S)
    assert a1 == a2
    w1.stop()
    w2.stop()
    assert _canon(w1.snapshot(STREAM)) == _canon(w2.snapshot(STREAM))
    assert _events(gate1.events) == _events(gate2.events)
    for table in ("objects", "features", "queries", "answers", "streams"):
        assert _table(repo1, table) == _table(repo2, table), table


def test_a_failed_commit_fails_the_batch_and_keeps_memory_equal_to_the_store(
    tmp_path: Path, open_writer: Opener
) -> None:
    db = tmp_path / "flaky.db"
    gate = Gate()
    w, repo = open_writer(db, publish=gate)
    xs = _vectors(30, seed=3)
    for x in xs[:20]:
        _insert(w, x)
    open_q = list(w.snapshot(STREAM)["open"].values())
    w.answer(open_q[0], "mug", None).result(WAIT_S)

    gate.hold_next()
    held = w.insert([_obj(xs[20])])
    gate.wait_held()
    assert held.result(WAIT_S)[0]["vertex"] == 20
    before = _canon(w.snapshot(STREAM))
    stats_before = _reads(repo).streams.stats()
    events_before = list(_reads(repo).events.iter_events())
    writes_before = repo.writes

    repo.fail_next = 1
    doomed = [
        w.insert([_obj(xs[21]), _obj(xs[22])]),
        w.answer(open_q[1], "cup", None),
        w.set_label(w.snapshot(STREAM)["ids"][3], "spoon", None),
        w.insert([_obj(xs[23])]),
    ]
    gate.release()
    for f in doomed:
        exc = f.exception(WAIT_S)
        assert isinstance(exc, Unavailable)
        assert "the database refused the write: disk I/O error" in str(exc)
    assert repo.writes == writes_before + 1  # one group commit, refused as a whole
    assert _canon(w.snapshot(STREAM)) == before
    assert _reads(repo).streams.stats() == stats_before
    assert list(_reads(repo).events.iter_events()) == events_before
    w_fresh, _ = open_writer(db, start=False)
    assert _canon(w_fresh.snapshot(STREAM)) == before

    # The next insert works and takes the vertex and id the failed one would have had.
    [rec] = _insert(w, xs[21])
    assert rec["vertex"] == 21
    assert rec["id"] == held.result()[0]["id"] + 1
    assert w.answer(open_q[1], "cup", None).result(WAIT_S)["changed"] >= 1
    assert _reads(repo).streams.stats()["objects"] == stats_before["objects"] + 1


def test_a_crashed_feature_worker_fails_only_its_insert(
    tmp_path: Path, open_writer: Opener
) -> None:
    w, repo = open_writer(tmp_path / "w.db")
    _insert(w, *_vectors(3, seed=4))
    before = _reads(repo).streams.stats()
    broken: Future[Any] = Future()
    broken.set_exception(RuntimeError("worker died"))
    f = w.insert([_obj(np.zeros(D, np.float32)), NewObject(stream=STREAM, vector=broken)])
    exc = f.exception(WAIT_S)
    assert isinstance(exc, Unavailable)
    assert "feature extraction failed" in str(exc)
    assert _reads(repo).streams.stats() == before
    assert _insert(w, np.zeros(D, np.float32))[0]["vertex"] == 3


def test_many_inserts_share_one_commit_and_keep_their_order(
    tmp_path: Path, open_writer: Opener
) -> None:
    gate = Gate()
    w, repo = open_writer(tmp_path / "group.db", publish=gate)
    xs = _vectors(201, seed=5)
    gate.hold_next()
    first = w.insert([_obj(xs[0])])
    gate.wait_held()
    futures = [w.insert([_obj(x)]) for x in xs[1:]]
    assert not any(f.done() for f in futures)
    gate.release()
    recs = [f.result(WAIT_S)[0] for f in futures]
    assert [r["vertex"] for r in recs] == list(range(1, 201))
    ids = [first.result()[0]["id"], *(r["id"] for r in recs)]
    assert ids == sorted(set(ids))
    assert repo.writes == 2  # the first insert, then the 200 queued behind it
    assert _reads(repo).streams.stats()["objects"] == 201


def test_a_group_commit_holds_at_most_commit_batch_commands(
    tmp_path: Path, open_writer: Opener
) -> None:
    gate = Gate()
    w, repo = open_writer(tmp_path / "small-groups.db", publish=gate, commit_batch=64)
    xs = _vectors(201, seed=6)
    gate.hold_next()
    w.insert([_obj(xs[0])])
    gate.wait_held()
    futures = [w.insert([_obj(x)]) for x in xs[1:]]
    gate.release()
    assert [f.result(WAIT_S)[0]["vertex"] for f in futures] == list(range(1, 201))
    assert repo.writes == 1 + 4  # 64 + 64 + 64 + 8


def test_refused_commands_in_a_group_change_nothing(tmp_path: Path, open_writer: Opener) -> None:
    gate = Gate()
    w, repo = open_writer(tmp_path / "mixed.db", publish=gate)
    xs = _vectors(4, seed=7)
    answered = _insert(w, xs[0])[0]["query_id"]
    w.answer(answered, "mug", None).result(WAIT_S)
    gate.hold_next()
    _ = w.insert([_obj(xs[1])])
    gate.wait_held()
    n_events = len(gate.events)
    futures = [
        w.insert([_obj(xs[2])]),
        w.answer(999, "mug", None),
        w.answer(answered, "cup", None),
        w.insert([_obj(np.zeros(D + 1, np.float32))]),
        w.set_label(999, "mug", None),
        w.insert([_obj(xs[3])]),
    ]
    gate.release()
    assert futures[0].result(WAIT_S)[0]["vertex"] == 2
    assert isinstance(futures[1].exception(WAIT_S), NotFound)
    assert isinstance(futures[2].exception(WAIT_S), Conflict)
    assert isinstance(futures[3].exception(WAIT_S), DimensionMismatchError)
    assert isinstance(futures[4].exception(WAIT_S), NotFound)
    assert futures[5].result(WAIT_S)[0]["vertex"] == 3
    assert repo.writes == 4  # insert, answer, the held insert, then one group of six
    created = [e for e in gate.events[n_events:] if e["type"] == "object.created"]
    assert [e["data"]["vertex"] for e in created] == [2, 3]
    assert _reads(repo).streams.stats()["objects"] == 4
    assert w.snapshot(STREAM)["human"] == {1: "mug"}


def test_event_ids_increase_and_the_log_holds_what_was_published(
    tmp_path: Path, open_writer: Opener
) -> None:
    gate = Gate()
    w, repo = open_writer(tmp_path / "events.db", publish=gate)
    _fill(w)
    _human_session(w, repo)
    _insert(w, *_vectors(10, seed=9))
    w.insert([_obj(np.zeros(D + 2, np.float32))]).exception(WAIT_S)  # refused: no event
    w.stop()
    ids = [e["id"] for e in gate.events]
    assert ids == list(range(1, len(ids) + 1))
    types = {e["type"] for e in gate.events}
    assert {"object.created", "query.created", "query.answered", "labels.changed"} <= types
    assert "cluster.changed" in types
    assert list(_reads(repo).events.iter_events()) == gate.events
    assert _reads(repo).streams.stats()["last_event_id"] == ids[-1]


def test_a_correction_names_the_query_whose_answer_it_changes(
    tmp_path: Path, open_writer: Opener
) -> None:
    gate = Gate()
    w, repo = open_writer(tmp_path / "relabel.db", publish=gate)
    _fill(w)
    snap = w.snapshot(STREAM)
    (center, qid), *_ = snap["open"].items()
    satellite = next(oid for oid, c in zip(snap["ids"], snap["center"], strict=True) if c != oid)
    w.answer(qid, "mug", None).result(WAIT_S)

    def relabel(oid: int, label: str | None) -> list[dict[str, Any]]:
        seen = len(gate.events)
        w.set_label(oid, label, None).result(WAIT_S)
        return [e["data"] for e in gate.events[seen:] if e["type"] == "labels.changed"]

    [fixed] = relabel(center, "cup")
    assert (fixed["cause"], fixed["query_id"]) == ("relabel", qid)
    assert {"object_id": center, "label": "cup", "source": "human", "confidence": None} in fixed[
        "changes"
    ]
    assert _reads(repo).queries.get_query(qid)["answer"] == "cup"
    assert relabel(center, "cup") == []  # the same label again: nothing changes
    [other] = relabel(satellite, "spoon")  # no query of its own
    assert (other["cause"], other["query_id"]) == ("relabel", None)
    [undo] = relabel(center, None)
    assert (undo["cause"], undo["query_id"]) == ("undo", None)
    w.stop()


def test_stop_finishes_what_is_queued_then_refuses(tmp_path: Path, open_writer: Opener) -> None:
    gate = Gate()
    w, repo = open_writer(tmp_path / "stop.db", publish=gate)
    xs = _vectors(6, seed=10)
    gate.hold_next()
    w.insert([_obj(xs[0])])
    gate.wait_held()
    queued = [w.insert([_obj(x)]) for x in xs[1:]]
    stopper = threading.Thread(target=w.stop)
    stopper.start()
    gate.release()
    stopper.join(WAIT_S)
    assert not stopper.is_alive()
    assert [f.result(0)[0]["vertex"] for f in queued] == [1, 2, 3, 4, 5]
    assert _reads(repo).streams.stats()["objects"] == 6
    late = w.insert([_obj(xs[0])])
    assert isinstance(late.exception(0), Unavailable)


def test_stored_labels_and_queue_sizes_follow_the_graph(
    tmp_path: Path, open_writer: Opener
) -> None:
    """After moves, dissolutions, answers, corrections and undos, every stored row is current."""
    w, repo = open_writer(tmp_path / "derived.db")
    xs = _vectors(120, seed=11)
    for x in xs[:60]:
        _insert(w, x)
    user = _human_session(w, repo)
    for x in xs[60:100]:
        _insert(w, x)
    for qid in list(w.snapshot(STREAM)["open"].values())[:2]:
        w.answer(qid, "late", user).result(WAIT_S)
    for i in range(100, 120, 4):
        _insert(w, *xs[i : i + 4])
    w.stop()

    snap = w.snapshot(STREAM)
    center_of = dict(zip(snap["ids"], snap["center"], strict=True))
    stored = {
        r["id"]: r for r in _reads(repo).objects.list_objects(stream=STREAM, after=0, limit=1000)
    }
    assert sorted(stored) == snap["ids"]
    wrong = []
    for oid in snap["ids"]:
        mem = w.object_record(oid)
        row = stored[oid]
        got = {
            "role": "center" if row["role"] == 1 else "satellite",
            "cluster": row["center_id"],
            "label": row["label"],
            "label_source": row["label_source"],
        }
        want = {k: mem[k] for k in got}
        if got != want:
            wrong.append((oid, got, want))
    assert wrong == []
    for oid, label in snap["human"].items():
        assert (stored[oid]["label"], stored[oid]["label_source"]) == (label, "human")

    pending, _ = _reads(repo).queries.list_queries(
        status="pending", stream=STREAM, limit=1000, offset=0
    )
    assert {q["object_id"]: q["id"] for q in pending} == snap["open"]
    for q in pending:
        members = [u for u, c in center_of.items() if c == q["object_id"]]
        unlabelled = [u for u in members if u not in snap["human"]]
        assert q["cluster_size"] == len(unlabelled), q
    # Every withdrawn query's object is no longer a center.
    withdrawn, n = _reads(repo).queries.list_queries(
        status="withdrawn", stream=STREAM, limit=1000, offset=0
    )
    assert n > 0
    assert all(center_of[q["object_id"]] != q["object_id"] for q in withdrawn)


def test_an_active_stream_predicts_with_confidence_and_keeps_its_questions(
    tmp_path: Path, open_writer: Opener
) -> None:
    gate = Gate()
    w, repo = open_writer(tmp_path / "a.db", publish=gate, learner="active", budget=0.2)
    xs = _vectors(60, seed=5)
    for i in range(0, 60, 4):
        _insert(w, *xs[i : i + 4])
    created = [e for e in gate.events if e["type"] == "query.created"]
    assert 5 <= len(created) <= 20  # about 20 % of 60, steered
    assert not [e for e in gate.events if e["type"] == "query.withdrawn"]
    user = Accounts(repo.engine).add_user("sup", "supervisor", "not-a-real-hash")
    # The queue hands out the most valuable question first.
    first = w.claim(STREAM, user).result(WAIT_S)
    rows, _ = _reads(repo).queries.list_queries(
        status="pending", stream=STREAM, limit=100, offset=0
    )
    assert first["priority"] == max(r["priority"] for r in rows)
    gate.events.clear()
    w.answer(first["id"], "mug", user).result(WAIT_S)
    [changed] = [e for e in gate.events if e["type"] == "labels.changed"]
    sources = {c["source"] for c in changed["data"]["changes"]}
    assert sources == {"human", "predicted"}
    for c in changed["data"]["changes"]:
        assert c["label"] == "mug"
        assert (c["confidence"] == 1.0) if c["source"] == "human" else 0 < c["confidence"] <= 1
        stored = _reads(repo).objects.get_object(c["object_id"])
        assert stored is not None
        assert (stored["label_source"], stored["label_confidence"]) == (
            c["source"],
            c["confidence"],
        )


def _stored_stream(repo: Repository, name: str) -> dict[str, Any]:
    [row] = [r for r in _table(repo, "streams") if r["name"] == name]
    return row


def test_a_refused_configure_changes_nothing_in_memory_or_in_the_store(
    tmp_path: Path, open_writer: Opener
) -> None:
    from app.services.labelset import LabelSet

    gate = Gate()
    w, repo = open_writer(tmp_path / "c.db", publish=gate)  # the paper's method
    qid = _insert(w, *_vectors(3, seed=9))[0]["query_id"]
    w.answer(qid, "mug", None).result(WAIT_S)
    before, stored, n_events = (
        w._streams[STREAM].labels,
        _stored_stream(repo, STREAM),
        len(gate.events),
    )
    wider = LabelSet.from_json(stored["label_set"]).grown("cup")
    for kw in ({"learner": "active"}, {"budget": 0.3}):
        refused = w.configure(STREAM, labels=wider, archived=True, **kw).exception(WAIT_S)
        assert isinstance(refused, Conflict)
    assert w._streams[STREAM].labels == before
    assert not w._streams[STREAM].archived
    assert _stored_stream(repo, STREAM) == stored
    assert len(gate.events) == n_events
    # The same edit alone goes through, and a reload of the stream alone keeps it.
    w.configure(STREAM, labels=wider, archived=True).result(WAIT_S)
    w.stop()
    st = w._streams[STREAM]
    assert w._reload_streams({st.id})
    assert w._streams[STREAM] is not st
    assert (w._streams[STREAM].labels, w._streams[STREAM].archived) == (wider, True)


def test_a_batch_measured_ahead_stores_exactly_what_one_at_a_time_does(
    tmp_path: Path, open_writer: Opener, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The default learner's coarse pass from the start (COARSE_MIN_WORK 0, 64 dims), so
    # that the writer's hint (Sessions.prepare) measures each group of queued inserts in
    # one pass; then the same commands with the hint switched off.
    from app.services.apply import Sessions
    from oscl_core.labelling import active

    monkeypatch.setattr(active, "COARSE_MIN_WORK", 0)
    means = np.random.default_rng(7).normal(0.0, 3.0, (5, 64))
    rng = np.random.default_rng(8)
    xs = [
        (means[rng.integers(5)] + rng.normal(0.0, 0.5, 64)).astype(np.float32) for _ in range(240)
    ]
    measured_ahead: list[bool] = []
    original = active.ActiveLearner._bounds

    def counting(self: active.ActiveLearner, x: np.ndarray) -> Any:
        measured_ahead.append(bool(self._ahead))
        return original(self, x)

    monkeypatch.setattr(active.ActiveLearner, "_bounds", counting)

    def run(db: Path) -> dict[str, list[dict[str, Any]]]:
        gate = Gate()
        w, repo = open_writer(db, publish=gate, learner="active", budget=0.2)
        for i in range(0, 240, 40):
            gate.hold_next()
            first = w.insert([_obj(xs[i])])
            gate.wait_held()  # the next 39 queue up: one batch
            rest = [w.insert([_obj(x)]) for x in xs[i + 1 : i + 40]]
            gate.release()
            for f in [first, *rest]:
                f.result(WAIT_S)
        w.stop()
        return {t: _table(repo, t) for t in ("objects", "queries", "object_neighbours")}

    ahead = run(tmp_path / "ahead.db")
    assert sum(measured_ahead) > 100
    monkeypatch.setattr(Sessions, "prepare", lambda self, commands: None)
    measured_ahead.clear()
    plain = run(tmp_path / "plain.db")
    assert not any(measured_ahead)
    assert ahead == plain
    assert len(ahead["queries"]) > 10

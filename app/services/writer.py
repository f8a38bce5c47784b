"""The single writer: every mutation of the learning loop, in order, with group commit.

One thread owns the learners (a clusterer is not thread-safe) and applies the
commands the routes submit — insert objects, answer a query, relabel or undo, lease
a query — strictly in submission order. It drains whatever is queued (up to
``commit_batch`` commands), applies them to the in-memory learners while staging
the rows they change in a :class:`~app.db.repository.WriteSet`, writes that in one
transaction, and only then resolves the commands' futures and publishes their
events: a robot is acknowledged once its object is durably stored, and one fsync
serves many objects (group commit).

If the commit fails (disk full, read-only file, database unreachable), the
in-memory learners are ahead of the store: they are rebuilt from the store, which
still holds the last committed graph, and every command of the batch fails with
:class:`~app.errors.Unavailable` naming the fault (:mod:`app.db.faults`). If the
store cannot even be read back, the writer keeps no learners and marks itself
stale: each later batch first tries the reload again, and fails whole (503) while
it cannot, so a command never runs on learners that differ from the store. The
thread itself never ends on an error; :attr:`Writer.health` tells ``/healthz`` and
the log (one line when a fault episode begins, one when it ends) how writes go.
A command that is refused (bad dimension, answered query) changes nothing: the core
validates before it mutates, and the writer checks before it calls the core.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import Future
from dataclasses import dataclass, field
from datetime import datetime, timedelta
from typing import Any

import numpy as np
from numpy.typing import NDArray

from oscl_core.active import ActiveLearner
from oscl_core.events import InsertEvent, Role
from oscl_core.exceptions import DimensionMismatchError, InvalidInputError, OsclError
from oscl_core.exemplar import ExemplarClusterer
from oscl_core.learner import Label, LabelChange, Learner

from ..db.faults import StoreFault, StoreHealth, classify, sqlite_folder
from ..db.repository import Repository, WriteSet, aware, utcnow
from ..errors import Conflict, NotFound, ServiceError, Unavailable
from ..settings import Settings
from .labelset import LabelSet

__all__ = ["NewObject", "Writer"]

log = logging.getLogger("oscl.writer")
# While writes fail and nothing is queued, the store is tried this often (seconds).
PROBE_EVERY_S = 5.0
FEATURE_DTYPE = "float32"


@dataclass
class NewObject:
    """One object to insert; ``vector`` may still be computing in a worker process."""

    stream: str
    vector: NDArray[Any] | Future[NDArray[np.float32]]
    kind: str = "features"
    source_ref: str | None = None
    ground_truth: str | None = None
    media: Sequence[tuple[str, str, bytes]] = ()  # (name, content type, bytes)


@dataclass
class _Suggestion:
    label: str
    similarity: float
    center: int  # vertex of the answered center


@dataclass
class _Query:
    id: int
    center: int  # vertex
    status: str
    cluster_size: int = 0
    suggestion: _Suggestion | None = None
    leased_by: int | None = None
    lease_expires: datetime | None = None
    priority: float | None = None  # the queue order (active streams); None: cluster_size


@dataclass
class _Stream:
    id: int
    name: str
    learner: Learner | ActiveLearner
    ids: list[int]  # vertex → object id
    queries: dict[int, _Query] = field(default_factory=dict)  # query id → query
    open_query: dict[int, int] = field(default_factory=dict)  # center vertex → pending query id
    answered_query: dict[int, int] = field(default_factory=dict)  # center vertex → its answer
    # vertex → an imported pre-annotation (labels:import kind "suggestion"): the guess
    # its query shows before any answered neighbour's.
    given: dict[int, str] = field(default_factory=dict)
    labels: LabelSet = field(default_factory=LabelSet)  # what answers are normalised by
    archived: bool = False  # takes no new objects

    @property
    def clusterer(self) -> ExemplarClusterer:
        c = self.learner.clusterer
        assert isinstance(c, ExemplarClusterer)
        return c

    @property
    def active(self) -> ActiveLearner | None:
        """The default learner's extra rules apply (queries about any object, kept
        when clusters change, ordered by expected gain), or None for the paper's."""
        return self.learner if isinstance(self.learner, ActiveLearner) else None


@dataclass
class _Command:
    kind: str
    args: dict[str, Any]
    future: Future[Any] = field(default_factory=Future)


class Writer:
    """The one thread that mutates the learners and writes the learning loop's rows.

    Parameters
    ----------
    repo : the store.
    settings : learning parameters for new streams, lease time, batch size.
    publish : called (from the writer thread) with each committed batch's events.
    """

    def __init__(
        self,
        repo: Repository,
        settings: Settings,
        publish: Callable[[list[dict[str, Any]]], None] | None = None,
    ) -> None:
        self.repo = repo
        self.settings = settings
        self.publish = publish or (lambda events: None)
        self._queue: queue.Queue[_Command | None] = queue.Queue()
        self._thread: threading.Thread | None = None
        self._streams: dict[str, _Stream] = {}
        self._where: dict[int, tuple[_Stream, int]] = {}  # object id → (stream, vertex)
        self._query_stream: dict[int, _Stream] = {}
        self._next: dict[str, int] = {}
        self.loaded_s = 0.0
        self.health = StoreHealth("writes to the database", log)
        self._folder = sqlite_folder(repo.engine)
        # Set while memory may differ from the store (a failed reload): the error to answer.
        self._stale: Unavailable | None = None
        # Set once another writer took the store over (app.db.ownership): every later
        # command fails with it, and /healthz reports the writer down.
        self.fenced: Unavailable | None = None
        self.probe_s = PROBE_EVERY_S

    # ------------------------------------------------------------ lifecycle
    def load(self) -> None:
        """Rebuild every stream's learner from the store (no insertion is re-run)."""
        t0 = time.perf_counter()
        self._streams.clear()
        self._where.clear()
        self._query_stream.clear()
        self._next = self.repo.next_ids()
        for row in self.repo.streams():
            st = self._load_stream(row)
            st.labels = LabelSet.from_json(row.get("label_set"))
            st.archived = row.get("archived_at") is not None
            self._streams[st.name] = st
        self.loaded_s = time.perf_counter() - t0

    def _load_stream(self, row: dict[str, Any]) -> _Stream:
        params = json.loads(row["params"])
        learner_params = params.pop("learner", None)  # absent: a stream of the paper's method
        if row["dim"] is None:  # set up empty (POST /streams), never posted to: its settings
            fresh = ExemplarClusterer(**params)
            if learner_params is not None and learner_params.pop("kind") == ActiveLearner.name:
                return _Stream(row["id"], row["name"], ActiveLearner(fresh, **learner_params), [])
            return _Stream(row["id"], row["name"], Learner(fresh), [])
        g = self.repo.load_graph(row["id"], row["dim"], params.get("dtype", FEATURE_DTYPE))
        vertex = {int(oid): v for v, oid in enumerate(g.ids.tolist())}
        center = np.array([vertex[int(c)] for c in g.center_ids.tolist()], dtype=np.int64)
        human_v = sorted(vertex[oid] for oid in g.human)
        state = {
            "clusterer.class": np.array("ExemplarClusterer"),
            "clusterer.version": np.array(1),
            "clusterer.params": np.array(json.dumps(params, sort_keys=True)),
            "clusterer.X": g.X,
            "clusterer.center": center,
            "clusterer.stored": g.stored,
            "clusterer.queried": g.queried,
            "learner.human_vertex": np.array(human_v, dtype=np.int64),
            "learner.human_label": np.array([g.human[int(g.ids[v])] for v in human_v], dtype=str),
            "learner.propagation": np.array(json.dumps({"propagation": "center-copy"})),
        }
        learner: Learner | ActiveLearner
        active = learner_params is not None and learner_params.pop("kind") == ActiveLearner.name
        if active:
            sub = {k.split(".", 1)[1]: v for k, v in state.items() if k.startswith("clusterer.")}
            human = {v: g.human[int(g.ids[v])] for v in human_v}
            learner = ActiveLearner.restore(
                ExemplarClusterer.from_state(sub),
                human,
                g.queried,
                row.get("learner_state"),
                **(learner_params or {}),
            )
        else:
            learner = Learner.from_state(state)
        st = _Stream(row["id"], row["name"], learner, g.ids.tolist())
        for v, oid in enumerate(st.ids):
            self._where[oid] = (st, v)
        st.given = {vertex[o]: lab for o, lab in self.repo.preannotations(row["id"]).items()}
        for q in self.repo.load_queries(row["id"]):
            qs = _Query(int(q["id"]), vertex[int(q["object_id"])], q["status"], q["cluster_size"])
            qs.priority = q.get("priority")
            if q["suggested_label"] is not None and q["suggested_from"] in vertex:
                sim = q["suggested_similarity"]  # NULL: not finite (a pre-annotation's)
                qs.suggestion = _Suggestion(
                    q["suggested_label"],
                    float("nan") if sim is None else sim,
                    vertex[q["suggested_from"]],
                )
            qs.leased_by, qs.lease_expires = q["leased_by"], aware(q["lease_expires_at"])
            st.queries[qs.id] = qs
            self._query_stream[qs.id] = st
            if qs.status == "pending":
                st.open_query[qs.center] = qs.id
            elif qs.status == "answered":
                st.answered_query[qs.center] = qs.id
        return st

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="oscl-writer", daemon=True)
        self._thread.start()
        # Streams from before label sets (migration 0004) may carry several spellings of
        # one label: the first command relabels them to their label's name, as a set edit.
        for st in list(self._streams.values()):
            if st.labels.mapping(st.learner.human_labels().values()):
                self.configure(st.name, labels=st.labels)

    def stop(self, timeout: float = 30.0) -> None:
        """Finish what is queued, then stop the thread."""
        if self._thread is None:
            return
        self._queue.put(None)
        self._thread.join(timeout)
        self._thread = None

    @property
    def backlog(self) -> int:
        return self._queue.qsize()

    @property
    def running(self) -> bool:
        """Whether the writer thread is alive (it ends only by :meth:`stop`)."""
        return self._thread is not None and self._thread.is_alive()

    # -------------------------------------------------------------- submit
    def submit(self, kind: str, **args: Any) -> Future[Any]:
        cmd = _Command(kind, args)
        if self._thread is None:
            cmd.future.set_exception(Unavailable("the service is shutting down"))
        else:
            self._queue.put(cmd)
        return cmd.future

    def insert(self, objects: Sequence[NewObject]) -> Future[list[dict[str, Any]]]:
        """Insert objects in order, all or none; resolves to their public records."""
        return self.submit("insert", objects=list(objects))

    def answer(self, query_id: int, label: str, user_id: int | None) -> Future[dict[str, Any]]:
        return self.submit("answer", query_id=query_id, label=label, user_id=user_id)

    def set_label(
        self, object_id: int, label: str | None, user_id: int | None
    ) -> Future[dict[str, Any]]:
        """A human label for any object (relabel), or ``None`` to withdraw it (undo)."""
        return self.submit("set_label", object_id=object_id, label=label, user_id=user_id)

    def label_many(
        self, labels: Sequence[tuple[int, str]], user_id: int | None
    ) -> Future[dict[str, Any]]:
        """Human labels for several objects in one command, all or none (split a cluster)."""
        return self.submit("label_many", labels=list(labels), user_id=user_id)

    def claim(self, stream: str | None, user_id: int, skip: Sequence[int] = ()) -> Future[Any]:
        return self.submit("claim", stream=stream, user_id=user_id, skip=set(skip))

    def release(self, query_id: int, user_id: int) -> Future[Any]:
        return self.submit("release", query_id=query_id, user_id=user_id)

    def configure(
        self,
        stream: str,
        learner: str | None = None,
        budget: float | None = None,
        labels: LabelSet | None = None,
        archived: bool | None = None,
    ) -> Future[dict[str, Any]]:
        """Create a stream with its own learner, budget and label set, or change a
        stream's budget, label set or archived state."""
        return self.submit(
            "configure",
            stream=stream,
            learner=learner,
            budget=budget,
            labels=labels,
            archived=archived,
        )

    def rename_label(
        self, stream: str, old: str, new: str, merge: bool, user_id: int | None
    ) -> Future[dict[str, Any]]:
        """Rename a label of a stream's set (``merge``: fold it into the existing label
        ``new``); every object that carries it is relabelled, and the change pushed."""
        return self.submit(
            "rename_label", stream=stream, old=old, new=new, merge=merge, user_id=user_id
        )

    def import_labels(
        self, items: Sequence[tuple[int, str, str]], user_id: int | None
    ) -> Future[dict[str, Any]]:
        """``(object id, label, "human" | "suggestion")`` rows, applied all or none."""
        return self.submit("import_labels", items=list(items), user_id=user_id)

    def lease(self, query_id: int, user_id: int) -> Future[Any]:
        """Lease one given query to ``user_id`` (409 if it is not pending or held by another)."""
        return self.submit("lease", query_id=query_id, user_id=user_id)

    # -------------------------------------------------------------- reading
    def stream_names(self) -> list[str]:
        return list(self._streams)

    # ------------------------------------------------------------ the loop
    def _run(self) -> None:
        import numba

        most = int(getattr(numba.config, "NUMBA_NUM_THREADS", 1))
        numba.set_num_threads(min(self.settings.writer_threads, most))
        while True:
            faulty = self._stale is not None or self.health.fault is not None
            try:
                first = self._queue.get(timeout=self.probe_s if faulty else None)
            except queue.Empty:
                self._probe()
                continue
            if first is None:
                return
            batch = [first]
            stop = False
            while len(batch) < self.settings.commit_batch:
                try:
                    nxt = self._queue.get_nowait()
                except queue.Empty:
                    break
                if nxt is None:
                    stop = True
                    break
                batch.append(nxt)
            try:
                self._apply_batch(batch)
            except Exception as exc:  # a bug in the failure path itself: keep the thread
                log.exception("the writer could not finish a batch")
                self._stale = Unavailable(f"internal error in the writer: {exc!r}")
                self._fail(batch, self._stale)
            if stop:
                return

    def _probe(self) -> None:
        """With a fault episode on and no command coming, try the store unasked, so that
        ``/healthz`` and the log see the fault end without waiting for the next write
        (and a stale writer has its learners back before the next command)."""
        try:
            if self._stale is not None and not self._reload():
                return
            self.repo.probe_write()
        except Exception as exc:
            self.health.failed(classify(exc, self._folder))
        else:
            self.health.succeeded()

    def _apply_batch(self, batch: list[_Command]) -> None:
        if self.fenced is not None:
            self._fail(batch, self.fenced)
            return
        if self._stale is not None and not self._reload():
            self._fail(batch, self._stale)
            return
        staged = self._stage(batch)
        if staged is None:
            return
        ws, results = staged
        if ws:
            try:
                self.repo.write(ws)
            except Exception as exc:
                log.debug("group commit of %d commands failed", len(batch), exc_info=True)
                fault = classify(exc, self._folder)
                if fault.kind == "content":
                    self._isolate(batch, ws, fault)
                    return
                if not self._store_failed(batch, ws, fault):
                    return
            else:
                self.health.succeeded()
        self._settle(results, ws)

    def _stage(
        self, batch: list[_Command]
    ) -> tuple[WriteSet, list[tuple[_Command, Any, BaseException | None]]] | None:
        """Apply ``batch`` to the learners, staging its rows; ``None`` after a bug (failed)."""
        ws = WriteSet()
        results: list[tuple[_Command, Any, BaseException | None]] = []
        for cmd in batch:
            mark = _mark(ws)
            try:
                result = getattr(self, f"_do_{cmd.kind}")(ws, **cmd.args)
                results.append((cmd, result, None))
            except (ServiceError, OsclError) as exc:
                _rollback_to(ws, mark)
                results.append((cmd, None, exc))
            except BaseException as exc:  # a bug: the learners may be half-updated
                log.exception("writer command %s failed", cmd.kind)
                self._recover(batch, Unavailable(f"internal error in {cmd.kind}: {exc!r}"))
                return None
        return ws, results

    def _settle(
        self, results: list[tuple[_Command, Any, BaseException | None]], ws: WriteSet
    ) -> None:
        """Resolve the futures of a stored batch, then publish its events."""
        for cmd, result, err in results:
            if err is None:
                cmd.future.set_result(result)
            else:
                cmd.future.set_exception(err)
        if ws.pushed:
            try:
                self.publish(ws.pushed)
            except Exception:  # pushing is best effort; the log holds every event
                log.exception("publishing events failed")

    def _store_failed(self, batch: list[_Command], ws: WriteSet, fault: StoreFault) -> bool:
        """A commit failed on the store itself: recover; whether the store holds it anyway."""
        self.health.failed(fault)
        error = Unavailable(fault.describe(), retry_after=fault.retry_after)
        if fault.kind == "taken-over":
            # Fenced: nothing of the batch is stored, and no later one may be.
            self.fenced = Unavailable(
                f"{fault.describe()}; this server takes no more writes",
                retry_after=fault.retry_after,
            )
            error = self.fenced
        if not self._recover(batch, error, ws.marker):
            return False
        log.warning(
            "a group commit of %d commands reported failure but the store holds it; acknowledged",
            len(batch),
        )
        self.health.succeeded()
        return True

    def _isolate(self, batch: list[_Command], ws: WriteSet, fault: StoreFault) -> None:
        """A group commit the database refused for the values of one of its commands (a
        constraint, a value out of range): that command fails alone, the others go through.

        A statement refused for its values rolls its transaction back (a deferred
        constraint fails the COMMIT itself), so nothing of the batch is stored, and only
        the streams the batch touched ran ahead of the store: those are reloaded. Then
        each command is applied and committed again on its own, in submission order; one
        the database refuses again fails with a 422 naming what was refused, and its
        streams are reloaded once more. A command is acknowledged only once its own
        transaction is stored, and memory equals the store after each. A storage fault
        on the way fails the rest as it fails a batch. This is not a store fault: the
        health of writes does not change.
        """
        log.warning(
            "the database refused the content of a group commit of %d commands (%s); "
            "committing them one by one",
            len(batch),
            fault.cause,
        )
        if not self._reload_streams(self._touched(ws, batch)):
            self._fail(batch, self._stale or Unavailable(fault.describe()))
            return
        if len(batch) == 1:
            batch[0].future.set_exception(_refusal(batch[0], fault))
            return
        for i, cmd in enumerate(batch):
            if self.fenced is not None or self._stale is not None:
                self._fail(batch[i:], self.fenced or self._stale or Unavailable("stale"))
                return
            staged = self._stage([cmd])
            if staged is None:  # a bug: that command failed, memory was reloaded
                continue
            one, results = staged
            if one:
                try:
                    self.repo.write(one)
                except Exception as exc:
                    log.debug("the commit of one %s command failed", cmd.kind, exc_info=True)
                    again = classify(exc, self._folder)
                    if again.kind == "content":
                        if not self._reload_streams(self._touched(one, [cmd])):
                            self._fail(batch[i:], self._stale or Unavailable(again.describe()))
                            return
                        cmd.future.set_exception(_refusal(cmd, again))
                        continue
                    if not self._store_failed(batch[i:], one, again):
                        return
                else:
                    self.health.succeeded()
            self._settle(results, one)

    def _touched(self, ws: WriteSet, batch: list[_Command]) -> set[int]:
        """The ids of the streams whose learners ``batch`` changed, from the rows it staged
        (every change of a learner stages a row) and the streams its commands name."""
        ids = {r["id"] for r in ws.streams} | set(ws.stream_updates)
        for rows in (ws.objects, ws.queries, ws.events):
            ids.update(r["stream_id"] for r in rows if r["stream_id"] is not None)
        for oid in [*ws.object_updates, *(a["object_id"] for a in ws.answers)]:
            where = self._where.get(oid)
            if where is not None:
                ids.add(where[0].id)
        for qid in ws.query_updates:
            st = self._query_stream.get(qid)
            if st is not None:
                ids.add(st.id)
        names: set[str] = set()
        for cmd in batch:
            if cmd.kind == "insert":
                names.update(o.stream for o in cmd.args["objects"])
            elif cmd.args.get("stream") is not None:
                names.add(cmd.args["stream"])
        ids.update(self._streams[n].id for n in names if n in self._streams)
        return ids

    def _reload_streams(self, ids: set[int]) -> bool:
        """Rebuild these streams' learners from the store (and the next ids); the others
        are as stored. A stream the store does not hold goes. False (stale) as
        :meth:`_reload` if the store cannot be read."""
        gone = [st for st in self._streams.values() if st.id in ids]
        for st in gone:
            del self._streams[st.name]
            for oid in st.ids:
                self._where.pop(oid, None)
            for qid in st.queries:
                self._query_stream.pop(qid, None)
        try:
            self._next = self.repo.next_ids()
            for row in self.repo.streams():
                if row["id"] in ids:
                    st = self._load_stream(row)
                    self._streams[st.name] = st
        except Exception as exc:
            log.debug("reloading %d streams failed", len(ids), exc_info=True)
            self._streams, self._where, self._query_stream = {}, {}, {}
            fault = classify(exc, self._folder)
            self.health.failed(fault)
            self._stale = Unavailable(fault.describe(), retry_after=fault.retry_after)
            return False
        return True

    def _recover(
        self, batch: list[_Command], error: Unavailable, marker: str | None = None
    ) -> bool:
        """After a failed batch, make memory equal to the store; fail the batch unless it is there.

        The futures fail only once the reload is done: a caller that sees the error
        (and retries, or reads the state) finds memory equal to the store again. A
        commit may fail after the database made it durable (the connection cut while
        COMMIT was answered): if the store holds ``marker``, which the batch wrote in
        its own transaction, it holds the whole transaction, and the batch succeeded
        (True). Counts prove nothing: another writer's rows advance them too. A marker
        that cannot be read leaves the outcome unknown, and the batch fails.
        """
        self._stale = error
        if self._reload() and marker is not None:
            try:
                if self.repo.committed(marker):
                    return True
            except Exception as exc:
                log.debug("reading the commit marker failed", exc_info=True)
                self.health.failed(classify(exc, self._folder))
        self._fail(batch, error)
        return False

    def _reload(self) -> bool:
        """Rebuild the learners from the store; if it cannot be read, keep none (stale)."""
        # Drop the learners that ran ahead of the store before building their successors.
        self._streams, self._where, self._query_stream = {}, {}, {}
        try:
            self.load()
        except Exception as exc:
            log.debug("reloading the graph failed", exc_info=True)
            self._streams, self._where, self._query_stream = {}, {}, {}
            fault = classify(exc, self._folder)
            self.health.failed(fault)
            self._stale = Unavailable(fault.describe(), retry_after=fault.retry_after)
            return False
        self._stale = None
        return True

    @staticmethod
    def _fail(batch: list[_Command], error: ServiceError) -> None:
        for cmd in batch:
            if not cmd.future.done():
                cmd.future.set_exception(error)

    def _alloc(self, table: str) -> int:
        i = self._next[table]
        self._next[table] = i + 1
        return i

    def _event(
        self,
        ws: WriteSet,
        st: _Stream | None,
        type_: str,
        data: dict[str, Any],
        *,
        event_id: int | None = None,
        at: int | None = None,
    ) -> None:
        """Stage an event (``event_id``/``at``: an id reserved earlier, and its list position)."""
        if event_id is None:
            event_id = self._alloc("events")
        now = utcnow()
        pos = len(ws.events) if at is None else at
        ws.events.insert(
            pos,
            {
                "id": event_id,
                "stream_id": None if st is None else st.id,
                "type": type_,
                "data": json.dumps(data, separators=(",", ":"), allow_nan=False),
                "created_at": now,
            },
        )
        ws.pushed.insert(
            pos,
            {
                "id": event_id,
                "type": type_,
                "stream": None if st is None else st.name,
                "time": now.isoformat(),
                "data": data,
            },
        )

    # ------------------------------------------------------------ insert
    def _stream(
        self,
        ws: WriteSet,
        name: str,
        dim: int | None,
        learner_kind: str | None = None,
        budget: float | None = None,
    ) -> _Stream:
        st = self._streams.get(name)
        if st is not None:
            return st
        s = self.settings
        learner_kind = learner_kind or s.learner
        budget = s.budget if budget is None else budget
        clusterer = ExemplarClusterer(
            omega=s.omega,
            q=s.q,
            tau_omega=s.tau,
            tau_q=s.tau,
            kernel=s.kernel,
            xi=s.xi,
            sigma=s.sigma,
            dtype=FEATURE_DTYPE,
        )
        learner: Learner | ActiveLearner
        if learner_kind == ActiveLearner.name:
            learner = ActiveLearner(clusterer, budget=budget)
        else:
            learner = Learner(clusterer)
        st = _Stream(self._alloc("streams"), name, learner, [])
        ws.streams.append(
            {
                "id": st.id,
                "name": name,
                "params": _stream_params(st),
                "learner_state": None,
                "dim": dim,
                "created_at": utcnow(),
            }
        )
        self._streams[name] = st
        return st

    def _do_insert(self, ws: WriteSet, objects: list[NewObject]) -> list[dict[str, Any]]:
        vectors = [self._vector(o) for o in objects]
        # Validate the whole request before the first insertion (all or nothing).
        dims: dict[str, int] = {}
        for i, (o, x) in enumerate(zip(objects, vectors, strict=True)):
            st = self._streams.get(o.stream)
            if st is not None and st.archived:
                raise Conflict(
                    f"stream {o.stream!r} is archived and takes no new objects (an admin "
                    f'un-archives it: PATCH /api/v1/streams/{o.stream} {{"archived": false}})'
                )
            known = None if st is None else st.clusterer.dim  # None: created empty
            want = dims.setdefault(o.stream, x.shape[0] if known is None else known)
            if x.shape[0] != want:
                where = f"object {i}: " if len(objects) > 1 else ""
                raise DimensionMismatchError(
                    f"{where}stream {o.stream!r} holds {want}-dimensional vectors, got {x.shape[0]}"
                )
            if not np.isfinite(x).all():
                raise InvalidInputError(f"object {i}: the vector is not finite in float32")
        out: list[dict[str, Any]] = []
        try:
            for o, x in zip(objects, vectors, strict=True):
                st = self._stream(ws, o.stream, x.shape[0])
                out.append(self._insert_one(ws, st, o, x))
        except OsclError as exc:
            # Checked above, so this is a bug: the learners may be half-updated.
            raise RuntimeError(f"insertion failed after validation: {exc}") from exc
        return out

    def _vector(self, o: NewObject) -> NDArray[np.float32]:
        if isinstance(o.vector, Future):
            try:
                x = o.vector.result()
            except (OsclError, ServiceError):
                raise
            except Exception as exc:
                raise Unavailable(f"feature extraction failed: {_short(exc)}") from exc
        else:
            x = o.vector
        with np.errstate(over="ignore", invalid="ignore"):  # beyond float32 → inf, refused
            return np.ascontiguousarray(x, dtype=np.float32).reshape(-1)

    def _insert_one(
        self, ws: WriteSet, st: _Stream, o: NewObject, x: NDArray[np.float32]
    ) -> dict[str, Any]:
        lr, cl = st.learner, st.clusterer
        ins = lr.insert(x)
        ev = ins.event
        # object.created comes first among this insertion's events: reserve its place.
        slot, created_id = len(ws.events), self._alloc("events")
        v = ev.vertex
        oid = self._alloc("objects")
        st.ids.append(oid)
        self._where[oid] = (st, v)
        now = utcnow()
        ws.objects.append(
            {
                "id": oid,
                "stream_id": st.id,
                "vertex": v,
                "kind": o.kind,
                "role": int(ev.role),
                "center_id": st.ids[ev.center],
                "stored_delta": None if ev.role == Role.CENTER else cl.stored_delta(v),
                "queried": v in ev.queries,
                "label": ins.label.value,
                "label_source": ins.label.source,
                "label_confidence": ins.label.confidence,
                "labelled_by": None,
                "source_ref": o.source_ref,
                "ground_truth": o.ground_truth,
                "created_at": now,
            }
        )
        ws.features.append({"object_id": oid, "dtype": FEATURE_DTYPE, "data": x.tobytes()})
        ws.media.extend(
            {"object_id": oid, "name": n, "content_type": ct, "data": data}
            for n, ct, data in o.media
        )
        self._apply_graph_changes(ws, st, ev)
        query_id = None
        for qv in ev.queries:
            q = self._open_query(ws, st, qv)
            if qv == v:
                query_id = q.id
            if qv != v:
                ws.update_object(st.ids[qv], queried=True)
        self._changed_labels(ws, st, [c for c in ins.changes if c.vertex != v], "insert", None)
        if st.active is not None:
            ws.update_stream(st.id, learner_state=st.active.controller_state())
        if v == 0:  # a stream created empty learns its dimension from its first object
            ws.update_stream(st.id, dim=int(x.shape[0]))
        public = self._public_object(st, v, oid, o, now, query_id)
        self._event(ws, st, "object.created", public, event_id=created_id, at=slot)
        return public

    def _apply_graph_changes(self, ws: WriteSet, st: _Stream, ev: InsertEvent) -> None:
        cl, ids = st.clusterer, st.ids
        affected = {ev.center}
        for m in ev.moved:
            ws.update_object(
                ids[m.vertex], center_id=ids[m.target], stored_delta=cl.stored_delta(m.vertex)
            )
            affected.update((m.source, m.target))
        for d in ev.dissolved:
            ws.update_object(
                ids[d.center],
                role=int(Role.SATELLITE),
                center_id=ids[d.target],
                stored_delta=cl.stored_delta(d.center),
            )
            affected.add(d.target)
            if st.active is not None:
                continue  # its questions are about objects, not clusters: they stay
            qid = st.open_query.pop(d.center, None)
            if qid is not None:
                q = st.queries[qid]
                q.status, q.leased_by, q.lease_expires = "withdrawn", None, None
                ws.update_query(qid, status="withdrawn", leased_by=None, lease_expires_at=None)
                self._event(
                    ws,
                    st,
                    "query.withdrawn",
                    {"query_id": qid, "object_id": ids[d.center], "cluster": ids[d.target]},
                )
            if st.answered_query.get(d.center) is not None:  # (paper's method only)
                # An answered center is no longer a center: suggestions drawn from it go.
                self._resuggest_from(ws, st, d.center)
        sizes = self._resize(ws, st, affected - {-1})
        if ev.moved or ev.dissolved or sizes:
            self._event(
                ws,
                st,
                "cluster.changed",
                {
                    "moves": [
                        {
                            "object_id": ids[m.vertex],
                            "from": ids[m.source] if m.source >= 0 else None,
                            "to": ids[m.target],
                        }
                        for m in ev.moved
                    ],
                    "dissolved": [
                        {"object_id": ids[d.center], "into": ids[d.target]} for d in ev.dissolved
                    ],
                    "queries": sizes,
                },
            )

    def _unlabelled(self, st: _Stream, vertex: int, human: Mapping[int, str] | None = None) -> int:
        """Members of a vertex's cluster without a human label: what answering a
        center labels (for the default learner, an estimate of what an answer reaches).
        ``human``: the learner's human labels, when the caller already has them."""
        if human is None:
            human = st.learner.human_labels()
        center = st.clusterer.center_of(vertex)
        members = [*st.clusterer.satellites(center), center]
        return sum(1 for u in members if u not in human)

    def _resize(self, ws: WriteSet, st: _Stream, centers: set[int]) -> list[dict[str, int]]:
        sizes = []
        cl = st.clusterer
        if st.active is not None:  # queries about any member of these clusters
            # Walk the clusters' members or the open queries, whichever is fewer: every
            # insertion comes here, and both grow with the stream.
            live = [c for c in centers if cl.center_of(c) == c]
            if sum(cl.cluster_size(c) for c in live) < len(st.open_query):
                found = (v for c in live for v in (c, *cl.satellites(c)) if v in st.open_query)
            else:
                found = (v for v in st.open_query if cl.center_of(v) in centers)
            qids = [st.open_query[v] for v in sorted(found)]
        else:
            qids = [st.open_query[c] for c in sorted(centers) if c in st.open_query]
        human = st.learner.human_labels() if qids else {}
        for qid in qids:
            q = st.queries[qid]
            size = self._unlabelled(st, q.center, human)
            if size != q.cluster_size:
                q.cluster_size = size
                ws.update_query(qid, cluster_size=size)
                sizes.append({"query_id": qid, "cluster_size": size})
        return sizes

    def _open_query(self, ws: WriteSet, st: _Stream, center: int) -> _Query:
        q = _Query(self._alloc("queries"), center, "pending", self._unlabelled(st, center))
        q.suggestion = self._best_answered(st, center)
        if st.active is not None:
            q.priority = st.active.value(center)
        st.queries[q.id] = q
        st.open_query[center] = q.id
        self._query_stream[q.id] = st
        ws.queries.append(
            {
                "id": q.id,
                "stream_id": st.id,
                "object_id": st.ids[center],
                "status": "pending",
                "cluster_size": q.cluster_size,
                "priority": q.priority,
                **self._suggestion_columns(st, q.suggestion),
                "created_at": utcnow(),
            }
        )
        self._event(ws, st, "query.created", self._public_query(st, q))
        return q

    # ------------------------------------------------------- suggestions
    def _answered_centers(self, st: _Stream) -> list[int]:
        """Where suggestions come from: answered centers (every answer, for the default
        learner, which labels from the nearest answers wherever they are)."""
        cl = st.clusterer
        if st.active is not None:
            return sorted(st.learner.human_labels())
        return [v for v in st.learner.human_labels() if cl.center_of(v) == v]

    def _best_answered(self, st: _Stream, center: int) -> _Suggestion | None:
        """The label of the answered center most similar to ``center`` (a guess), or
        the pre-annotation imported for ``center`` itself (similarity NaN: none measured)."""
        if center in st.given:
            return _Suggestion(st.given[center], float("nan"), center)
        answered = self._answered_centers(st)
        if not answered:
            return None
        cl = st.clusterer
        X = cl.features()
        s = cl.kernel.similarity(X[center], X, np.array(answered, dtype=np.int64))
        k = int(np.argmax(s))
        return _Suggestion(st.learner.human_labels()[answered[k]], float(s[k]), answered[k])

    def _suggestion_columns(self, st: _Stream, s: _Suggestion | None) -> dict[str, Any]:
        if s is None:
            return {"suggested_label": None, "suggested_similarity": None, "suggested_from": None}
        sim = s.similarity if np.isfinite(s.similarity) else None
        return {
            "suggested_label": s.label,
            "suggested_similarity": sim,
            "suggested_from": st.ids[s.center],
        }

    def _suggest_from(self, ws: WriteSet, st: _Stream, center: int, label: str) -> None:
        """A newly answered center may be the best guess for other pending queries."""
        pending = [st.queries[q] for q in st.open_query.values()]
        if not pending:
            return
        cl = st.clusterer
        X = cl.features()
        rows = np.array([q.center for q in pending], dtype=np.int64)
        sims = cl.kernel.similarity(X[center], X, rows)
        for q, s in zip(pending, sims.tolist(), strict=True):
            if q.suggestion is None or s > q.suggestion.similarity or q.suggestion.center == center:
                q.suggestion = _Suggestion(label, s, center)
                ws.update_query(q.id, **self._suggestion_columns(st, q.suggestion))

    def _resuggest_from(self, ws: WriteSet, st: _Stream, center: int) -> None:
        """Recompute the guesses that came from ``center`` (its label changed or went)."""
        for qid in st.open_query.values():
            q = st.queries[qid]
            if q.suggestion is not None and q.suggestion.center == center:
                q.suggestion = self._best_answered(st, q.center)
                ws.update_query(q.id, **self._suggestion_columns(st, q.suggestion))

    # ------------------------------------------------------------ labels
    def _changed_labels(
        self,
        ws: WriteSet,
        st: _Stream,
        changes: Sequence[LabelChange],
        cause: str,
        query_id: int | None,
        user_id: int | None = None,
        extra: dict[str, Any] | None = None,
    ) -> None:
        """Store and push label changes (``extra``: more of the event, pushed even
        without a change: a rename of a label no object carries yet)."""
        if not changes and extra is None:
            return
        for c in changes:
            ws.update_object(
                st.ids[c.vertex],
                label=c.new.value,
                label_source=c.new.source,
                label_confidence=c.new.confidence,
            )
            if extra is None:  # (a rename keeps who gave the label)
                ws.update_object(
                    st.ids[c.vertex], labelled_by=user_id if c.new.source == "human" else None
                )
        self._event(
            ws,
            st,
            "labels.changed",
            {
                "cause": cause,
                "query_id": query_id,
                "changes": [
                    {
                        "object_id": st.ids[c.vertex],
                        "label": c.new.value,
                        "source": c.new.source,
                        "confidence": c.new.confidence,
                    }
                    for c in changes
                ],
                **(extra or {}),
            },
        )

    def _do_answer(
        self, ws: WriteSet, query_id: int, label: str, user_id: int | None
    ) -> dict[str, Any]:
        st = self._query_stream.get(query_id)
        if st is None:
            raise NotFound(f"no query {query_id}")
        q = st.queries[query_id]
        if q.status == "answered":
            raise Conflict(f"query {query_id} was already answered; relabel its object instead")
        if q.status == "withdrawn":
            center = st.ids[st.clusterer.center_of(q.center)]
            raise Conflict(
                f"query {query_id} was withdrawn: its center joined the cluster of object {center}"
            )
        _check_lease(q, user_id)
        changed = self._label_center(ws, st, q, label, user_id, "answer")
        return {"query": self._public_query(st, q), "changed": changed}

    def _label_center(
        self, ws: WriteSet, st: _Stream, q: _Query, label: str, user_id: int | None, cause: str
    ) -> int:
        """Answer a pending query: label its center, propagate, close the query."""
        label = self._in_set(ws, st, label)
        changes = st.learner.answer(q.center, label)
        now = utcnow()
        q.status, q.leased_by, q.lease_expires = "answered", None, None
        st.open_query.pop(q.center, None)
        st.answered_query[q.center] = q.id
        ws.update_query(
            q.id,
            status="answered",
            answer=label,
            answered_by=user_id,
            answered_at=now,
            leased_by=None,
            lease_expires_at=None,
        )
        ws.answers.append(
            {
                "id": self._alloc("answers"),
                "object_id": st.ids[q.center],
                "query_id": q.id,
                "user_id": user_id,
                "action": cause,
                "label": label,
                "created_at": now,
            }
        )
        self._event(
            ws,
            st,
            "query.answered",
            {"query_id": q.id, "object_id": st.ids[q.center], "label": label, "user_id": user_id},
        )
        self._changed_labels(ws, st, changes, cause, q.id, user_id)
        self._suggest_from(ws, st, q.center, label)
        return len(changes)

    def _do_set_label(
        self,
        ws: WriteSet,
        object_id: int,
        label: str | None,
        user_id: int | None,
    ) -> dict[str, Any]:
        where = self._where.get(object_id)
        if where is None:
            raise NotFound(f"no object {object_id}")
        st, v = where
        cl, lr = st.clusterer, st.learner
        qid = st.open_query.get(v)
        if label is not None and qid is not None:
            # Labelling a center with an open query answers that query (so its lease holds).
            _check_lease(st.queries[qid], user_id)
            changed = self._label_center(ws, st, st.queries[qid], label, user_id, "relabel")
            return {"object": self.object_record(object_id), "changed": changed}
        now = utcnow()
        if label is None:
            if v not in lr.human_labels():
                raise Conflict(f"object {object_id} has no human label to undo")
            changes = lr.forget(v)
        else:
            label = self._in_set(ws, st, label)
            changes = lr.answer(v, label)
            if v in st.answered_query:
                ws.update_query(st.answered_query[v], answer=label)
        ws.answers.append(
            {
                "id": self._alloc("answers"),
                "object_id": object_id,
                "query_id": st.answered_query.get(v),
                "user_id": user_id,
                "action": "undo" if label is None else "relabel",
                "label": label,
                "created_at": now,
            }
        )
        is_center = cl.center_of(v) == v
        if label is None and v in st.answered_query and (is_center or st.active is not None):
            # Undoing a center's answer puts its question back in the queue.
            aq = st.queries[st.answered_query.pop(v)]
            aq.status, aq.cluster_size = "pending", self._unlabelled(st, v)
            aq.suggestion = self._best_answered(st, v)
            if st.active is not None:
                aq.priority = st.active.value(v)
            st.open_query[v] = aq.id
            ws.update_query(
                aq.id,
                status="pending",
                answer=None,
                answered_by=None,
                answered_at=None,
                cluster_size=aq.cluster_size,
                priority=aq.priority,
                **self._suggestion_columns(st, aq.suggestion),
            )
            self._event(ws, st, "query.reopened", self._public_query(st, aq))
        elif label is None:
            st.answered_query.pop(v, None)
        # A correction names the query whose answer it changed (the center's own label
        # is among the changes then), so the log says so too.
        relabelled = label is not None and any(c.vertex == v for c in changes)
        corrected = st.answered_query.get(v) if relabelled else None
        cause = "undo" if label is None else "relabel"
        self._changed_labels(ws, st, changes, cause, corrected, user_id)
        if is_center or st.active is not None:
            if label is None:
                self._resuggest_from(ws, st, v)
            else:
                self._suggest_from(ws, st, v, label)
        else:
            self._resize(ws, st, {cl.center_of(v)})
        return {"object": self.object_record(object_id), "changed": len(changes)}

    def _do_import_labels(
        self, ws: WriteSet, items: list[tuple[int, str, str]], user_id: int | None
    ) -> dict[str, Any]:
        """Known labels (as a supervisor's relabels: they propagate and are pushed) and
        pre-annotations (the guess a query shows), checked whole before any is applied."""
        for oid, _, _ in items:
            where = self._where.get(oid)
            if where is None:
                raise NotFound(f"no object {oid}")
            qid = where[0].open_query.get(where[1])
            if qid is not None:
                _check_lease(where[0].queries[qid], user_id)
        human: dict[str, dict[int, str]] = {}  # per stream, as the rows apply
        out = {"human": 0, "suggestions": 0, "unchanged": 0, "changed": 0}
        for oid, label, kind in items:
            st, v = self._where[oid]
            known = human.get(st.name)
            if known is None:  # copied once per stream, not per row
                known = human[st.name] = st.learner.human_labels()
            try:
                if kind == "suggestion" and v in known:
                    out["unchanged"] += 1  # a person said what it is: no guess needed
                elif kind == "suggestion":
                    self._preannotate(ws, st, v, label, user_id)
                    out["suggestions"] += 1
                elif known.get(v) == label:
                    out["unchanged"] += 1
                else:
                    out["changed"] += self._do_set_label(ws, oid, label, user_id)["changed"]
                    known[v] = label
                    out["human"] += 1
            except (ServiceError, OsclError) as exc:
                # Earlier rows already changed the learners: not a refusal (which keeps
                # them) but a failure, so that the batch reloads them from the store.
                raise RuntimeError(f"import stopped at object {oid}: {exc}") from exc
        return out

    def _preannotate(
        self, ws: WriteSet, st: _Stream, v: int, label: str, user_id: int | None
    ) -> None:
        st.given[v] = label
        ws.answers.append(
            {
                "id": self._alloc("answers"),
                "object_id": st.ids[v],
                "query_id": None,
                "user_id": user_id,
                "action": "suggest",
                "label": label,
                "created_at": utcnow(),
            }
        )
        qid = st.open_query.get(v)
        if qid is not None:
            q = st.queries[qid]
            q.suggestion = _Suggestion(label, float("nan"), v)
            ws.update_query(q.id, **self._suggestion_columns(st, q.suggestion))

    def _do_label_many(
        self, ws: WriteSet, labels: list[tuple[int, str]], user_id: int | None
    ) -> dict[str, Any]:
        # Every check of _do_set_label first: the learners change only if all items can.
        for object_id, _ in labels:
            where = self._where.get(object_id)
            if where is None:
                raise NotFound(f"no object {object_id}")
            st, v = where
            if (qid := st.open_query.get(v)) is not None:
                _check_lease(st.queries[qid], user_id)
        done = [self._do_set_label(ws, oid, label, user_id) for oid, label in labels]
        return {"objects": [d["object"] for d in done], "changed": sum(d["changed"] for d in done)}

    # ------------------------------------------------------------ streams
    def _do_configure(
        self,
        ws: WriteSet,
        stream: str,
        learner: str | None,
        budget: float | None,
        labels: LabelSet | None = None,
        archived: bool | None = None,
    ) -> dict[str, Any]:
        st = self._streams.get(stream)
        if st is None:
            if budget is not None and (learner or self.settings.learner) != ActiveLearner.name:
                raise InvalidInputError("a budget applies to the default learner ('active') only")
            st = self._stream(ws, stream, None, learner, budget)
            if labels is not None:
                self._set_labels(ws, st, labels, "label_set", None)
            if archived:
                self._archive(ws, st, True)
            return stream_record(st.name, st.learner, len(st.ids))
        if labels is not None:
            self._set_labels(ws, st, labels, "label_set", None)
        if archived is not None:
            self._archive(ws, st, archived)
        kind = ActiveLearner.name if st.active is not None else "exemplar"
        if learner is not None and learner != kind:
            raise Conflict(f"stream {stream!r} uses the {kind} learner; a stream keeps its learner")
        if budget is not None:
            if st.active is None:
                raise Conflict(f"stream {stream!r} uses the paper's method, which has no budget")
            st.active.set_params(budget=budget)
            ws.update_stream(st.id, params=_stream_params(st))
        return stream_record(st.name, st.learner, len(st.ids))

    def _archive(self, ws: WriteSet, st: _Stream, archived: bool) -> None:
        if st.archived == archived:
            return
        st.archived = archived
        ws.update_stream(st.id, archived_at=utcnow() if archived else None)
        self._event(ws, st, "stream.archived" if archived else "stream.unarchived", {})

    # ------------------------------------------------------------ labels sets
    def _in_set(self, ws: WriteSet, st: _Stream, label: str) -> str:
        """An answer's label as the store keeps it: its label's name in the stream's
        set, which grows by it if it is new there (a closed set refuses it: 422)."""
        grown = st.labels.grown(label)
        if grown is not st.labels:
            st.labels = grown
            ws.update_stream(st.id, label_set=grown.to_json())
        return st.labels.canonical(label)

    def _set_labels(
        self, ws: WriteSet, st: _Stream, labels: LabelSet, cause: str, user_id: int | None
    ) -> int:
        """Adopt a new label set; every human label it names otherwise (a new alias, a
        rename, a merge) is relabelled to its label's name. Returns the labels changed.

        A label in use cannot leave the set (merge it into another instead), and a
        closed set must hold every label in use: objects never carry a label their
        stream's set does not know."""
        human = st.learner.human_labels()
        used: dict[str, int] = {}
        for lab in human.values():
            used[lab] = used.get(lab, 0) + 1
        for lab, n in sorted(used.items()):
            if labels.find(lab) is None and (st.labels.find(lab) is not None or labels.closed):
                raise Conflict(
                    f"label {lab!r} is the human label of {n} object(s) of stream "
                    f"{st.name!r}; merge it into another label instead of removing it"
                )
        mapping = labels.mapping(used)
        changes = st.learner.rename(mapping)
        st.labels = labels
        ws.update_stream(st.id, label_set=labels.to_json())
        # What else holds label names: the queries' answers and guesses, pre-annotations.
        for v, lab in st.given.items():
            st.given[v] = mapping.get(lab, lab)
        for q in st.queries.values():
            if q.suggestion is not None and q.suggestion.label in mapping:
                q.suggestion.label = mapping[q.suggestion.label]
                ws.update_query(q.id, suggested_label=q.suggestion.label)
        for v, qid in st.answered_query.items():
            if human.get(v) in mapping:
                ws.update_query(qid, answer=mapping[human[v]])
        self._changed_labels(
            ws,
            st,
            changes,
            cause,
            None,
            user_id,
            extra={"renamed": mapping, "label_set": labels.public()},
        )
        return len(changes)

    def _do_rename_label(
        self, ws: WriteSet, stream: str, old: str, new: str, merge: bool, user_id: int | None
    ) -> dict[str, Any]:
        st = self._streams.get(stream)
        if st is None:
            raise NotFound(f"no stream {stream!r}")
        labels = st.labels.merged(old, new) if merge else st.labels.renamed(old, new)
        changed = self._set_labels(ws, st, labels, "merge" if merge else "rename", user_id)
        return {"changed": changed, "label_set": labels.public()}

    # ------------------------------------------------------------ leases
    def _do_claim(
        self, ws: WriteSet, stream: str | None, user_id: int, skip: set[int]
    ) -> dict[str, Any] | None:
        now = utcnow()
        if stream is not None and stream not in self._streams:
            return None  # nothing to lease there; keep the caller's current lease
        streams = (
            [self._streams[stream]]
            if stream is not None
            else [st for st in self._streams.values() if not st.archived]
        )
        best: tuple[float, int, _Stream, _Query] | None = None
        for st in streams:
            for qid in st.open_query.values():
                q = st.queries[qid]
                if q.id in skip:
                    continue
                if q.leased_by not in (None, user_id) and q.lease_expires and q.lease_expires > now:
                    continue
                gain = self._gain(ws, st, q)
                if best is None or (gain, -q.id) > (best[0], best[1]):
                    best = (gain, -q.id, st, q)
        # One lease per supervisor: claiming the next query releases the previous one.
        for st in self._streams.values():
            for qid in st.open_query.values():
                q = st.queries[qid]
                if q.leased_by == user_id and (best is None or q is not best[3]):
                    q.leased_by, q.lease_expires = None, None
                    ws.update_query(q.id, leased_by=None, lease_expires_at=None)
        if best is None:
            return None
        st, q = best[2], best[3]
        q.leased_by = user_id
        q.lease_expires = now + timedelta(seconds=self.settings.lease_s)
        ws.update_query(q.id, leased_by=user_id, lease_expires_at=q.lease_expires)
        return self._public_query(st, q)

    def _gain(self, ws: WriteSet, st: _Stream, q: _Query) -> float:
        """The queue's order as of now: the default learner's
        :meth:`~oscl_core.active.ActiveLearner.value`, else the cluster size."""
        if st.active is None:
            return float(q.cluster_size)
        gain = st.active.value(q.center)
        if q.priority is None or abs(gain - q.priority) > 1e-3 * max(1.0, q.priority):
            q.priority = gain
            ws.update_query(q.id, priority=gain)
        return gain

    def _do_lease(self, ws: WriteSet, query_id: int, user_id: int) -> dict[str, Any]:
        st = self._query_stream.get(query_id)
        if st is None:
            raise NotFound(f"no query {query_id}")
        q = st.queries[query_id]
        if q.status != "pending":
            raise Conflict(f"query {query_id} is {q.status}, not pending")
        _check_lease(q, user_id)
        # One lease per supervisor, as with claim: the previous one goes back to the queue.
        for other in self._streams.values():
            for qid in other.open_query.values():
                held = other.queries[qid]
                if held.leased_by == user_id and held is not q:
                    held.leased_by, held.lease_expires = None, None
                    ws.update_query(held.id, leased_by=None, lease_expires_at=None)
        q.leased_by = user_id
        q.lease_expires = utcnow() + timedelta(seconds=self.settings.lease_s)
        ws.update_query(q.id, leased_by=user_id, lease_expires_at=q.lease_expires)
        return self._public_query(st, q)

    def _do_release(self, ws: WriteSet, query_id: int, user_id: int) -> dict[str, Any]:
        st = self._query_stream.get(query_id)
        if st is None:
            raise NotFound(f"no query {query_id}")
        q = st.queries[query_id]
        if q.leased_by == user_id:
            q.leased_by, q.lease_expires = None, None
            ws.update_query(q.id, leased_by=None, lease_expires_at=None)
        return self._public_query(st, q)

    # ------------------------------------------------------------ records
    def _public_query(self, st: _Stream, q: _Query) -> dict[str, Any]:
        s = q.suggestion
        return {
            "id": q.id,
            "stream": st.name,
            "object_id": st.ids[q.center],
            "status": q.status,
            "cluster_size": q.cluster_size,
            "priority": q.priority if q.priority is not None else float(q.cluster_size),
            "suggested": None
            if s is None
            else {
                "label": s.label,
                "similarity": s.similarity if np.isfinite(s.similarity) else None,
                "from_object": st.ids[s.center],
            },
            "lease_expires_at": None if q.lease_expires is None else q.lease_expires.isoformat(),
        }

    def _public_object(
        self,
        st: _Stream,
        v: int,
        oid: int,
        o: NewObject,
        created: datetime,
        query_id: int | None,
    ) -> dict[str, Any]:
        cl, lr = st.clusterer, st.learner
        lab: Label = lr.label(v)
        center = cl.center_of(v)
        suggested = None
        if lab.source == "pending":
            qid = st.open_query.get(center)
            s = st.queries[qid].suggestion if qid is not None else None
            if s is not None:
                suggested = {
                    "label": s.label,
                    "similarity": s.similarity if np.isfinite(s.similarity) else None,
                    "from_object": st.ids[s.center],
                }
        return {
            "id": oid,
            "stream": st.name,
            "vertex": v,
            "kind": o.kind,
            "role": str(cl.role(v)),
            "cluster": st.ids[center],
            "label": lab.value,
            "label_source": lab.source,
            "label_confidence": lab.confidence,
            "suggested": suggested,
            "query_id": query_id,
            "source_ref": o.source_ref,
            "created_at": created.isoformat(),
        }

    def object_record(self, object_id: int) -> dict[str, Any]:
        """The in-memory view of one object (writer thread only)."""
        st, v = self._where[object_id]
        cl, lr = st.clusterer, st.learner
        lab = lr.label(v)
        return {
            "id": object_id,
            "stream": st.name,
            "vertex": v,
            "role": str(cl.role(v)),
            "cluster": st.ids[cl.center_of(v)],
            "label": lab.value,
            "label_source": lab.source,
            "label_confidence": lab.confidence,
        }

    # ---------------------------------------------- for tests and benchmarks
    def snapshot(self, stream: str) -> dict[str, Any]:
        """The in-memory graph of a stream as plain lists (compare with a reload)."""
        st = self._streams[stream]
        cl = st.clusterer
        return {
            "ids": list(st.ids),
            "center": [st.ids[c] for c in cl.partition().tolist()],
            "stored": [cl.stored_delta(v) for v in range(len(cl))],
            "human": {st.ids[v]: lab for v, lab in st.learner.human_labels().items()},
            "open": {st.ids[c]: q for c, q in st.open_query.items()},
            "labels": [(lab.value, lab.source, lab.confidence) for lab in st.learner.labels()],
            "learner": None if st.active is None else st.active.controller_state(),
        }


def _stream_params(st: _Stream) -> str:
    """A stream's stored parameters: its clusterer's, and its learner's under "learner"."""
    params: dict[str, Any] = st.clusterer.get_params()
    if st.active is not None:
        params["learner"] = {"kind": st.active.name, **st.active.get_params()}
    return json.dumps(params, sort_keys=True)


def stream_record(name: str, learner: Learner | ActiveLearner, objects: int) -> dict[str, Any]:
    """The public view of a stream's settings."""
    active = learner if isinstance(learner, ActiveLearner) else None
    return {
        "name": name,
        "learner": "exemplar" if active is None else active.name,
        "budget": None if active is None else active.budget,
        "objects": objects,
        "queries": learner.n_queries,
    }


def _check_lease(q: _Query, user_id: int | None) -> None:
    """Refuse to answer a query that another supervisor holds an unexpired lease on."""
    if q.leased_by not in (None, user_id) and q.lease_expires and q.lease_expires > utcnow():
        raise Conflict(
            f"query {q.id} is leased by another supervisor until {q.lease_expires.isoformat()}"
        )


def _mark(ws: WriteSet) -> dict[str, int]:
    return {
        "streams": len(ws.streams),
        "objects": len(ws.objects),
        "features": len(ws.features),
        "media": len(ws.media),
        "queries": len(ws.queries),
        "answers": len(ws.answers),
        "events": len(ws.events),
        "pushed": len(ws.pushed),
    }


def _rollback_to(ws: WriteSet, mark: dict[str, int]) -> None:
    """Drop rows a refused command staged (it raised before mutating anything else)."""
    for name, n in mark.items():
        del getattr(ws, name)[n:]


_WHAT = {
    "insert": "the objects",
    "answer": "the answer",
    "set_label": "the label",
    "configure": "the stream's settings",
    "claim": "the lease",
    "lease": "the lease",
    "release": "the lease",
}


def _refusal(cmd: _Command, fault: StoreFault) -> InvalidInputError:
    """The 422 of a command whose values the database refused, in the database's words."""
    return InvalidInputError(
        f"the database refused {_WHAT.get(cmd.kind, 'the request')}: {fault.cause}"
    )


def _short(exc: BaseException) -> str:
    text = str(getattr(exc, "orig", exc)) or type(exc).__name__
    return text.splitlines()[0][:200]

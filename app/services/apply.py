"""Every stream's session, and the writer's commands applied to them.

:class:`Sessions` holds one :class:`~oscl_core.session.StreamSession` per stream,
finds the one an object or a query belongs to, hands out the ids the writer
assigns (drawn from the store: :mod:`app.db.ids`), loads the sessions from the
store, and applies a :mod:`~app.services.commands` record: the few rules that span
streams (a request's objects validated together before the first is inserted, one
lease per supervisor across all streams, all-or-none imports) and the session's for
the rest. It returns the command's result and the typed changes the writer stages;
it writes nothing itself.

Leases: with one process (role ``all``) they live here, in the sessions, and reach
the store through the group commits. Beside API replicas (role ``writer``; the
replicas claim in the store, :mod:`app.db.claims`) the store's lease rows are the
truth: a claim, lease or release that reaches the writer is done in the store too
(the sessions keep no lease), and an answer or a label for a query another
supervisor holds in the store is refused (409), as the sessions refuse one they hold.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from concurrent.futures import Future
from datetime import datetime, timedelta
from typing import Any, assert_never

import numpy as np
from numpy.typing import NDArray

from oscl_core.cluster.exemplar import ExemplarClusterer
from oscl_core.exceptions import DimensionMismatchError, InvalidInputError, OsclError
from oscl_core.labelling.active import ActiveLearner
from oscl_core.labelling.learner import Learner
from oscl_core.session import (
    Change,
    SessionConflict,
    StreamSession,
    UnknownItemError,
    stored_params,
)
from oscl_core.session import changes as ch
from oscl_core.session.queue import Query

from ..db.claims import QueryClaims
from ..db.ids import StoreIds
from ..db.repository import Repository
from ..errors import Conflict, NotFound, ServiceError, Unavailable
from ..settings import Settings
from .commands import (
    Answer,
    Claim,
    Command,
    Configure,
    ImportLabels,
    Insert,
    LabelMany,
    Lease,
    NewObject,
    Release,
    RenameLabel,
    SetLabel,
)
from .labelset import LabelSet
from .loading import FEATURE_DTYPE, restore_stream

__all__ = ["Sessions"]

Applied = tuple[Any, list[Change]]


class Sessions:
    """The sessions of every stream, by name, and the commands that change them."""

    def __init__(self, repo: Repository, settings: Settings) -> None:
        self.repo = repo
        self.settings = settings
        self.by_name: dict[str, StreamSession] = {}
        self.ids = StoreIds(repo)
        # The leases in the store (beside API replicas), else None: in the sessions.
        self.claims = QueryClaims(repo.engine, settings.lease_s) if settings.role != "all" else None

    def alloc(self, table: str) -> int:
        """The next id of ``table`` (streams, objects, queries, answers, events), from
        the store (:mod:`app.db.ids`); raises :class:`~app.db.ids.IdsUnavailable`."""
        return self.ids(table)

    def clear(self) -> None:
        self.by_name = {}

    def of_object(self, object_id: int) -> StreamSession:
        for st in self.by_name.values():
            if object_id in st.vertex:
                return st
        raise NotFound(f"no object {object_id}")

    def of_query(self, query_id: int) -> StreamSession:
        for st in self.by_name.values():
            if query_id in st.queries:
                return st
        raise NotFound(f"no query {query_id}")

    # ------------------------------------------------------------- loading
    def load(self, only: set[int] | None = None) -> None:
        """Rebuild the sessions from the store (``only``: of these stream ids; the
        others stay as they are, and one the store does not hold goes)."""
        if only is None:
            self.by_name = {}
        else:
            self.by_name = {n: st for n, st in self.by_name.items() if st.id not in only}
        self.ids.reset()
        for row in self.repo.streams():
            if only is None or row["id"] in only:
                st = restore_stream(self.repo, row, self.alloc)
                self.by_name[st.name] = st

    def create(
        self,
        out: list[Change],
        name: str,
        dim: int | None,
        now: datetime,
        learner_kind: str | None = None,
        budget: float | None = None,
    ) -> StreamSession:
        """A new stream with the service's learning parameters."""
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
        st = StreamSession(self.alloc("streams"), name, learner, self.alloc, LabelSet())
        out.append(ch.StreamCreated(st.id, name, stored_params(learner), dim, now))
        self.by_name[name] = st
        return st

    # ------------------------------------------------------------ commands
    def prepare(self, commands: Iterable[Command]) -> None:
        """A hint before a batch of commands: the vectors its insertions bring, per
        stream, so that the default learner measures them in one pass
        (:meth:`~oscl_core.labelling.active.ActiveLearner.prepare`). Objects whose
        features are still being extracted are left out."""
        ahead: dict[str, list[NDArray[Any]]] = {}
        for cmd in commands:
            if not isinstance(cmd, Insert):
                continue
            for o in cmd.objects:
                x = o.vector
                if isinstance(x, Future):
                    if not x.done() or x.cancelled() or x.exception() is not None:
                        continue
                    x = x.result()
                ahead.setdefault(o.stream, []).append(x)
        for name, xs in ahead.items():
            st = self.by_name.get(name)
            if st is not None and st.active is not None:
                st.active.prepare(xs)

    def apply(self, cmd: Command, now: datetime) -> Applied:
        """Apply one command; its result and changes. A refusal changes nothing."""
        try:
            return self._apply(cmd, now)
        except SessionConflict as exc:
            raise Conflict(str(exc)) from exc
        except UnknownItemError as exc:
            raise NotFound(str(exc)) from exc

    def _apply(self, cmd: Command, now: datetime) -> Applied:
        match cmd:
            case Insert():
                return self._insert(cmd.objects, now)
            case Answer():
                st = self.of_query(cmd.query_id)
                self._stored_lease(cmd.query_id, cmd.user_id, now)
                step = st.answer(cmd.query_id, cmd.label, cmd.user_id, now)
                return step.result, step.changes
            case SetLabel():
                st = self.of_object(cmd.object_id)
                self._stored_lease_of(st, cmd.object_id, cmd.user_id, now)
                step = st.set_label(cmd.object_id, cmd.label, cmd.user_id, now)
                return step.result, step.changes
            case LabelMany():
                for oid, _ in cmd.labels:
                    self._stored_lease_of(self.of_object(oid), oid, cmd.user_id, now)
                return self._label_many(cmd.labels, cmd.user_id, now)
            case ImportLabels():
                for oid, _, _ in cmd.items:
                    self._stored_lease_of(self.of_object(oid), oid, cmd.user_id, now)
                return self._import(cmd.items, cmd.user_id, now)
            case Claim() if self.claims is not None:
                return self._in_store(lambda c: c.claim(cmd.user_id, cmd.stream, cmd.skip, now)), []
            case Lease() if self.claims is not None:
                return self._in_store(lambda c: c.lease(cmd.query_id, cmd.user_id, now)), []
            case Release() if self.claims is not None:
                return self._in_store(lambda c: c.release(cmd.query_id, cmd.user_id)), []
            case Claim():
                return self._claim(cmd.stream, cmd.user_id, cmd.skip, now)
            case Lease():
                return self._lease(cmd.query_id, cmd.user_id, now)
            case Release():
                step = self.of_query(cmd.query_id).release(cmd.query_id, cmd.user_id)
                return step.result, step.changes
            case Configure():
                return self._configure(cmd, now)
            case RenameLabel():
                return self._rename(cmd, now)
        assert_never(cmd)

    def _insert(self, objects: Iterable[NewObject], now: datetime) -> Applied:
        objects = list(objects)
        vectors = [_vector(o) for o in objects]
        # Validate the whole request before the first insertion (all or nothing).
        dims: dict[str, int] = {}
        for i, (o, x) in enumerate(zip(objects, vectors, strict=True)):
            st = self.by_name.get(o.stream)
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
        out: list[Change] = []
        records: list[dict[str, Any]] = []
        try:
            for o, x in zip(objects, vectors, strict=True):
                st = self.by_name.get(o.stream) or self.create(out, o.stream, x.shape[0], now)
                step = st.insert(
                    x,
                    now,
                    kind=o.kind,
                    source_ref=o.source_ref,
                    ground_truth=o.ground_truth,
                    media=o.media,
                )
                records.append(step.result)
                out += step.changes
        except OsclError as exc:
            # Checked above, so this is a bug: the learners may be half-updated.
            raise RuntimeError(f"insertion failed after validation: {exc}") from exc
        return records, out

    def _label_many(
        self, labels: Iterable[tuple[int, str]], user_id: int | None, now: datetime
    ) -> Applied:
        # Every check of set_label first: the learners change only if all items can.
        for object_id, label in labels:
            st = self.of_object(object_id)
            st.check_lease_of(object_id, user_id, now)
            st.labels.grown(label)  # (a closed set refuses a label it lacks)
        out: list[Change] = []
        done = []
        for oid, label in labels:
            step = self.of_object(oid).set_label(oid, label, user_id, now)
            done.append(step.result)
            out += step.changes
        result = {
            "objects": [d["object"] for d in done],
            "changed": sum(d["changed"] for d in done),
        }
        return result, out

    def _import(
        self, items: Iterable[tuple[int, str, str]], user_id: int | None, now: datetime
    ) -> Applied:
        """Known labels (as a supervisor's relabels: they propagate and are pushed) and
        pre-annotations (the guess a query shows), checked whole before any is applied.

        Applied in order for ``import_slice_s`` at most (one row at least): the result's
        ``applied`` says how many, and the caller sends the rest in its next command, so
        that a long import does not hold every post and answer of the stream's writer.
        """
        until = time.monotonic() + self.settings.import_slice_s
        for oid, label, _ in items:
            st = self.of_object(oid)
            st.check_lease_of(oid, user_id, now)
            st.labels.canonical(label)  # a closed set refuses a label it lacks
        human: dict[str, dict[int, str]] = {}  # per stream, as the rows apply
        result = {"human": 0, "suggestions": 0, "unchanged": 0, "changed": 0, "applied": 0}
        out: list[Change] = []
        for oid, label, kind in items:
            if result["applied"] and time.monotonic() > until:
                break  # the rest in the caller's next command
            result["applied"] += 1
            st = self.of_object(oid)
            v = st.vertex[oid]
            known = human.get(st.name)
            if known is None:  # copied once per stream, not per row
                known = human[st.name] = st.learner.human_labels()
            try:
                if kind == "suggestion" and v in known:
                    result["unchanged"] += 1  # a person said what it is: no guess needed
                elif kind == "suggestion":
                    out += st.preannotate(oid, label, user_id, now).changes
                    result["suggestions"] += 1
                elif known.get(v) == label:
                    result["unchanged"] += 1
                else:
                    step = st.set_label(oid, label, user_id, now)
                    out += step.changes
                    result["changed"] += step.result["changed"]
                    known[v] = label
                    result["human"] += 1
            except (ServiceError, OsclError) as exc:
                # Earlier rows already changed the learners: not a refusal (which keeps
                # them) but a failure, so that the batch reloads them from the store.
                raise RuntimeError(f"import stopped at object {oid}: {exc}") from exc
        return result, out

    # -------------------------------------------------------------- leases
    def _in_store(self, op: Callable[[QueryClaims], Any]) -> Any:
        """Run a lease operation on the store's rows; the store unreachable is a 503
        (a refusal: the sessions did not change)."""
        assert self.claims is not None
        try:
            return op(self.claims)
        except ServiceError:
            raise
        except Exception as exc:
            raise Unavailable(f"the store's leases cannot be read: {_short(exc)}") from exc

    def _stored_lease(self, query_id: int, user_id: int | None, now: datetime) -> None:
        """Refuse (409) to act on a query another supervisor holds in the store."""
        if self.claims is not None:
            self._in_store(lambda c: c.check(query_id, user_id, now))

    def _stored_lease_of(
        self, st: StreamSession, object_id: int, user_id: int | None, now: datetime
    ) -> None:
        """As :meth:`_stored_lease`, for the open query of an object (if it has one)."""
        if self.claims is not None:
            qid = st.open_query.get(st.vertex_of(object_id))
            if qid is not None:
                self._stored_lease(qid, user_id, now)

    def _until(self, now: datetime) -> datetime:
        return now + timedelta(seconds=self.settings.lease_s)

    def _release_all(self, user_id: int, keep: Query | None) -> list[Change]:
        """One lease per supervisor: leasing a query gives back the one held before."""
        out: list[Change] = []
        for st in self.by_name.values():
            out += st.release_held(user_id, keep)
        return out

    def _claim(
        self, stream: str | None, user_id: int, skip: frozenset[int], now: datetime
    ) -> Applied:
        if stream is not None and stream not in self.by_name:
            return None, []  # nothing to lease there; keep the caller's current lease
        streams = (
            [self.by_name[stream]]
            if stream is not None
            else [st for st in self.by_name.values() if not st.archived]
        )
        out: list[Change] = []
        best: tuple[float, StreamSession, Query] | None = None
        for st in streams:
            step = st.best_free(user_id, set(skip), now)
            out += step.changes
            if step.result is not None:
                gain, q = step.result
                if best is None or (gain, -q.id) > (best[0], -best[2].id):
                    best = (gain, st, q)
        out += self._release_all(user_id, None if best is None else best[2])
        if best is None:
            return None, out
        granted = best[1].grant(best[2], user_id, self._until(now))
        return granted.result, out + granted.changes

    def _lease(self, query_id: int, user_id: int, now: datetime) -> Applied:
        st = self.of_query(query_id)
        q = st.check_leasable(query_id, user_id, now)
        out = self._release_all(user_id, q)
        granted = st.grant(q, user_id, self._until(now))
        return granted.result, out + granted.changes

    # ------------------------------------------------------------- streams
    def _configure(self, cmd: Configure, now: datetime) -> Applied:
        out: list[Change] = []
        st = self.by_name.get(cmd.stream)
        if st is None:
            kind = cmd.learner or self.settings.learner
            if cmd.budget is not None and kind != ActiveLearner.name:
                raise InvalidInputError("a budget applies to the default learner ('active') only")
            st = self.create(out, cmd.stream, None, now, cmd.learner, cmd.budget)
            if cmd.labels is not None:
                out += st.adopt_labels(cmd.labels, "label_set", None, now).changes
            if cmd.archived:
                out += st.set_archived(True, now)
            return st.record(), out
        # Every check first: a refused command changes nothing.
        kind = ActiveLearner.name if st.active is not None else "exemplar"
        if cmd.labels is not None:
            st.check_labels(cmd.labels)
        if cmd.learner is not None and cmd.learner != kind:
            raise Conflict(
                f"stream {cmd.stream!r} uses the {kind} learner; a stream keeps its learner"
            )
        if cmd.budget is not None:
            out += st.set_budget(cmd.budget)  # validated before it changes anything
        if cmd.labels is not None:
            out += st.adopt_labels(cmd.labels, "label_set", None, now).changes
        if cmd.archived is not None:
            out += st.set_archived(cmd.archived, now)
        return st.record(), out

    def _rename(self, cmd: RenameLabel, now: datetime) -> Applied:
        st = self.by_name.get(cmd.stream)
        if st is None:
            raise NotFound(f"no stream {cmd.stream!r}")
        labels = st.labels
        assert isinstance(labels, LabelSet)
        new = labels.merged(cmd.old, cmd.new) if cmd.merge else labels.renamed(cmd.old, cmd.new)
        step = st.adopt_labels(new, "merge" if cmd.merge else "rename", cmd.user_id, now)
        return {"changed": step.result, "label_set": new.public()}, step.changes


def _vector(o: NewObject) -> NDArray[np.float32]:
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


def _short(exc: BaseException) -> str:
    text = str(getattr(exc, "orig", exc)) or type(exc).__name__
    return text.splitlines()[0][:200]

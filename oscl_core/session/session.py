"""One stream's labelling session: a learner, its query queue, its label set.

A :class:`StreamSession` is what a service holds per stream besides plumbing: the
questions it asked (each a :class:`~oscl_core.session.queue.Query` with a guess
and maybe a lease), the answers, the imported pre-annotations and the label set.
Every mutating call validates first, then changes the session and returns a
:class:`Step`: its result and the typed :mod:`~oscl_core.session.changes` a store
writes and a notifier pushes — in order, object and query ids already assigned.

The session knows no thread, database, HTTP or clock: the caller passes ``now``,
and it draws object and query ids from the :class:`IdSource` it was given.

Example
-------
>>> from datetime import UTC, datetime
>>> import numpy as np
>>> from oscl_core.cluster.exemplar import ExemplarClusterer
>>> from oscl_core.labelling.learner import Learner
>>> counters = {"objects": 0, "queries": 0}
>>> def ids(kind):
...     counters[kind] += 1
...     return counters[kind]
>>> s = StreamSession(1, "s", Learner(ExemplarClusterer(omega=1, dtype="float64")), ids)
>>> now = datetime(2026, 1, 1, tzinfo=UTC)
>>> s.insert(np.array([0.0]), now).result["query_id"]
1
>>> step = s.answer(1, "mug", None, now)
>>> step.result["changed"], step.result["query"]["status"]
(1, 'answered')
>>> [e.type for e in step.changes if isinstance(e, ch.EventRaised)]
['query.answered', 'labels.changed']
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from datetime import datetime
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..cluster.events import InsertEvent, Role
from ..labelling.learner import LabelChange
from . import changes as ch
from .changes import Change, LabelVocabulary
from .errors import SessionConflict
from .leases import Leasing
from .params import stored_params
from .queue import Query, Suggestion, check_lease
from .records import Views
from .state import IdSource, Step
from .suggest import best_answered, similarities

__all__ = ["IdSource", "Step", "StreamSession"]


class StreamSession(Leasing, Views):
    """The per-stream state of the labelling loop.

    Parameters
    ----------
    id, name : the stream's.
    learner : a :class:`~oscl_core.labelling.learner.Learner` (the paper's method) or an
        :class:`~oscl_core.labelling.active.ActiveLearner`, over an ExemplarClusterer.
    ids : where new object and query ids come from.
    labels : the label set answers are normalised by (an open, empty one by default).
    """

    # -------------------------------------------------------------- insert
    def insert(
        self,
        x: NDArray[np.floating[Any]],
        now: datetime,
        *,
        kind: str = "features",
        source_ref: str | None = None,
        ground_truth: str | None = None,
        media: Sequence[tuple[str, str, bytes]] = (),
    ) -> Step[dict[str, Any]]:
        """Insert one vector (validated by the caller: its dimension, finite); the
        result is the object's public record."""
        out: list[Change] = []
        lr, cl = self.learner, self.clusterer
        ins = lr.insert(x)
        ev = ins.event
        v = ev.vertex
        oid = self._ids("objects")
        self.ids.append(oid)
        self.vertex[oid] = v
        out.append(
            ch.ObjectInserted(
                self.id,
                oid,
                v,
                kind,
                ev.role,
                self.ids[ev.center],
                None if ev.role == Role.CENTER else cl.stored_delta(v),
                v in ev.queries,
                ins.label,
                source_ref,
                ground_truth,
                now,
                x,
                x.dtype.name,
                media,
                self._represented_by(v),
            )
        )
        self._graph_changes(out, ev, now)
        query_id = None
        for qv in ev.queries:
            q = self._open_query(out, qv, now)
            if qv == v:
                query_id = q.id
            else:
                out.append(ch.ObjectQueried(self.id, self.ids[qv]))
        self._changed_labels(out, [c for c in ins.changes if c.vertex != v], "insert", None, now)
        if self.active is not None:
            out.append(ch.ControllerChanged(self.id, self.active.controller_state()))
            self._lists_moved(out)
        if v == 0:  # a stream created empty learns its dimension from its first object
            out.append(ch.DimensionFixed(self.id, int(x.shape[0])))
        public = self.public_object(v, kind, source_ref, now, query_id)
        # object.created comes first among this insertion's events.
        out.insert(1, ch.EventRaised(self.id, self.name, "object.created", public, now))
        return Step(public, out)

    def _graph_changes(self, out: list[Change], ev: InsertEvent, now: datetime) -> None:
        cl, ids = self.clusterer, self.ids
        affected = {ev.center}
        for m in ev.moved:
            out.append(
                ch.ObjectMoved(self.id, ids[m.vertex], ids[m.target], cl.stored_delta(m.vertex))
            )
            affected.update((m.source, m.target))
        for d in ev.dissolved:
            delta = cl.stored_delta(d.center)
            out.append(ch.ObjectMoved(self.id, ids[d.center], ids[d.target], delta, True))
            affected.add(d.target)
            if self.active is not None:
                continue  # its questions are about objects, not clusters: they stay
            qid = self.open_query.pop(d.center, None)
            if qid is not None:
                q = self.queries[qid]
                q.status = "withdrawn"
                q.free()
                out.append(ch.QueryWithdrawn(self.id, qid))
                gone = {"query_id": qid, "object_id": ids[d.center], "cluster": ids[d.target]}
                self._event(out, "query.withdrawn", gone, now)
            if self.answered_query.get(d.center) is not None:  # (paper's method only)
                # An answered center is no longer a center: suggestions drawn from it go.
                self._resuggest_from(out, d.center)
        sizes = self._refresh_sizes(out, affected - {-1})
        if ev.moved or ev.dissolved or sizes:
            moves = [
                {
                    "object_id": ids[m.vertex],
                    "from": ids[m.source] if m.source >= 0 else None,
                    "to": ids[m.target],
                }
                for m in ev.moved
            ]
            dissolved = [{"object_id": ids[d.center], "into": ids[d.target]} for d in ev.dissolved]
            data: dict[str, Any] = {"moves": moves, "dissolved": dissolved, "queries": sizes}
            self._event(out, "cluster.changed", data, now)

    # -------------------------------------------------------------- queue
    def _refresh_sizes(self, out: list[Change], centers: set[int]) -> list[dict[str, int]]:
        """Bring the sizes of the open queries in these clusters up to date."""
        cl = self.clusterer
        if self.active is not None:  # queries about any member of these clusters
            # Walk the clusters' members or the open queries, whichever is fewer: every
            # insertion comes here, and both grow with the stream.
            live = [c for c in centers if cl.center_of(c) == c]
            if sum(cl.cluster_size(c) for c in live) < len(self.open_query):
                found = (v for c in live for v in (c, *cl.satellites(c)) if v in self.open_query)
            else:
                found = (v for v in self.open_query if cl.center_of(v) in centers)
            qids = [self.open_query[v] for v in sorted(found)]
        else:
            qids = [self.open_query[c] for c in sorted(centers) if c in self.open_query]
        human = self.learner.human_labels() if qids else {}
        sizes = []
        for qid in qids:
            q = self.queries[qid]
            size = self.unlabelled(q.center, human)
            if size != q.cluster_size:
                q.cluster_size = size
                out.append(ch.QueryResized(self.id, qid, size))
                sizes.append({"query_id": qid, "cluster_size": size})
        return sizes

    def _open_query(self, out: list[Change], center: int, now: datetime) -> Query:
        q = Query(self._ids("queries"), center, "pending", self.unlabelled(center))
        q.suggestion = best_answered(self.learner, self.given, center)
        if self.active is not None:
            q.priority = self.active.value(center)
        self.queries[q.id] = q
        self.open_query[center] = q.id
        out.append(
            ch.QueryOpened(
                self.id,
                q.id,
                self.ids[center],
                q.cluster_size,
                q.priority,
                self.suggested(q.suggestion),
                now,
            )
        )
        self._event(out, "query.created", self.public_query(q), now)
        return q

    def _represented_by(self, v: int) -> int | None:
        """The object id of the asked object ``v`` stands with in the default learner's
        queue (its weight, :meth:`~oscl_core.labelling.active.ActiveLearner.value`)."""
        u = -1 if self.active is None else self.active.represented_by(v)
        return None if u < 0 else self.ids[u]

    # ----------------------------------------------------- neighbour lists
    def _lists_moved(self, out: list[Change]) -> None:
        """The default learner's neighbour lists that the learner call just made moved,
        as object ids: each step carries its own, so that a store writes every list in
        the transaction of the change that moved it (a restart then reads them)."""
        lr = self.active
        if lr is None:
            return
        moved = lr.take_moved()
        if moved.size == 0:
            return
        idx, dist = lr.neighbour_lists(moved)
        ids = self.ids
        for v, row_i, row_d in zip(moved.tolist(), idx.tolist(), dist.tolist(), strict=True):
            answers = tuple(ids[a] if a >= 0 else -1 for a in row_i)
            out.append(ch.NeighboursMoved(self.id, ids[v], answers, tuple(row_d)))

    # --------------------------------------------------------- suggestions
    def _suggest_from(self, out: list[Change], center: int, label: str) -> None:
        """A newly answered center may be the best guess for other pending queries."""
        pending = [self.queries[q] for q in self.open_query.values()]
        if not pending:
            return
        sims = similarities(self.clusterer, center, [q.center for q in pending])
        for q, s in zip(pending, sims.tolist(), strict=True):
            if q.suggestion is None or s > q.suggestion.similarity or q.suggestion.center == center:
                q.suggestion = Suggestion(label, s, center)
                out.append(ch.QuerySuggested(self.id, q.id, self.suggested(q.suggestion)))

    def _resuggest_from(self, out: list[Change], center: int) -> None:
        """Recompute the guesses that came from ``center`` (its label changed or went)."""
        for qid in self.open_query.values():
            q = self.queries[qid]
            if q.suggestion is not None and q.suggestion.center == center:
                q.suggestion = best_answered(self.learner, self.given, q.center)
                out.append(ch.QuerySuggested(self.id, q.id, self.suggested(q.suggestion)))

    # -------------------------------------------------------------- labels
    def _changed_labels(
        self,
        out: list[Change],
        changes: Sequence[LabelChange],
        cause: str,
        query_id: int | None,
        now: datetime,
        user_id: int | None = None,
        extra: dict[str, Any] | None = None,
    ) -> None:
        """Label changes and their event (``extra``: more of the event, raised even
        without a change: a rename of a label no object carries yet)."""
        if not changes and extra is None:
            return
        for c in changes:
            by = user_id if c.new.source == "human" else None
            out.append(ch.ObjectLabelled(self.id, self.ids[c.vertex], c.new, by, extra is not None))
        listed = [
            {
                "object_id": self.ids[c.vertex],
                "label": c.new.value,
                "source": c.new.source,
                "confidence": c.new.confidence,
            }
            for c in changes
        ]
        data = {"cause": cause, "query_id": query_id, "changes": listed, **(extra or {})}
        self._event(out, "labels.changed", data, now)

    def _in_set(self, out: list[Change], label: str) -> str:
        """An answer's label as stored: its label's name in the stream's set, which
        grows by it if it is new there (a closed set refuses it)."""
        grown = self.labels.grown(label)
        if grown is not self.labels:
            self.labels = grown
            out.append(ch.LabelSetChanged(self.id, grown))
        return self.labels.canonical(label)

    def answer(
        self, query_id: int, label: str, user_id: int | None, now: datetime
    ) -> Step[dict[str, Any]]:
        """Answer a pending query; the result: the query's record and the labels changed."""
        q = self.query(query_id)
        if q.status == "answered":
            raise SessionConflict(
                f"query {query_id} was already answered; relabel its object instead"
            )
        if q.status == "withdrawn":
            center = self.ids[self.clusterer.center_of(q.center)]
            raise SessionConflict(
                f"query {query_id} was withdrawn: its center joined the cluster of object {center}"
            )
        check_lease(q, user_id, now)
        out: list[Change] = []
        changed = self._label_center(out, q, label, user_id, "answer", now)
        return Step({"query": self.public_query(q), "changed": changed}, out)

    def _label_center(
        self,
        out: list[Change],
        q: Query,
        label: str,
        user_id: int | None,
        cause: str,
        now: datetime,
    ) -> int:
        """Answer a pending query: label its center, propagate, close the query."""
        label = self._in_set(out, label)
        changes = self.learner.answer(q.center, label)
        self._lists_moved(out)
        q.status = "answered"
        q.free()
        self.open_query.pop(q.center, None)
        self.answered_query[q.center] = q.id
        oid = self.ids[q.center]
        out.append(ch.QueryAnswered(self.id, q.id, label, user_id, now))
        out.append(ch.AnswerLogged(self.id, oid, q.id, user_id, cause, label, now))
        data = {"query_id": q.id, "object_id": oid, "label": label, "user_id": user_id}
        self._event(out, "query.answered", data, now)
        self._changed_labels(out, changes, cause, q.id, now, user_id)
        self._suggest_from(out, q.center, label)
        return len(changes)

    def set_label(
        self, object_id: int, label: str | None, user_id: int | None, now: datetime
    ) -> Step[dict[str, Any]]:
        """A human label for any object (relabel), or ``None`` to withdraw it (undo)."""
        v = self.vertex_of(object_id)
        cl, lr = self.clusterer, self.learner
        out: list[Change] = []
        qid = self.open_query.get(v)
        if label is not None and qid is not None:
            # Labelling a center with an open query answers that query (so its lease holds).
            check_lease(self.queries[qid], user_id, now)
            changed = self._label_center(out, self.queries[qid], label, user_id, "relabel", now)
            return Step({"object": self.object_record(object_id), "changed": changed}, out)
        if label is None:
            if v not in lr.human_labels():
                raise SessionConflict(f"object {object_id} has no human label to undo")
            changes = lr.forget(v)
        else:
            label = self._in_set(out, label)
            changes = lr.answer(v, label)
            if v in self.answered_query:
                out.append(ch.AnswerChanged(self.id, self.answered_query[v], label))
        self._lists_moved(out)
        action = "undo" if label is None else "relabel"
        answered = self.answered_query.get(v)
        out.append(ch.AnswerLogged(self.id, object_id, answered, user_id, action, label, now))
        is_center = cl.center_of(v) == v
        if label is None and v in self.answered_query and (is_center or self.active is not None):
            # Undoing a center's answer puts its question back in the queue.
            aq = self.queries[self.answered_query.pop(v)]
            aq.status, aq.cluster_size = "pending", self.unlabelled(v)
            aq.suggestion = best_answered(self.learner, self.given, v)
            if self.active is not None:
                aq.priority = self.active.value(v)
            self.open_query[v] = aq.id
            sug = self.suggested(aq.suggestion)
            out.append(ch.QueryReopened(self.id, aq.id, aq.cluster_size, aq.priority, sug))
            self._event(out, "query.reopened", self.public_query(aq), now)
        elif label is None:
            self.answered_query.pop(v, None)
        # A correction names the query whose answer it changed (the center's own label
        # is among the changes then), so the log says so too.
        relabelled = label is not None and any(c.vertex == v for c in changes)
        corrected = self.answered_query.get(v) if relabelled else None
        self._changed_labels(out, changes, action, corrected, now, user_id)
        if is_center or self.active is not None:
            if label is None:
                self._resuggest_from(out, v)
            else:
                self._suggest_from(out, v, label)
        else:
            self._refresh_sizes(out, {cl.center_of(v)})
        return Step({"object": self.object_record(object_id), "changed": len(changes)}, out)

    def preannotate(
        self, object_id: int, label: str, user_id: int | None, now: datetime
    ) -> Step[None]:
        """An imported guess for an object: what its query shows before any answer."""
        v = self.vertex_of(object_id)
        self.given[v] = label
        out: list[Change] = [
            ch.AnswerLogged(self.id, object_id, None, user_id, "suggest", label, now)
        ]
        qid = self.open_query.get(v)
        if qid is not None:
            q = self.queries[qid]
            q.suggestion = Suggestion(label, float("nan"), v)
            out.append(ch.QuerySuggested(self.id, q.id, self.suggested(q.suggestion)))
        return Step(None, out)

    def check_labels(
        self, labels: LabelVocabulary, human: Mapping[int, str] | None = None
    ) -> dict[str, int]:
        """Refuse a label set that drops a label in use; the labels in use, and how often."""
        used: dict[str, int] = {}
        for lab in (self.learner.human_labels() if human is None else human).values():
            used[lab] = used.get(lab, 0) + 1
        for lab, n in sorted(used.items()):
            if labels.find(lab) is None and (self.labels.find(lab) is not None or labels.closed):
                raise SessionConflict(
                    f"label {lab!r} is the human label of {n} object(s) of stream "
                    f"{self.name!r}; merge it into another label instead of removing it"
                )
        return used

    def adopt_labels(
        self, labels: LabelVocabulary, cause: str, user_id: int | None, now: datetime
    ) -> Step[int]:
        """Adopt a new label set; every human label it names otherwise (a new alias, a
        rename, a merge) is relabelled to its label's name. The result: labels changed.

        A label in use cannot leave the set (merge it into another instead), and a
        closed set must hold every label in use: objects never carry a label their
        stream's set does not know."""
        human = self.learner.human_labels()
        used = self.check_labels(labels, human)
        mapping = labels.mapping(used)
        changes = self.learner.rename(mapping)
        self.labels = labels
        out: list[Change] = [ch.LabelSetChanged(self.id, labels)]
        self._lists_moved(out)  # (none: a rename moves no answer)
        # What else holds label names: the queries' answers and guesses, pre-annotations.
        for v, lab in self.given.items():
            self.given[v] = mapping.get(lab, lab)
        for q in self.queries.values():
            if q.suggestion is not None and q.suggestion.label in mapping:
                q.suggestion.label = mapping[q.suggestion.label]
                out.append(ch.SuggestionRenamed(self.id, q.id, q.suggestion.label))
        for v, qid in self.answered_query.items():
            if human.get(v) in mapping:
                out.append(ch.AnswerChanged(self.id, qid, mapping[human[v]]))
        extra = {"renamed": mapping, "label_set": labels.public()}
        self._changed_labels(out, changes, cause, None, now, user_id, extra=extra)
        return Step(len(changes), out)

    # ------------------------------------------------------------ settings
    def set_archived(self, archived: bool, now: datetime) -> list[Change]:
        if self.archived == archived:
            return []
        self.archived = archived
        out: list[Change] = [ch.ArchivedChanged(self.id, now if archived else None)]
        self._event(out, "stream.archived" if archived else "stream.unarchived", {}, now)
        return out

    def set_budget(self, budget: float) -> list[Change]:
        if self.active is None:
            raise SessionConflict(
                f"stream {self.name!r} uses the paper's method, which has no budget"
            )
        self.active.set_params(budget=budget)
        return [ch.ParamsChanged(self.id, stored_params(self.learner))]

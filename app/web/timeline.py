"""The dashboard's history, rebuilt by replaying the event log once and then incrementally.

The log is the service's full history: ``object.created`` carries each object's
role, center and label at insertion, ``labels.changed`` every later change of a
label, ``cluster.changed`` every satellite move and dissolved center, and the
``query.*`` events the queue. :class:`Timeline` folds these events, in id order,
into time buckets — per bucket the objects posted and queries asked, answered and
withdrawn, and at its end the labels by source, the pending queries, the clusters
and, over the objects that carry a ground truth, the accuracy and V-measure.

Beside the time buckets it keeps the accuracy against the human answers given
(the label efficiency of the learner): one point per answer, the accuracy over the
objects with a ground truth just before the next answer (the state those answers
bought), and the accuracy now for the answers so far. An answer is a query answered
or a label a supervisor set on an object (a correction); an undo is not one.

Each event is read once: the timeline keeps the last id it applied and only
reads newer events (O(events) over the service's life). Buckets start at 10 s;
when there would be more than :attr:`Timeline.max_buckets`, neighbours merge
pairwise and the width doubles, so the series stays a readable length whatever
the span. The expensive V-measure is computed when a bucket closes — at most
``max_buckets`` times per doubling — and for the open bucket on request.

Example
-------
>>> t = Timeline()
>>> t.apply([
...     {"id": 1, "type": "query.created", "time": "2026-01-01T00:00:01+00:00", "data": {}},
...     {"id": 2, "type": "object.created", "time": "2026-01-01T00:00:01+00:00",
...      "data": {"id": 1, "role": "center", "cluster": 1, "label": None,
...               "label_source": "pending"}},
... ], ground_truth={1: "mug"})
>>> s = t.series()
>>> s["buckets"][0]["objects"], s["buckets"][0]["pending"], s["buckets"][0]["accuracy"]
(1, 1, 0.0)
>>> s["by_answers"]
[{'answers': 0, 'accuracy': 0.0}]
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

import numpy as np
from numpy.typing import NDArray

from oscl_core.evaluation.metrics import cluster_quality

from ..db.tables import SOURCES

__all__ = ["Timeline", "Timelines"]

_CODE = {s: i for i, s in enumerate(SOURCES)}
_NONE = -1


def _seconds(iso: str) -> float:
    return datetime.fromisoformat(iso).timestamp()


def _iso_at(t: float) -> str:
    """A POSIX time (the replay's clock) in ISO 8601, UTC."""
    return datetime.fromtimestamp(t, UTC).isoformat()


@dataclass
class _Bucket:
    """Counts of what happened in one bucket, and the state at its end (once closed)."""

    objects: int = 0
    asked: int = 0
    answered: int = 0
    withdrawn: int = 0
    reopened: int = 0
    end: dict[str, Any] | None = None

    def merge(self, later: _Bucket) -> _Bucket:
        return _Bucket(
            self.objects + later.objects,
            self.asked + later.asked,
            self.answered + later.answered,
            self.withdrawn + later.withdrawn,
            self.reopened + later.reopened,
            later.end,
        )


class _Grow:
    """An int array indexed by object id that grows as ids do (ids are dense, from 1)."""

    def __init__(self, dtype: type[np.signedinteger[Any]]) -> None:
        self.data: NDArray[np.signedinteger[Any]] = np.full(1024, _NONE, dtype=dtype)

    def __getitem__(self, i: int) -> int:
        return int(self.data[i]) if i < len(self.data) else _NONE

    def __setitem__(self, i: int, value: int) -> None:
        if i >= len(self.data):
            grown = np.full(max(2 * len(self.data), i + 1), _NONE, dtype=self.data.dtype)
            grown[: len(self.data)] = self.data
            self.data = grown
        self.data[i] = value


class Timeline:
    """The service's history as time buckets, advanced from the event log.

    Parameters
    ----------
    base_s : width of a bucket before any merge, in seconds.
    max_buckets : the most buckets kept; beyond it, pairs merge and the width doubles.
    max_points : the most points of the accuracy-against-answers curve returned
        (evenly thinned beyond it; all are kept).
    """

    def __init__(self, base_s: float = 10.0, max_buckets: int = 240, max_points: int = 300) -> None:
        self.base_s = base_s
        self.max_buckets = max_buckets
        self.max_points = max_points
        self.width = base_s
        self.origin: float | None = None
        self.last_id = 0
        self.last_time: float | None = None
        self.buckets: list[_Bucket] = []
        self.lock = threading.Lock()
        # Per object: label source code, center id, label code, ground-truth code.
        self._source = _Grow(np.int8)
        self._center = _Grow(np.int64)
        self._label = _Grow(np.int32)
        self._truth = _Grow(np.int32)
        self._codes: dict[str, int] = {}
        self._gt_ids: list[int] = []
        self._max_object = 0
        self._labels = [0] * len(SOURCES)
        self._objects = 0
        self._clusters = 0
        self._pending = 0
        self._correct = 0
        self._labelled_gt = 0
        # Human answers so far; the accuracy (None: no ground truth yet) as each came.
        self._answers = 0
        self._by_answers: list[tuple[int, float | None]] = []
        self._answered_query: int | None = None  # the query answered by the previous event
        self._cache: tuple[int, dict[str, Any]] | None = None

    # ------------------------------------------------------------ replay
    def advance(
        self,
        events_after: Callable[[int, int], list[dict[str, Any]]],
        ground_truth: Callable[[int, int], Mapping[int, str]],
        page: int = 5000,
    ) -> None:
        """Apply every logged event newer than the last one applied.

        ``events_after(after, limit)`` reads the log (``EventReads.events_after``);
        ``ground_truth(after, upto)`` the ground truths of objects with ids in
        ``(after, upto]`` (``ObjectReads.ground_truths_between``).
        """
        while True:
            rows = events_after(self.last_id, page)
            if not rows:
                return
            newest = max(
                (int(e["data"]["id"]) for e in rows if e["type"] == "object.created"), default=0
            )
            truths = ground_truth(self._max_object, newest) if newest > self._max_object else {}
            self.apply(rows, truths)
            if len(rows) < page:
                return

    def apply(self, events: Iterable[dict[str, Any]], ground_truth: Mapping[int, str]) -> None:
        """Fold events (in id order) into the buckets; ``ground_truth`` covers their objects."""
        for oid, truth in ground_truth.items():
            self._truth[oid] = self._codes.setdefault(truth, len(self._codes))
        for e in events:
            if e["id"] <= self.last_id:
                continue
            bucket = self._bucket_at(_seconds(e["time"]))
            self._apply_one(e["type"], e["data"], bucket)
            self.last_id = int(e["id"])
        self._cache = None

    def _bucket_at(self, t: float) -> _Bucket:
        if self.origin is None:
            self.origin = (t // self.base_s) * self.base_s
        self.last_time = t if self.last_time is None else max(self.last_time, t)
        # Clock steps backwards land in the newest bucket: buckets only ever close.
        k = max(int((t - self.origin) // self.width), len(self.buckets) - 1)
        if not self.buckets:
            self.buckets.append(_Bucket())
        while len(self.buckets) <= k:
            self.buckets[-1].end = self._snapshot()
            self.buckets.append(_Bucket())
            if len(self.buckets) > self.max_buckets:
                self._halve()
                k = max(int((t - self.origin) // self.width), len(self.buckets) - 1)
        return self.buckets[-1]

    def _halve(self) -> None:
        b = self.buckets
        self.buckets = [
            b[i].merge(b[i + 1]) if i + 1 < len(b) else b[i] for i in range(0, len(b), 2)
        ]
        self.width *= 2

    def _set_label(self, oid: int, label: str | None, source: str) -> None:
        """Move one object's label, keeping the source counts and the accuracy counts."""
        old = self._source[oid]
        if old != _NONE:
            self._labels[old] -= 1
        self._source[oid] = _CODE.get(source, _CODE["pending"])
        self._labels[self._source[oid]] += 1
        truth = self._truth[oid]
        if truth == _NONE:
            return
        before = self._label[oid]
        code = _NONE if label is None else self._codes.setdefault(label, len(self._codes))
        self._label[oid] = code
        self._labelled_gt += int(code != _NONE) - int(before != _NONE)
        self._correct += int(code == truth) - int(before == truth)

    def _accuracy(self) -> float | None:
        n_gt = len(self._gt_ids)
        return self._correct / n_gt if n_gt else None

    def _answer(self) -> None:
        """One more human answer: the accuracy the previous ones led to is a point."""
        self._by_answers.append((self._answers, self._accuracy()))
        self._answers += 1

    def _apply_one(self, kind: str, data: dict[str, Any], bucket: _Bucket) -> None:
        # A relabel that answers a pending query logs query.answered, then its labels.
        answered, self._answered_query = self._answered_query, None
        if kind == "object.created":
            oid = int(data["id"])
            self._max_object = max(self._max_object, oid)
            self._objects += 1
            bucket.objects += 1
            self._center[oid] = int(data["cluster"])
            if data.get("role") == "center":
                self._clusters += 1
            if self._truth[oid] != _NONE:
                self._gt_ids.append(oid)
            self._set_label(oid, data.get("label"), data.get("label_source", "pending"))
        elif kind == "labels.changed":
            if data.get("cause") == "relabel" and (
                answered is None or data.get("query_id") != answered
            ):
                self._answer()
            for c in data.get("changes", ()):
                if self._source[int(c["object_id"])] != _NONE:
                    self._set_label(int(c["object_id"]), c.get("label"), c.get("source", ""))
        elif kind == "cluster.changed":
            for m in data.get("moves", ()):
                self._center[int(m["object_id"])] = int(m["to"])
            for d in data.get("dissolved", ()):
                self._center[int(d["object_id"])] = int(d["into"])
                self._clusters -= 1
        elif kind == "query.created":
            bucket.asked += 1
            self._pending += 1
        elif kind == "query.answered":
            bucket.answered += 1
            self._pending -= 1
            self._answer()
            self._answered_query = data.get("query_id")
        elif kind == "query.withdrawn":
            bucket.withdrawn += 1
            self._pending -= 1
        elif kind == "query.reopened":
            bucket.reopened += 1
            self._pending += 1

    # ------------------------------------------------------------ reading
    def _snapshot(self) -> dict[str, Any]:
        """The state now: labels by source, queue, clusters and quality on ground truth."""
        n_gt = len(self._gt_ids)
        v_measure = None
        if n_gt:
            ids = np.asarray(self._gt_ids, dtype=np.int64)
            truth = self._truth.data[ids]
            center = self._center.data[ids]
            v_measure = cluster_quality(center, truth)["v_measure"]
        return {
            "total_objects": self._objects,
            "labels": dict(zip(SOURCES, self._labels, strict=True)),
            "pending": self._pending,
            "clusters": self._clusters,
            "ground_truth": n_gt,
            "accuracy": self._accuracy(),
            "accuracy_labelled": (self._correct / self._labelled_gt if self._labelled_gt else None),
            "v_measure": v_measure,
        }

    def _answers_curve(self) -> list[dict[str, Any]]:
        """``{answers, accuracy}`` per answer count with a ground truth, thinned evenly."""
        points = [*self._by_answers, (self._answers, self._accuracy())]
        known = [(k, a) for k, a in points if a is not None]
        if len(known) > self.max_points:
            keep = np.unique(np.rint(np.linspace(0, len(known) - 1, self.max_points)))
            known = [known[int(i)] for i in keep]
        return [{"answers": k, "accuracy": a} for k, a in known]

    def series(self, now: float | None = None) -> dict[str, Any]:
        """The buckets as plain data (cached until the next event), rates per minute."""
        if self._cache is None or self._cache[0] != self.last_id:
            open_end = self._snapshot()
            rows = []
            for k, b in enumerate(self.buckets):
                start = (self.origin or 0.0) + k * self.width
                rows.append(
                    {
                        "start": _iso_at(start),
                        "objects": b.objects,
                        "asked": b.asked,
                        "answered": b.answered,
                        "withdrawn": b.withdrawn,
                        "reopened": b.reopened,
                        **(b.end if b.end is not None else open_end),
                    }
                )
            self._cache = (
                self.last_id,
                {
                    "bucket_s": self.width,
                    "origin": None if self.origin is None else _iso_at(self.origin),
                    "last_event_id": self.last_id,
                    "has_ground_truth": bool(self._gt_ids),
                    "answers": self._answers,
                    "by_answers": self._answers_curve(),
                    "now": open_end,
                    "buckets": rows,
                },
            )
        out = dict(self._cache[1])
        # Rates: a full bucket lasts its width; the open one only as long as it has run.
        now = now if now is not None else datetime.now(UTC).timestamp()
        buckets = []
        for k, row in enumerate(out["buckets"]):
            start = (self.origin or 0.0) + k * self.width
            last = k == len(out["buckets"]) - 1
            dur = max(min(now, start + self.width) - start, 1.0) if last else self.width
            buckets.append({**row, "objects_per_min": row["objects"] * 60.0 / dur})
        out["buckets"] = buckets
        return out


class Timelines:
    """One :class:`Timeline` per stream filter (``None``: every stream), made on first
    use and kept for the app's life (built in the lifespan)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._by_stream: dict[str | None, Timeline] = {}

    def of(self, stream: str | None) -> Timeline:
        with self._lock:
            return self._by_stream.setdefault(stream, Timeline())

"""The queue's order and its leases: who is asked next, and who holds what.

One lease per supervisor is the service's rule across streams; per stream, a
session grants, releases and checks leases against the ``now`` it is given.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any

from . import changes as ch
from .changes import Change
from .errors import SessionConflict
from .queue import Query, check_lease, held_by_other
from .state import SessionState, Step

__all__ = ["Leasing"]


class Leasing(SessionState):
    """The queue's rules of a session."""

    def gain(self, q: Query, out: list[Change]) -> float:
        """The queue's order as of now: the default learner's
        :meth:`~oscl_core.labelling.active.ActiveLearner.value`, else the cluster size; a
        stored priority that drifted is brought up to date."""
        if self.active is None:
            return float(q.cluster_size)
        gain = self.active.value(q.center)
        if q.priority is None or abs(gain - q.priority) > 1e-3 * max(1.0, q.priority):
            q.priority = gain
            out.append(ch.PriorityChanged(self.id, q.id, gain))
        return gain

    def best_free(
        self, user_id: int, skip: set[int], now: datetime
    ) -> Step[tuple[float, Query] | None]:
        """The open query of this stream ``user_id`` would be leased next: the highest
        gain (the oldest among equals) of those not skipped and not held by another."""
        step: Step[tuple[float, Query] | None] = Step(None)
        best: tuple[float, int, Query] | None = None
        for qid in self.open_query.values():
            q = self.queries[qid]
            if q.id in skip:
                continue
            if held_by_other(q, user_id, now):
                continue
            gain = self.gain(q, step.changes)
            if best is None or (gain, -q.id) > (best[0], best[1]):
                best = (gain, -q.id, q)
        step.result = None if best is None else (best[0], best[2])
        return step

    def release_held(self, user_id: int, keep: Query | None = None) -> list[Change]:
        """Free every open query ``user_id`` holds here but ``keep`` (one lease each)."""
        out: list[Change] = []
        for qid in self.open_query.values():
            q = self.queries[qid]
            if q.leased_by == user_id and q is not keep:
                q.free()
                out.append(ch.LeaseChanged(self.id, q.id, None, None))
        return out

    def grant(self, q: Query, user_id: int, until: datetime) -> Step[dict[str, Any]]:
        """Lease ``q`` to ``user_id`` until ``until`` (checked by the caller)."""
        q.grant(user_id, until)
        return Step(self.public_query(q), [ch.LeaseChanged(self.id, q.id, user_id, until)])

    def check_leasable(self, query_id: int, user_id: int, now: datetime) -> Query:
        """The pending query ``user_id`` may lease now (else SessionConflict)."""
        q = self.query(query_id)
        if q.status != "pending":
            raise SessionConflict(f"query {query_id} is {q.status}, not pending")
        check_lease(q, user_id, now)
        return q

    def release(self, query_id: int, user_id: int) -> Step[dict[str, Any]]:
        """Give back the lease ``user_id`` holds on a query (nothing if another holds it)."""
        q = self.query(query_id)
        step: Step[dict[str, Any]] = Step({})
        if q.leased_by == user_id:
            q.free()
            step.changes.append(ch.LeaseChanged(self.id, q.id, None, None))
        step.result = self.public_query(q)
        return step

    def check_lease_of(self, object_id: int, user_id: int | None, now: datetime) -> None:
        """Refuse to label an object whose open query another supervisor holds."""
        qid = self.open_query.get(self.vertex_of(object_id))
        if qid is not None:
            check_lease(self.queries[qid], user_id, now)

"""The public records of a session: objects, its settings, a snapshot for tests."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from .state import SessionState

__all__ = ["Views"]


class Views(SessionState):
    """Read-only views of a session (what the API and the events show)."""

    def public_object(
        self,
        v: int,
        kind: str,
        source_ref: str | None,
        created: datetime,
        query_id: int | None,
    ) -> dict[str, Any]:
        """A new object's public record (``object.created``'s data)."""
        cl = self.clusterer
        lab = self.learner.label(v)
        center = cl.center_of(v)
        suggested = None
        if lab.source == "pending":
            qid = self.open_query.get(center)
            s = self.suggested(self.queries[qid].suggestion) if qid is not None else None
            suggested = None if s is None else s.public()
        return {
            "id": self.ids[v],
            "stream": self.name,
            "vertex": v,
            "kind": kind,
            "role": str(cl.role(v)),
            "cluster": self.ids[center],
            "label": lab.value,
            "label_source": lab.source,
            "label_confidence": lab.confidence,
            "suggested": suggested,
            "query_id": query_id,
            "source_ref": source_ref,
            "created_at": created.isoformat(),
        }

    def object_record(self, object_id: int) -> dict[str, Any]:
        """The in-memory view of one object."""
        v = self.vertex_of(object_id)
        cl = self.clusterer
        lab = self.learner.label(v)
        return {
            "id": object_id,
            "stream": self.name,
            "vertex": v,
            "role": str(cl.role(v)),
            "cluster": self.ids[cl.center_of(v)],
            "label": lab.value,
            "label_source": lab.source,
            "label_confidence": lab.confidence,
        }

    def record(self) -> dict[str, Any]:
        """The public view of the stream's settings."""
        active = self.active
        return {
            "name": self.name,
            "learner": "exemplar" if active is None else active.name,
            "budget": None if active is None else active.budget,
            "objects": len(self.ids),
            "queries": self.learner.n_queries,
        }

    def snapshot(self) -> dict[str, Any]:
        """The in-memory graph as plain lists (compare with a reload)."""
        cl, ids = self.clusterer, self.ids
        return {
            "ids": list(ids),
            "center": [ids[c] for c in cl.partition().tolist()],
            "stored": [cl.stored_delta(v) for v in range(len(cl))],
            "human": {ids[v]: lab for v, lab in self.learner.human_labels().items()},
            "open": {ids[c]: q for c, q in self.open_query.items()},
            "labels": [(lab.value, lab.source, lab.confidence) for lab in self.learner.labels()],
            "learner": None if self.active is None else self.active.controller_state(),
        }

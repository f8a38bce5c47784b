"""The label card: a query with its center, the center's pictures, the cluster's most
informative member, and a sample of the satellites the answer will label, nearest
first, the far ones flagged, with the typical similarity that puts a suggestion's
similarity in words (``GET /api/v1/queries/{id}/card``)."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..db.reads import ObjectReads, Reads
from ..errors import NotFound
from ..web.pictures import points_in
from .public import cloud_url, object_public, object_views, picture_url, query_public
from .schemas import (
    FAR_RATIO,
    CenterCard,
    Exemplar,
    LabelCount,
    Member,
    MembersSummary,
    QueryCard,
)

__all__ = ["COUNTED", "EXEMPLAR_POOL", "query_card", "similarity"]

# The most informative member is looked for among this many nearest satellites.
EXEMPLAR_POOL = 400
# The label mix is counted over this many nearest members (a huge cluster is sampled).
COUNTED = 2000


def similarity(delta: float | None) -> float | None:
    """The similarity the clusterer stored as δ = 1/s (``app.db.models.Object.stored_delta``)."""
    if delta is None or delta <= 0 or not np.isfinite(delta):
        return None
    return 1.0 / delta


def _exemplar(
    objects: ObjectReads, sats: list[tuple[int, float | None]], kind: str
) -> tuple[int, str] | None:
    """The member that shows the cluster best, and why: the largest of the nearer half
    (most points, or the largest RGB crop), the nearest on a tie; the nearest for a
    cluster of feature vectors. A 6-point center says little; its best member may."""
    if not sats:
        return None
    pool = sats[: max(1, min(EXEMPLAR_POOL, (len(sats) + 1) // 2))]
    name = {"points": "points", "rgbd": "rgb"}.get(kind)
    sizes = objects.media_sizes([oid for oid, _ in pool], name) if name else {}
    if not sizes:
        return pool[0][0], "the nearest member"
    rank = {oid: i for i, (oid, _) in enumerate(pool)}
    best = max(sizes, key=lambda oid: (sizes[oid], -rank[oid]))
    what = "most points" if kind == "points" else "largest crop"
    return best, f"the {what} among the nearer half of the cluster"


def query_card(reads: Reads, q: dict[str, Any], sample: int) -> QueryCard:
    """The card of the query row ``q`` with ``sample`` satellites."""
    objects, clusters = reads.objects, reads.clusters
    center_id = int(q["object_id"])
    row = objects.get_object(center_id)
    if row is None:  # pragma: no cover - a query's center always exists
        raise NotFound(f"no object {center_id}")
    media = objects.media_names(center_id)
    counted = points_in(objects, center_id) if "points" in media else None
    # The cluster as it is now (the center may have been dissolved into another).
    cluster = int(row["center_id"])
    sats = clusters.satellites_by_similarity(cluster)
    sims = [similarity(d) for _, d in sats]
    known = sorted(x for x in sims if x is not None)
    median = known[len(known) // 2] if known else None
    # No satellite yet: the stream's typical similarity is the scale instead.
    typical = median if median is not None else similarity(clusters.typical_delta(row["stream"]))

    def far(sim: float | None) -> bool:
        return sim is not None and median is not None and sim < FAR_RATIO * median

    picks: list[int] = []
    if sats and sample:
        # Evenly along the similarity ranking: the closest, the farthest and between.
        idx = np.unique(np.rint(np.linspace(0, len(sats) - 1, min(sample, len(sats)))))
        picks = [int(i) for i in idx]
    chosen = [sats[i] for i in picks]
    pick = _exemplar(objects, sats, row["kind"])
    wanted = {oid for oid, _ in chosen} | ({pick[0]} if pick else set())
    counted_ids = {oid for oid, _ in sats[:COUNTED]}
    everyone = objects.objects_by_id(sorted(counted_ids | wanted))
    rows = {r["id"]: r for r in everyone if r["id"] in wanted}
    counts: dict[str, int] = {}
    for r in everyone:
        if r["id"] in counted_ids and r["label_source"] != "pending" and r["label"] is not None:
            counts[r["label"]] = counts.get(r["label"], 0) + 1
    sim_of = {oid: sim for (oid, _), sim in zip(sats, sims, strict=True)}

    def member(oid: int) -> dict[str, Any]:
        r = rows[oid]
        return {
            "id": oid,
            "kind": r["kind"],
            "label": r["label"],
            "label_source": r["label_source"],
            "label_confidence": r.get("label_confidence"),
            "similarity": sim_of[oid],
            "far": far(sim_of[oid]),
            "preview": picture_url(oid, "preview"),
        }

    members = [Member(**member(oid)) for oid, _ in chosen if oid in rows]
    best = None
    if pick is not None and pick[0] in rows:
        bid = pick[0]
        bmedia = objects.media_names(bid)
        bcount = points_in(objects, bid) if "points" in bmedia else None
        best = Exemplar(
            **member(bid),
            views=object_views(bid, rows[bid]["kind"], bmedia),
            points=None if bcount is None else bcount[0],
            why=pick[1],
        )
    center = CenterCard(
        **object_public(row, media).model_dump(),
        views=object_views(center_id, row["kind"], media),
        preview=picture_url(center_id, "preview"),
        extent=None if counted is None else counted[1],
        points=None if counted is None else counted[0],
        cloud=cloud_url(center_id, media),
    )
    return QueryCard(
        query=query_public(q),
        center=center,
        members=MembersSummary(
            total=len(sats) + 1,
            satellites=len(sats),
            by_source=clusters.cluster_counts(cluster),
            sample=members,
            far=sum(1 for x in sims if far(x)),
            labels=[
                LabelCount(label=k, count=n)
                for k, n in sorted(counts.items(), key=lambda kv: (-kv[1], kv[0]))[:8]
            ],
            typical_similarity=typical,
            best=best,
        ),
    )

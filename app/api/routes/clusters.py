"""Clusters, named by their center's object id: centers with member counts by label
source, by size, by unlabelled members or by recency, filtered by the cluster's label
source."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Path, Query

from ...db.tables import SOURCES
from ...errors import NotFound
from ..deps import INT64_MAX, ClustersDB, ObjectsDB, SignedIn, StreamFilter, visible, visible_stream
from ..public import cluster_public
from ..schemas import ClusterPublic, ClustersPublic

__all__ = ["router"]

router = APIRouter(prefix="/api/v1/clusters", tags=["clusters"])


@router.get("")
def list_clusters(
    clusters: ClustersDB,
    who: SignedIn,
    sort: Literal["size", "pending", "recent"] = "size",
    label_source: Annotated[
        str | None, Query(pattern=f"^({'|'.join(SOURCES)})$", description="the center's")
    ] = None,
    stream: StreamFilter = None,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    offset: Annotated[int, Query(ge=0, le=INT64_MAX)] = 0,
) -> ClustersPublic:
    """Clusters (their centers) with member counts by label source; ``count`` is the total."""
    visible_stream(who, stream)
    rows, total = clusters.list_clusters(
        stream=stream,
        label_source=label_source,
        sort=sort,
        limit=limit,
        offset=offset,
        streams=who.streams,
    )
    return ClustersPublic(data=[cluster_public(r) for r in rows], count=total)


@router.get("/{center_id}")
def get_cluster(
    center_id: Annotated[
        int, Path(description="object id of the center", ge=-INT64_MAX - 1, le=INT64_MAX)
    ],
    objects: ObjectsDB,
    clusters: ClustersDB,
    who: SignedIn,
) -> ClusterPublic:
    """One cluster by its center's object id (404 if that object is not a center)."""
    row = visible(who, objects.get_object(center_id), f"object {center_id}")
    if row["role"] != 1:
        raise NotFound(f"object {center_id} is not a center; its cluster is {row['center_id']}")
    counts = clusters.cluster_counts(center_id)
    return cluster_public(
        {
            **row,
            **counts,
            "size": sum(counts.values()),
            "query_id": row.get("query_id") if row["label_source"] == "pending" else None,
        }
    )

"""The page routes: labelling, review, clusters, dashboard, streams, admin (signing in
and out is :mod:`app.web.signin`'s).

Each page is a shell (:func:`app.web.shell.show_page`) filled from the store's reads and
the services; ``/admin`` and ``/streams`` need the role ``admin``.
"""

from __future__ import annotations

import statistics

from fastapi import APIRouter, Request, Response
from fastapi.responses import RedirectResponse

from ..api.deps import INT64_MAX, get_services
from ..api.public import object_views
from ..api.schemas import FAR_RATIO
from ..db.reads.review import ReviewReads
from .shell import guard, show_page, stream_choice, templates

__all__ = ["FAR_RATIO", "SOURCES", "closeness", "router", "templates"]

router = APIRouter(include_in_schema=False)

SORTS = {"size": "largest first", "pending": "most unlabelled first", "recent": "recently grown"}
# A center's own label source: a human answer, the default learner's prediction, or
# none yet (the service's learners give satellites, not centers, propagated labels).
SOURCES = {
    "human": "labelled by a human",
    "predicted": "predicted by the learner",
    "pending": "waiting for an answer",
}
CLUSTERS_PER_PAGE = 50
MEMBERS_PER_PAGE = 100
# The last page whose offset is still a 64-bit integer (the stores' OFFSET).
MAX_PAGE = INT64_MAX // CLUSTERS_PER_PAGE


def closeness(similarity: float | None, median: float | None) -> str | None:
    """A satellite's similarity to its center in words, against its cluster's median:
    "far" below FAR_RATIO x the median (the label card's rule), "close" from the median.

    >>> [closeness(s, 0.02) for s in (0.03, 0.02, 0.015, 0.0099, None)]
    ['close', 'close', 'farther than most', 'far', None]
    """
    if similarity is None or median is None:
        return None
    if similarity >= median:
        return "close"
    return "far" if similarity < FAR_RATIO * median else "farther than most"


@router.get("/")
def label_page(request: Request, stream: str | None = None) -> Response:
    """Label the most valuable pending query; the next one is prefetched."""
    who = guard(request)
    if isinstance(who, Response):
        return who
    svc = get_services(request)
    streams, chosen = stream_choice(svc, stream)
    _, pending = svc.reads.queries.list_queries(status="pending", stream=chosen, limit=1, offset=0)
    boot = {
        "stream": chosen,
        "labels": [{"label": lab, "count": n} for lab, n in svc.reads.objects.known_labels(chosen)],
        "user": who.name,
        "pending": pending,
    }
    return show_page(request, "label.html", who, streams=streams, stream=boot["stream"], boot=boot)


@router.get("/clusters")
def clusters_page(
    request: Request,
    sort: str = "size",
    label_source: str = "",
    stream: str = "",
    page: int = 1,
) -> Response:
    """Browse clusters by size and label source."""
    who = guard(request)
    if isinstance(who, Response):
        return who
    svc = get_services(request)
    sort = sort if sort in SORTS else "size"
    source = label_source if label_source in SOURCES else None
    streams, chosen = stream_choice(svc, stream)
    page = min(max(page, 1), MAX_PAGE)  # a page beyond the last shows none
    rows, total = svc.reads.clusters.list_clusters(
        stream=chosen,
        label_source=source,
        sort=sort,
        limit=CLUSTERS_PER_PAGE,
        offset=(page - 1) * CLUSTERS_PER_PAGE,
    )
    pages = max(1, -(-total // CLUSTERS_PER_PAGE))
    return show_page(
        request,
        "clusters.html",
        who,
        rows=rows,
        total=total,
        page=min(page, pages),
        pages=pages,
        sort=sort,
        sorts=SORTS,
        label_source=source or "",
        sources=SOURCES,
        streams=streams,
        stream=chosen or "",
    )


@router.get("/clusters/{center_id}")
def cluster_page(request: Request, center_id: int) -> Response:
    """One cluster: its center, its members, relabelling (a human correction)."""
    who = guard(request)
    if isinstance(who, Response):
        return who
    svc = get_services(request)
    # Ids are 64-bit in both stores; a larger number names nothing (and cannot be bound).
    objects, clusters = svc.reads.objects, svc.reads.clusters
    row = objects.get_object(center_id) if -(2**63) <= center_id < 2**63 else None
    if row is None:
        return show_page(
            request,
            "error.html",
            who,
            status_code=404,
            title="No such cluster",
            message=f"There is no object {center_id}.",
        )
    if row["role"] != 1:
        # A satellite's id: show the cluster it belongs to, scrolled to it.
        return RedirectResponse(f"/clusters/{row['center_id']}#object-{center_id}", status_code=303)
    media = objects.media_names(center_id)
    # The center, then one satellite more than a page: is there a next page?
    satellites = objects.cluster_members(center_id, MEMBERS_PER_PAGE + 2)[1:]
    has_more = len(satellites) > MEMBERS_PER_PAGE
    satellites = satellites[:MEMBERS_PER_PAGE]
    counts = clusters.cluster_counts(center_id)
    sims = dict(clusters.satellites_by_similarity(center_id))
    similarity = {k: (1.0 / v if v else None) for k, v in sims.items()}
    known = sorted(x for x in similarity.values() if x is not None)
    median = statistics.median(known) if known else None
    data = {
        "center": center_id,
        "has_more": has_more,
        "after": satellites[-1]["id"] if satellites else 0,
    }
    return show_page(
        request,
        "cluster.html",
        who,
        center=row,
        views=object_views(center_id, row["kind"], media),
        satellites=satellites,
        similarity=similarity,
        median_similarity=median,
        closeness=closeness,
        counts=counts,
        size=sum(counts.values()),
        history=objects.answers_of(center_id),
        data=data,
    )


@router.get("/dashboard")
def dashboard_page(request: Request, stream: str = "") -> Response:
    """How the stream and the labelling go: rates, queue, label sources, quality; of
    every stream, or of ``?stream=`` only (an unknown name shows them all)."""
    who = guard(request)
    if isinstance(who, Response):
        return who
    svc = get_services(request)
    streams, chosen = stream_choice(svc, stream)
    return show_page(
        request,
        "dashboard.html",
        who,
        stats=svc.reads.streams.stats(chosen),
        streams=streams,
        stream=chosen or "",
    )


@router.get("/review")
def review_page(request: Request, stream: str = "") -> Response:
    """A second look at the labels no human gave, one stream at a time (by default the
    one with the most of them); the agreement rate beside it."""
    who = guard(request)
    if isinstance(who, Response):
        return who
    svc = get_services(request)
    streams, chosen = stream_choice(svc, stream)
    rates = ReviewReads(svc.reads.objects.engine).stats(streams)
    if chosen is None and rates:
        chosen = max(rates, key=lambda r: int(r["waiting"]))["stream"]
    boot = {"stream": chosen, "user": who.name}
    return show_page(request, "review.html", who, streams=streams, stream=chosen or "", boot=boot)


@router.get("/streams")
def streams_page(request: Request, stream: str = "") -> Response:
    """Streams and their label sets (admins only): create, archive, edit, rename, merge."""
    who = guard(request, "admin")
    if isinstance(who, Response):
        return who
    svc = get_services(request)
    names = {r["name"] for r in svc.repo.streams()}
    # (Not ``stream`` in the context: the base template would make the page's live
    # connection listen to that stream only, and this page lists them all.)
    page_data = {"selected": stream if stream in names else None}
    return show_page(request, "streams.html", who, page_data=page_data)


@router.get("/admin")
def admin_page(request: Request) -> Response:
    """Supervisors' accounts and robots' API keys (admins only)."""
    who = guard(request, "admin")
    if isinstance(who, Response):
        return who
    svc = get_services(request)
    accounts = svc.accounts
    return show_page(
        request, "admin.html", who, users=accounts.list_users(), keys=accounts.list_keys()
    )

"""The server-rendered pages' own wording: the clusters filter, times and similarity in words.

In process (TestClient, a real SQLite file), signed in through the sign-in form as a
browser is; the HTML is read with regular expressions.
"""

from __future__ import annotations

import re
import statistics

import numpy as np
import pytest

from app.web.pages import FAR_RATIO, SOURCES, closeness
from tests.app.conftest import PASSWORD, Service, ServiceFactory, vec

# "17 Dec 2026, 12:04:31 UTC": to the second, no microseconds, no ISO "T".
READABLE = re.compile(r"^\d{1,2} [A-Z][a-z]{2} \d{4}, \d\d:\d\d:\d\d UTC$")


def _browser(svc: Service, name: str = "sup1") -> None:
    svc.add_user(name)
    r = svc.client.post(
        "/login", data={"username": name, "password": PASSWORD}, follow_redirects=False
    )
    assert r.status_code == 303


def _page(svc: Service, path: str, **params: str) -> str:
    r = svc.client.get(path, params=params)
    assert r.status_code == 200, r.text[:300]
    return str(r.text)


def _row_ids(html: str) -> list[int]:
    return [int(x) for x in re.findall(r'<tr data-id="(\d+)"', html)]


def test_the_clusters_list_filters_on_predicted_labels(make_service: ServiceFactory) -> None:
    svc = make_service(learner="active", budget=0.5)
    robot = svc.robot()
    sup = svc.user("answers")
    for name in "ABCABCABCABC":
        svc.post(robot, vec(name), stream="s")
    first = svc.queries(sup, stream="s")[0]
    svc.answer(sup, first["id"], "apple")
    api = svc.get(sup, "/api/v1/clusters", stream="s", label_source="predicted", limit=500)
    predicted = sorted(c["id"] for c in api["data"])
    assert predicted, "one answer gives the learner's label to other centers"
    assert all(c["label_source"] == "predicted" for c in api["data"])

    _browser(svc)
    html = _page(svc, "/clusters", stream="s")
    assert list(SOURCES) == ["human", "predicted", "pending"]
    assert '<option value="predicted" >predicted by the learner</option>' in html
    html = _page(svc, "/clusters", stream="s", label_source="predicted")
    assert '<option value="predicted" selected>' in html
    assert sorted(_row_ids(html)) == predicted
    # Every row's own label is a prediction (badge of the center's source).
    cells = re.findall(r'<td class="cell-label">(.*?)</td>', html, flags=re.S)
    assert len(cells) == len(predicted)
    assert all("src-predicted" in c for c in cells)
    humans = _row_ids(_page(svc, "/clusters", stream="s", label_source="human"))
    assert humans
    assert not set(humans) & set(predicted)


@pytest.fixture
def spread(make_service: ServiceFactory) -> Service:
    """Clusters whose satellites lie near and far from their centers (seeded)."""
    svc = make_service(omega=3)
    robot = svc.robot()
    rng = np.random.default_rng(0)
    for scale in (0.1, 0.2, 0.1, 0.3, 0.2, 0.1, 3.0, 0.2, 0.1, 2.5):
        svc.post(robot, [float(v) for v in rng.normal(0, scale, 4)], stream="s")
    return svc


def test_satellites_say_how_close_they_are_in_words(spread: Service) -> None:
    svc = spread
    _browser(svc)
    clusters = svc.state.reads.clusters
    words: list[str] = []
    for cluster in clusters.list_clusters(stream="s")[0]:
        sims = {oid: 1.0 / d for oid, d in clusters.satellites_by_similarity(cluster["id"]) if d}
        if not sims:
            continue
        median = statistics.median(sims.values())
        html = _page(svc, f"/clusters/{cluster['id']}")
        assert f"this cluster's median, {median:.3g}" in html
        for oid, sim in sims.items():
            item = html[html.index(f'id="object-{oid}"') :]
            item = item[: item.index("</li>")]
            shown = re.search(r'class="small closeness closeness-[a-z-]+"[^>]*>([^<]*)<', item)
            assert shown is not None, item
            word = "close" if sim >= median else "far" if sim < FAR_RATIO * median else None
            assert shown.group(1) == f"{closeness(sim, median)} · similarity {sim:.3g}"
            if word is not None:
                assert shown.group(1).startswith(f"{word} ·")
            words.append(shown.group(1).split(" · ")[0])
    assert "close" in words
    assert "far" in words, "the seeded stream has satellites far from their centers"


def test_the_history_shows_times_people_read(spread: Service) -> None:
    svc = spread
    sup = svc.user("answers")
    query = svc.queries(sup, stream="s")[0]
    svc.answer(sup, query["id"], "pebble")
    _browser(svc)
    html = _page(svc, f"/clusters/{query['object_id']}")
    times = re.findall(r'<time datetime="([^"]+)" data-local>([^<]*)</time>', html)
    assert times, "the answer is in the history"
    for iso, text in times:
        assert READABLE.match(text), text
        assert "." not in text
        assert iso.endswith("+00:00")  # the machine-readable instant stays exact


def test_stream_selectors_hide_archived_streams_unless_named(
    make_service: ServiceFactory,
) -> None:
    svc = make_service()
    robot = svc.robot()
    root = svc.user("root", role="admin")
    for name in ("live", "more", "old"):  # the label page shows a selector from two on
        svc.post(robot, vec("A"), stream=name)
    r = svc.client.patch("/api/v1/streams/old", json={"archived": True}, headers=root)
    assert r.status_code == 200, r.text
    _browser(svc)
    option = '<option value="{}" {}>'
    for path in ("/", "/clusters", "/dashboard"):
        html = _page(svc, path)
        assert option.format("live", "") in html, path
        assert 'value="old"' not in html, path
        html = _page(svc, path, stream="old")  # named in the address: shown, chosen
        assert option.format("old", "selected") in html, path
        assert 'value="nowhere"' not in _page(svc, path, stream="nowhere")

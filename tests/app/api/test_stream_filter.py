"""``?stream=`` on ``/api/v1/stats``, ``/api/v1/metrics/timeline`` and ``/dashboard``."""

from __future__ import annotations

from tests.app.conftest import PASSWORD, Service, vec


def _two_streams(svc: Service, robot: dict[str, str], sup: dict[str, str]) -> None:
    for n in "AAB":
        svc.post(robot, vec(n), stream="lidar", ground_truth="car")
    for n in "CCDDE":
        svc.post(robot, vec(n), stream="rgbd", ground_truth="mug")
    [q] = svc.queries(sup, stream="lidar")[:1]
    svc.answer(sup, q["id"], "car")


def _counts(s: dict[str, object]) -> dict[str, object]:
    return {k: v for k, v in s.items() if k not in ("writer_backlog", "websocket_clients")}


def test_stats_of_each_stream_add_up_to_the_whole(
    svc: Service, robot: dict[str, str], sup: dict[str, str]
) -> None:
    _two_streams(svc, robot, sup)
    whole = svc.stats(sup)
    parts = [svc.get(sup, "/api/v1/stats", stream=s) for s in ("lidar", "rgbd")]
    assert [p["objects"] for p in parts] == [3, 5]
    assert [p["streams"] for p in parts] == [1, 1]
    for key in ("objects", "clusters"):
        assert sum(p[key] for p in parts) == whole[key]
    for group in ("queries", "labels"):
        for k, v in whole[group].items():
            assert sum(p[group][k] for p in parts) == v, (group, k)
    assert parts[0]["queries"]["answered"] == 1
    assert parts[1]["queries"]["answered"] == 0
    assert parts[1]["labels"]["human"] == 0
    assert max(p["last_event_id"] for p in parts) == whole["last_event_id"]


def test_a_stream_filter_names_a_stream(svc: Service, robot: dict[str, str]) -> None:
    svc.post(robot, vec("A"))
    for path in ("/api/v1/stats", "/api/v1/metrics/timeline"):
        r = svc.client.get(path, headers=robot, params={"stream": "nope"})
        assert r.status_code == 404, (path, r.text)
        assert "no stream 'nope'" in r.text
        r = svc.client.get(path, headers=robot, params={"stream": "a b"})
        assert r.status_code == 422, (path, r.text)


def test_the_timeline_of_a_stream_replays_its_events_only(
    svc: Service, robot: dict[str, str], sup: dict[str, str]
) -> None:
    _two_streams(svc, robot, sup)
    whole = svc.get(sup, "/api/v1/metrics/timeline")
    lidar = svc.get(sup, "/api/v1/metrics/timeline", stream="lidar")
    rgbd = svc.get(sup, "/api/v1/metrics/timeline", stream="rgbd")
    assert [t["now"]["total_objects"] for t in (lidar, rgbd, whole)] == [3, 5, 8]
    assert [t["answers"] for t in (lidar, rgbd, whole)] == [1, 0, 1]
    assert lidar["now"]["labels"]["human"] == 1
    assert rgbd["now"]["labels"]["human"] == 0
    assert sum(b["objects"] for b in rgbd["buckets"]) == 5
    # The filtered timelines advance too: one more rgbd object shows in rgbd only.
    svc.post(robot, vec("E"), stream="rgbd")
    assert svc.get(sup, "/api/v1/metrics/timeline", stream="rgbd")["now"]["total_objects"] == 6
    assert svc.get(sup, "/api/v1/metrics/timeline", stream="lidar")["now"]["total_objects"] == 3


def test_the_dashboard_offers_the_streams_and_shows_the_chosen_ones_counts(
    svc: Service, robot: dict[str, str], sup: dict[str, str]
) -> None:
    _two_streams(svc, robot, sup)
    r = svc.client.post("/api/v1/auth/session", data={"username": "sup1", "password": PASSWORD})
    assert r.status_code in (200, 204), r.text
    page = svc.client.get("/dashboard", params={"stream": "rgbd"})
    assert page.status_code == 200, page.text
    html = page.text
    assert 'id="stream-select"' in html
    assert '<option value="rgbd" selected>' in html
    assert 'data-stream="rgbd"' in html  # the live connection listens to rgbd only
    assert '<span class="tile-value" id="t-objects">5</span>' in html
    every = svc.client.get("/dashboard", params={"stream": "nope"}).text
    assert '<span class="tile-value" id="t-objects">8</span>' in every
    assert "data-stream=" not in every

"""``/api/v1/streams``: a stream set up with its own learner and budget, listed, re-budgeted."""

from __future__ import annotations

from tests.app.conftest import Service, ServiceFactory, vec


def test_an_admin_sets_up_streams_with_their_own_learner_and_budget(
    make_service: ServiceFactory,
) -> None:
    svc = make_service()  # the tests' default learner for new streams: the paper's
    admin, robot, sup = svc.user("root", "admin"), svc.robot(), svc.user("sup")
    r = svc.client.post(
        "/api/v1/streams", json={"name": "lidar", "learner": "active", "budget": 0.5}, headers=admin
    )
    assert r.status_code == 201, r.text
    assert r.json() | {"created_at": None} == {
        "name": "lidar",
        "learner": "active",
        "budget": 0.5,
        "objects": 0,
        "human": 0,
        "pending_queries": 0,
        "created_at": None,
        "archived": False,
        "archived_at": None,
        "label_set": {"closed": False, "labels": []},
    }
    rec = svc.post(robot, vec("A"), stream="lidar")
    assert rec["query_id"] is not None  # the first object of an active stream is asked about
    svc.post(robot, vec("B"), stream="other")  # created by its first post: server defaults
    listed = {s["name"]: s for s in svc.get(sup, "/api/v1/streams")["data"]}
    assert (listed["lidar"]["learner"], listed["lidar"]["objects"]) == ("active", 1)
    assert (listed["other"]["learner"], listed["other"]["budget"]) == ("exemplar", None)

    r = svc.client.patch("/api/v1/streams/lidar", json={"budget": 0.05}, headers=admin)
    assert (r.status_code, r.json()["budget"]) == (200, 0.05)
    # Refusals name the problem and change nothing.
    for method, path, body, status in [
        ("post", "/api/v1/streams", {"name": "lidar", "learner": "exemplar"}, 409),
        ("patch", "/api/v1/streams/other", {"budget": 0.2}, 409),
        ("patch", "/api/v1/streams/nope", {"budget": 0.2}, 404),
        ("patch", "/api/v1/streams/lidar", {"budget": 0}, 422),
        ("patch", "/api/v1/streams/lidar", {"budget": 1.5}, 422),
        ("post", "/api/v1/streams", {"name": "bad name"}, 422),
        ("post", "/api/v1/streams", {"name": "x", "budget": 0.2, "learner": "exemplar"}, 422),
    ]:
        r = svc.client.request(method, path, json=body, headers=admin)
        assert r.status_code == status, (path, body, r.text)
    r = svc.client.patch("/api/v1/streams/lidar", json={"budget": 0.2}, headers=sup)
    assert r.status_code == 403
    after = {s["name"]: s for s in svc.get(sup, "/api/v1/streams")["data"]}
    assert after["lidar"]["budget"] == 0.05 and "x" not in after  # noqa: PT018


def test_a_stream_keeps_its_settings_across_a_restart(make_service: ServiceFactory) -> None:
    svc = make_service()
    admin, robot = svc.user("root", "admin"), svc.robot()
    svc.client.post("/api/v1/streams", json={"name": "s", "learner": "active"}, headers=admin)
    svc.client.patch("/api/v1/streams/s", json={"budget": 0.3}, headers=admin)
    for n in "AAB":
        svc.post(robot, vec(n), stream="s")
    svc.client.__exit__(None, None, None)
    again = Service(type(svc.client)(svc.client.app), svc.settings)
    with again.client:
        [s] = again.get(admin, "/api/v1/streams")["data"]
        assert (s["learner"], s["budget"], s["objects"]) == ("active", 0.3, 3)


def test_a_stream_set_up_empty_takes_objects_after_a_restart(make_service: ServiceFactory) -> None:
    svc = make_service()
    admin, robot = svc.user("root", "admin"), svc.robot()
    for name, learner in (("a", "active"), ("e", "exemplar")):
        r = svc.client.post(
            "/api/v1/streams", json={"name": name, "learner": learner}, headers=admin
        )
        assert r.status_code == 201, r.text
    svc.client.__exit__(None, None, None)
    again = Service(type(svc.client)(svc.client.app), svc.settings)
    with again.client:
        for name in "ae":
            rec = again.post(robot, vec("A"), stream=name)
            assert rec["vertex"] == 0
        listed = {s["name"]: s["learner"] for s in again.get(admin, "/api/v1/streams")["data"]}
        assert listed == {"a": "active", "e": "exemplar"}

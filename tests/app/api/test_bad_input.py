"""Bad input: a 4xx that says what was wrong, never a 5xx, and nothing stored changes."""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any

import httpx
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from app import security
from tests.app.conftest import (
    DIM,
    Service,
    ServiceFactory,
    b64,
    png,
    rgbd_crop,
    running_service,
    vec,
)

JSON = {"Content-Type": "application/json"}


@dataclass
class World:
    """A service with a little stored state to compare before and after each refusal."""

    svc: Service
    robot: dict[str, str]
    sup: dict[str, str]
    center: dict[str, Any]
    pending: dict[str, Any]

    def snapshot(self) -> Any:
        s = self.svc
        return (
            s.stats(self.sup),
            s.get(self.sup, "/api/v1/objects")["data"],
            s.get(self.sup, "/api/v1/queries", status="pending")["data"],
            s.get(self.sup, "/api/v1/queries", status="answered")["data"],
        )

    def refused(self, r: httpx.Response, status: int, *needles: str) -> str:
        """Check a refusal; returns its detail as text."""
        assert r.status_code == status, (r.status_code, r.text)
        detail = json.dumps(r.json()["detail"], ensure_ascii=False)
        for needle in needles:
            assert needle.lower() in detail.lower(), (needle, detail)
        return detail


def _seed(svc: Service) -> World:
    robot, sup = svc.robot(), svc.user("sup1")
    a = svc.post_many(robot, "AA")
    b = svc.post_many(robot, "BB")
    svc.answer(sup, a[0]["query_id"], "mug")
    return World(svc, robot, sup, a[0], b[1])


@pytest.fixture(scope="module")
def _shared_world(tmp_path_factory: pytest.TempPathFactory) -> Iterator[World]:
    """One seeded service for the module: every test checks that it left it unchanged."""
    with running_service(tmp_path_factory.mktemp("bad-input")) as svc:
        yield _seed(svc)


@pytest.fixture
def world(_shared_world: World) -> Iterator[World]:
    before = _shared_world.snapshot()
    yield _shared_world
    assert _shared_world.snapshot() == before, "a refused request changed what is stored"


def _post(w: World, body: Any, path: str = "/api/v1/objects") -> httpx.Response:
    return w.svc.client.post(path, json=body, headers=w.robot)


def _raw(w: World, raw: bytes, path: str = "/api/v1/objects") -> httpx.Response:
    return w.svc.client.post(path, content=raw, headers={**w.robot, **JSON})


# ------------------------------------------------------------------ feature vectors
@pytest.mark.parametrize(
    ("raw", "needle"),
    [
        (b'{"features": [1, 2', "json"),
        (b"", "json"),
        (b"\xff\xfe not utf-8", "json"),
        (b"[1, 2, 3, 4]", "object"),
        (b'{"features": [0, NaN, 0, 0]}', "finite"),
        (b'{"features": [0, Infinity, 0, 0]}', "finite"),
        (b'{"features": [0, -Infinity, 0, 0]}', "finite"),
        (b'{"features": [0, 1e400, 0, 0]}', "finite"),
        (b'{"features": [0, "one", 0, 0]}', "number"),
        (b'{"features": [0, null, 0, 0]}', "number"),
        (b'{"features": []}', "at least 1"),
        (b'{"features": 3}', "list"),
        (b'{"features": [0, 0, 0, 0], "colour": "red"}', "extra"),
        (b'{"features": [0, 0, 0, 0], "stream": "my stream"}', "pattern"),
        (b'{"features": [0, 0, 0, 0], "stream": ""}', "pattern"),
        (b'{"features": [0, 0, 0, 0], "source_ref": "' + b"x" * 201 + b'"}', "200"),
        (b'{"features": [0, 0, 0, 0], "ground_truth": "' + b"x" * 201 + b'"}', "200"),
        (b'{"features": [0, 0, 0, 0], "loc": [1, 2]}', "rgb-d"),
        (b"{" * 5000 + b"}" * 5000, ""),
        (b'{"features": ' + b"[" * 5000 + b"]" * 5000 + b"}", ""),
    ],
)
def test_malformed_features_are_refused(world: World, raw: bytes, needle: str) -> None:
    world.refused(_raw(world, raw), 422, needle)


def test_beyond_float32_is_refused(world: World) -> None:
    world.refused(_raw(world, b'{"features": [0, 1e39, 0, 0]}'), 422, "float32")


def test_a_wrong_dimension_is_refused(world: World) -> None:
    world.refused(_post(world, {"features": [0.0] * (DIM + 1)}), 422, f"{DIM}-dimensional")


@pytest.mark.parametrize(
    ("body", "needle"),
    [
        ({}, "got none"),
        ({"stream": "x"}, "got none"),
        ({"features": vec("A"), "points": [[1.0, 2.0, 3.0]]}, "got features, points"),
        ({"features": vec("A"), "rgb": "AAAA", "depth": "AAAA"}, "exactly one"),
        ({"rgb": "AAAA"}, "needs both"),
        ({"depth": "AAAA"}, "needs both"),
        ({"features": vec("A"), "mask": "AAAA"}, "rgb-d"),
    ],
)
def test_payload_kinds_are_checked(world: World, body: dict[str, Any], needle: str) -> None:
    world.refused(_post(world, body), 422, needle)


# ------------------------------------------------------------------ RGB-D crops
def _crop_body(**overrides: Any) -> dict[str, Any]:
    rgb, depth = rgbd_crop()
    return {"rgb": b64(rgb), "depth": b64(depth), "stream": "rgbd", **overrides}


@pytest.mark.parametrize(
    ("overrides", "needle"),
    [
        ({"rgb": b64(os.urandom(300))}, "not a png"),
        ({"depth": b64(b"\x89PNG\r\n\x1a\n" + os.urandom(64))}, "depth"),
        ({"rgb": "this is not base64!"}, "'rgb' is not valid base64"),
        ({"depth": "QUJD$$"}, "'depth' is not valid base64"),
        ({"mask": "%%%"}, "'mask' is not valid base64"),
        ({"rgb": ""}, "at least 1"),
        ({"depth": b64(rgbd_crop(size=(30, 40))[1])}, "40 × 30"),
        ({"rgb": b64(rgbd_crop(size=(40, 41))[0])}, "41 × 40"),
        ({"depth": b64(rgbd_crop()[0])}, "16-bit"),
        ({"rgb": b64(rgbd_crop()[1])}, "8-bit"),
        ({"loc": [1, 2, 3]}, "loc"),
        ({"loc": ["a", "b"]}, "loc"),
    ],
)
def test_bad_crops_are_refused(world: World, overrides: dict[str, Any], needle: str) -> None:
    world.refused(_post(world, _crop_body(**overrides)), 422, needle)


def test_a_crop_of_extreme_aspect_ratio_is_refused(world: World) -> None:
    rgb, depth = rgbd_crop(size=(4, 400))
    body = _crop_body(rgb=b64(rgb), depth=b64(depth))
    world.refused(_post(world, body), 422, "aspect ratio")


def test_an_image_over_the_pixel_limit_is_refused(make_service: ServiceFactory) -> None:
    w = _seed(make_service(max_image_pixels=1000))
    before = w.snapshot()
    w.refused(_post(w, _crop_body()), 422, "1000")
    assert w.snapshot() == before


# ------------------------------------------------------------------ point clouds
@pytest.mark.parametrize(
    ("points", "needle"),
    [
        ([[1.0, 2.0]] * 3, "n × 3 or n × 4"),
        ([[1.0, 2.0, 3.0, 4.0, 5.0]] * 3, "n × 3 or n × 4"),
        ([[1.0, 2.0, 3.0], [1.0, 2.0, 3.0, 4.0]], "every row the same length"),
        ([[1.0, 2.0, 3.0], []], "n × 3"),
        ([], "at least 1"),
        ([[1.0, 2.0, float("nan")]], "finite"),
        ([1.0, 2.0, 3.0], "list"),
    ],
)
def test_bad_point_clouds_are_refused(world: World, points: Any, needle: str) -> None:
    raw = json.dumps({"points": points, "stream": "lidar"}).encode()
    world.refused(_raw(world, raw), 422, needle)


def test_too_many_points_or_features_are_refused(make_service: ServiceFactory) -> None:
    w = _seed(make_service(max_points=10, max_dim=8))
    before = w.snapshot()
    # 11 rows: refused while the body streams in (the list is longer than any limit)
    w.refused(_post(w, {"points": [[5.0, 0.0, 0.0]] * 11, "stream": "lidar"}), 413, "limit is 10")
    w.refused(_post(w, {"features": [0.0] * 9, "stream": "wide"}), 413, "9 features")
    assert w.snapshot() == before


# ------------------------------------------------------------------ sizes and batches
def test_an_oversized_body_is_refused(make_service: ServiceFactory) -> None:
    w = _seed(make_service(max_body_bytes=2048))
    before = w.snapshot()
    body = json.dumps({"features": [0.5] * 1000, "stream": "big"}).encode()
    assert len(body) > 2048
    w.refused(_raw(w, body), 413, "2048 bytes")
    w.refused(_raw(w, body, "/api/v1/objects/batch"), 413, "2048 bytes")
    # A body without a Content-Length (chunked) is counted as it arrives.
    r = w.svc.client.post(
        "/api/v1/objects", content=iter([body[:1500], body[1500:]]), headers={**w.robot, **JSON}
    )
    w.refused(r, 413, "2048 bytes")
    # So is a body that FastAPI parses itself (an answer), with a length or chunked.
    answer = f"/api/v1/queries/{w.pending['query_id']}/answer"
    big = json.dumps({"label": "x" * 3000}).encode()
    w.refused(w.svc.client.post(answer, content=big, headers={**w.sup, **JSON}), 413, "2048 bytes")
    r = w.svc.client.post(answer, content=iter([big[:1500], big[1500:]]), headers={**w.sup, **JSON})
    w.refused(r, 413, "2048 bytes")
    assert w.snapshot() == before


def test_a_batch_over_the_limit_is_refused(make_service: ServiceFactory) -> None:
    w = _seed(make_service(max_batch=3))
    before = w.snapshot()
    body = {"objects": [{"features": vec("A")}] * 4}
    w.refused(_post(w, body, "/api/v1/objects/batch"), 413, "more than 3 objects", "limit is 3")
    ok = _post(w, {"objects": [{"features": vec("A")}] * 3}, "/api/v1/objects/batch")
    assert ok.status_code == 201
    assert w.snapshot()[0]["objects"] == before[0]["objects"] + 3


@pytest.mark.parametrize(
    ("body", "needle"),
    [
        ({"objects": []}, "at least 1"),
        ({}, "missing"),
        ({"objects": [{"features": vec("A")}], "extra": 1}, "extra"),
        ({"objects": [{"features": vec("A")}, {"features": []}]}, "objects.1"),
    ],
)
def test_malformed_batches_are_refused(world: World, body: dict[str, Any], needle: str) -> None:
    r = _post(world, body, "/api/v1/objects/batch")
    detail = world.refused(r, 422)
    if needle == "objects.1":
        assert r.json()["detail"][0]["loc"][:2] == ["objects", 1]
    else:
        assert needle in detail.lower()


def test_a_batch_of_two_dimensions_in_a_new_stream_is_refused(world: World) -> None:
    body = {
        "objects": [
            {"features": [0.0] * 5, "stream": "new"},
            {"features": [0.0] * 6, "stream": "new"},
        ]
    }
    world.refused(_post(world, body, "/api/v1/objects/batch"), 422, "object 1", "5-dimensional")


# ------------------------------------------------------------------ ids and labels
@pytest.mark.parametrize(
    ("method", "path", "body"),
    [
        ("get", "/api/v1/objects/999", None),
        ("get", "/api/v1/objects/-1", None),
        ("get", "/api/v1/objects/999/cluster", None),
        ("get", "/api/v1/objects/999/media/rgb", None),
        ("post", "/api/v1/objects/999/label", {"label": "mug"}),
        ("delete", "/api/v1/objects/999/label", None),
        ("get", "/api/v1/queries/999", None),
        ("post", "/api/v1/queries/999/answer", {"label": "mug"}),
        ("delete", "/api/v1/queries/999/lease", None),
    ],
)
def test_unknown_ids_are_not_found(world: World, method: str, path: str, body: Any) -> None:
    r = world.svc.client.request(method.upper(), path, json=body, headers=world.sup)
    world.refused(r, 404, "999" if "-1" not in path else "-1")


def test_unknown_media_of_a_known_object_is_not_found(world: World) -> None:
    r = world.svc.client.get(f"/api/v1/objects/{world.center['id']}/media/rgb", headers=world.sup)
    world.refused(r, 404, "'rgb'")


@pytest.mark.parametrize(
    "path", ["/api/v1/objects/abc", "/api/v1/queries/abc", "/api/v1/objects/1.5/cluster"]
)
def test_non_integer_ids_are_refused(world: World, path: str) -> None:
    world.refused(world.svc.client.get(path, headers=world.sup), 422, "integer")


@pytest.mark.parametrize(
    ("label", "needle"),
    [("", "at least 1"), ("   ", "at least 1"), ("x" * 201, "at most 200"), (None, "string")],
)
@pytest.mark.parametrize("route", ["answer", "relabel"])
def test_bad_labels_are_refused(world: World, label: Any, needle: str, route: str) -> None:
    path = (
        f"/api/v1/queries/{world.pending['query_id']}/answer"
        if route == "answer"
        else f"/api/v1/objects/{world.pending['id']}/label"
    )
    r = world.svc.client.post(path, json={"label": label}, headers=world.sup)
    world.refused(r, 422, needle)


@pytest.mark.parametrize(
    "body", [{}, {"label": "mug", "confidence": 1}, {"labels": ["mug"]}, ["mug"], "mug"]
)
def test_malformed_answers_are_refused(world: World, body: Any) -> None:
    path = f"/api/v1/queries/{world.pending['query_id']}/answer"
    world.refused(world.svc.client.post(path, json=body, headers=world.sup), 422)


def test_a_malformed_answer_body_is_refused(world: World) -> None:
    path = f"/api/v1/queries/{world.pending['query_id']}/answer"
    r = world.svc.client.post(path, content=b'{"label": "mu', headers={**world.sup, **JSON})
    world.refused(r, 422, "json")


def test_a_200_character_label_is_accepted(svc: Service) -> None:
    w = _seed(svc)
    out = svc.answer(w.sup, w.pending["query_id"], "x" * 200)
    assert out["query"]["answer"] == "x" * 200


@pytest.mark.parametrize(
    ("path", "params"),
    [
        ("/api/v1/objects", {"limit": 0}),
        ("/api/v1/objects", {"limit": 5000}),
        ("/api/v1/objects", {"after": -1}),
        ("/api/v1/objects", {"label_source": "robot"}),
        ("/api/v1/queries", {"status": "open"}),
        ("/api/v1/queries", {"offset": -1}),
        ("/api/v1/objects/1/cluster", {"limit": 0}),
    ],
)
def test_bad_query_parameters_are_refused(world: World, path: str, params: dict[str, Any]) -> None:
    [name] = params
    r = world.svc.client.get(path, params=params, headers=world.sup)
    assert world.refused(r, 422)
    assert r.json()["detail"][0]["loc"] == ["query", name]


# ------------------------------------------------------------------ accounts
@pytest.mark.parametrize(
    "form",
    [{}, {"username": "sup1"}, {"password": "x"}, {"username": "", "password": "password1"}],
)
def test_malformed_sign_ins_are_refused(world: World, form: dict[str, str]) -> None:
    world.refused(world.svc.client.post("/api/v1/auth/token", data=form), 422)


@pytest.mark.parametrize(
    ("body", "needle"),
    [
        ({"name": "eve", "role": "supervisor", "password": "short"}, "at least 12"),
        ({"name": "e ve", "role": "supervisor", "password": "long enough"}, "pattern"),
        ({"name": "eve", "role": "robot", "password": "long enough"}, "admin"),
        ({"name": "eve", "role": "supervisor"}, "missing"),
    ],
)
def test_bad_accounts_are_refused(svc: Service, body: dict[str, Any], needle: str) -> None:
    admin = svc.user("root", role="admin")
    r = svc.client.post("/api/v1/users", json=body, headers=admin)
    assert r.status_code == 422
    assert needle in json.dumps(r.json()["detail"])
    assert [u["name"] for u in svc.get(admin, "/api/v1/users")["data"]] == ["root"]
    r = svc.client.post("/api/v1/keys", json={"name": "has space"}, headers=admin)
    assert r.status_code == 422
    assert svc.get(admin, "/api/v1/keys")["data"] == []


def test_refusals_log_no_events(svc: Service) -> None:
    """A command the writer refuses (a conflict) adds nothing to the event log."""
    w = _seed(svc)
    before = w.snapshot()
    r = svc.client.post(
        f"/api/v1/queries/{w.center['query_id']}/answer", json={"label": "cup"}, headers=w.sup
    )
    w.refused(r, 409, "already answered")
    r = svc.client.delete(f"/api/v1/objects/{w.pending['id']}/label", headers=w.sup)
    w.refused(r, 409, "no human label")
    assert w.snapshot() == before
    # The next accepted command gets the next event id.
    last = before[0]["last_event_id"]
    svc.post(w.robot, vec("B"))
    assert svc.state.reads.events.events_after(last, 100)[0]["id"] == last + 1


def test_png_helper_makes_8_bit_rgb_and_16_bit_depth() -> None:
    """The crop tests send what they claim to send."""
    from io import BytesIO

    import numpy as np
    from PIL import Image

    rgb, depth = rgbd_crop()
    assert Image.open(BytesIO(rgb)).mode == "RGB"
    assert Image.open(BytesIO(depth)).mode == "I;16"
    assert Image.open(BytesIO(png(np.zeros((2, 2), np.uint8)))).mode == "L"


# ------------------------------------------------------------------ fuzzing
_JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=6), inner, max_size=4)
    ),
    max_leaves=20,
)
_FIELDS = [
    "features",
    "rgb",
    "depth",
    "mask",
    "loc",
    "points",
    "stream",
    "source_ref",
    "ground_truth",
]
_BODIES = _JSON | st.dictionaries(st.sampled_from(_FIELDS), _JSON, max_size=4)


@given(body=_BODIES)
@settings(
    max_examples=150,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
def test_no_body_gets_a_server_error(svc: Service, body: Any) -> None:
    robot = {"X-API-Key": "oscl-fuzz-key"}
    if svc.state.accounts.key_by_hash(security.digest(robot["X-API-Key"])) is None:
        svc.state.auth.add_key("fuzz", robot["X-API-Key"])
        # No feature worker: a well-formed point cloud gets a vector of the right length.
        done: Future[Any] = Future()
        done.set_result(np.zeros(21_000, np.float32))
        svc.state.features.lidar = lambda pts: done  # type: ignore[method-assign]
    for path, payload in (
        ("/api/v1/objects", body),
        ("/api/v1/objects/batch", {"objects": [body]}),
    ):
        # json.dumps writes NaN and Infinity as the bare tokens a sloppy client would send.
        raw = json.dumps(payload).encode()
        r = svc.client.post(path, content=raw, headers={**robot, **JSON})
        assert r.status_code in (201, 413, 422), (path, payload, r.status_code, r.text)
        if r.status_code != 201:
            assert r.json()["detail"]

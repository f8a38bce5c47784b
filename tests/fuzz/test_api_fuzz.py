"""Fuzzing the API from its own OpenAPI schema: bad input gets a clear 4xx, never a 5xx,
and a refused request changes nothing stored.

Every operation of ``create_app(...).openapi()`` runs twice, through schemathesis'
generators (positive and negative data, the examples, coverage and fuzzing phases):

- signed in with the credentials of its role: the robot key for ``POST /objects`` and
  ``/objects/batch``, an admin token for ``/users`` and ``/keys``, a supervisor token for
  everything else (``DELETE /auth/token`` gets a fresh token of its own to sign out);
- without credentials: a protected operation never succeeds.

Checks on every response (see :data:`CHECKS` for what is left out and why): no 5xx; a
2xx body conforms to the response schema; a 4xx carries a non-empty ``detail``; after a
4xx, ``GET /api/v1/stats`` and a digest of the stored tables are what they were before.

No operation of the document is excluded. What is not in it is not fuzzed here: the
browser pages, ``/static``, ``/docs`` (``include_in_schema=False``; the UI's own tests
cover them) and ``WS /api/v1/events`` (its parameters and auth: targeted tests below).

One stand-in: the HMP sparse coding of valid ``points`` / RGB-D payloads
(``conftest.CheapFeatures``; the input preparation that can refuse a payload still
runs). Measured on this machine, one LiDAR object costs 0.02 s (one point) to 5 s and
1.1 GB of worker memory (four points in a ring: an 1800 × 3 range image upscaled to
50 × 30000), which would make the run's length depend on the floats drawn. Targeted
tests below send point clouds through the real worker processes.

schemathesis cannot draw well-formed objects from the schema (it cannot say "exactly
one payload", "rows of 3 or 4"), so ``test_shaped_*`` draw near-valid ones with
Hypothesis, with the same checks. Targeted cases the generators do not reach: 10,000-deep
nested JSON, a 5 MB string, a decompression-bomb PNG (a 20000 × 20000 header on a few
KB), ten million points, ids beyond 64 bits.
"""

from __future__ import annotations

import base64
import io
import json
import logging
import os
import resource
import struct
import zlib
from collections.abc import Callable, Iterator, MutableMapping
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import requests
import schemathesis
from argon2 import PasswordHasher
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image
from schemathesis.checks import not_a_server_error
from schemathesis.core.failures import AcceptedNegativeData, FailureGroup
from schemathesis.core.parameters import ParameterLocation
from schemathesis.specs.openapi.checks import negative_data_rejection, response_schema_conformance
from starlette.websockets import WebSocketDisconnect

from app import security
from app.api.deps import ServiceState
from app.main import create_app
from app.services.writer import Writer
from app.settings import Settings

from .conftest import (
    BASE_URL,
    REVOKING,
    SERVICE_SETTINGS,
    TALLY,
    FuzzService,
    Hang,
    seed,
)

# ---------------------------------------------------------------------- the schema


def _openapi_document() -> dict[str, Any]:
    """The service's OpenAPI document (no lifespan runs; the 'oscl' logger is left as found)."""
    logger = logging.getLogger("oscl")
    saved = (logger.handlers[:], logger.level, logger.propagate)
    try:
        app = create_app(Settings(data_dir=Path("unused"), **SERVICE_SETTINGS))
        return app.openapi()
    finally:
        logger.handlers[:], logger.level, logger.propagate = saved


SCHEMA = schemathesis.openapi.from_dict(_openapi_document(), config=schemathesis.Config())
SCHEMA.config.phases.update(phases=["examples", "coverage", "fuzzing"])
SCHEMA.config.generation.update(modes=list(schemathesis.GenerationMode), database="none")

OPERATIONS = sorted(op.ok().label for op in SCHEMA.get_all_operations())  # type: ignore[union-attr]
PUBLIC = {"GET /healthz", "POST /api/v1/auth/token", "POST /api/v1/auth/session"}
ROBOT_OPS = {"POST /api/v1/objects", "POST /api/v1/objects/batch"}


def role_of(label: str) -> str:
    if label in ROBOT_OPS:
        return "robot"
    path = label.split(" ", 1)[1]
    if path.startswith(("/api/v1/users", "/api/v1/keys")):
        return "admin"
    return "supervisor"


# ---------------------------------------------------------------------- the checks


def success_conforms(ctx: Any, response: Any, case: Any) -> bool | None:
    """``response_schema_conformance`` on 2xx only.

    FastAPI documents each route's 2xx model and a 422 of its own shape
    (``HTTPValidationError``); the service's own refusals (401, 403, 404, 409, 413 and
    the 422 of a payload its decoder refuses) are ``{"detail": "<message>"}`` and are
    not documented at all, by design (README: "Bad input gets a 4xx naming the
    problem"). Validating 4xx bodies would only restate that deviation.
    """
    if 200 <= response.status_code < 300:
        return response_schema_conformance(ctx, response, case)
    return None


def refuses_negative_data(ctx: Any, response: Any, case: Any) -> bool | None:
    """``negative_data_rejection`` for JSON bodies: a body that breaks the schema gets a 4xx.

    Query and path values are text on the wire, and FastAPI (pydantic's lax mode) reads
    them the way the schema's types allow: ``?skip=0.0`` is the integer 0, ``?stream=false``
    (schemathesis' one-element array ``[false]``) is the string ``"false"``. Such a
    "violation" is not one once sent, so only a violated body, where JSON keeps its types,
    must be refused; FastAPI checks the parameters against the very annotations their
    schema is generated from. The bodies' schemas are partly written by hand (``POST
    /objects``), which is where schema and server could drift apart.
    """
    if response.status_code == 413:
        # Refused for its size while it streamed in (app/api/bodies.py), before any
        # schema check: a refusal too, only one schemathesis does not count as such.
        return None
    try:
        return negative_data_rejection(ctx, response, case)
    except AcceptedNegativeData:
        data = case.meta.phase.data
        locations = {m.parameter_location for m in data.mutations}
        if data.parameter_location is not None:
            locations.add(data.parameter_location)
        if locations and ParameterLocation.BODY not in locations:
            return None
        raise


# Left out: ``status_code_conformance`` (every undocumented 401/403/404/409/413 would
# fail it, see above); ``content_type_conformance`` (the media and view routes answer
# image/png or application/x-npy where FastAPI documents application/json);
# ``positive_data_acceptance`` (schema-valid data may still name an unknown id: 404);
# ``max_response_time`` (timing is not asserted: the watchdog catches hangs).
CHECKS: list[Callable[..., bool | None]] = [
    not_a_server_error,
    success_conforms,
    refuses_negative_data,
]

FUZZ = settings(
    max_examples=100,
    derandomize=True,  # the same cases on every run (CI is reproducible)
    deadline=None,
    database=None,
    suppress_health_check=[
        HealthCheck.too_slow,  # every example is a request, a snapshot or two
        HealthCheck.filter_too_much,  # schemathesis filters negative data it cannot send
        HealthCheck.data_too_large,
    ],
)


def _exercise(svc: FuzzService, case: Any, headers: dict[str, str], tag: str) -> httpx.Response:
    label = case.operation.label
    before = svc.snapshot()
    kwargs = case.as_transport_kwargs(base_url=BASE_URL, headers=headers)
    try:
        response = svc.send(kwargs)
    except Hang:
        raise
    except Exception as exc:  # TestClient re-raises what the app did not handle: a 500
        raise AssertionError(
            f"{label}: the server raised {type(exc).__name__}: {exc} "
            f"(a 500 in production)\n{case.as_curl_command()}"
        ) from exc
    TALLY.requests[f"{tag} {label}"] += 1
    TALLY.statuses[response.status_code] += 1
    case.validate_response(response, checks=CHECKS)
    status = response.status_code
    if 400 <= status < 500:
        try:
            detail = response.json().get("detail")
        except (ValueError, AttributeError):
            detail = None
        assert detail, f"{label}: a {status} without a 'detail' naming the problem: {response.text}"
        assert svc.snapshot() == before, (
            f"{label}: a refused request ({status} {response.text[:300]}) changed what is "
            f"stored\n{case.as_curl_command()}"
        )
    elif status < 300 and label in REVOKING:
        svc.repair()
    return response


@SCHEMA.parametrize()
@FUZZ
def test_signed_in(case: Any, fuzz_service: FuzzService) -> None:
    label = case.operation.label
    if label == "DELETE /api/v1/auth/token":
        headers = fuzz_service.throwaway_token()
    else:
        headers = fuzz_service.headers(role_of(label))
    _exercise(fuzz_service, case, headers, "signed-in")
    TALLY.finished.add(f"signed-in {label}")


@SCHEMA.parametrize()
@settings(FUZZ, max_examples=15)
def test_anonymous(case: Any, fuzz_service: FuzzService) -> None:
    label = case.operation.label
    response = _exercise(fuzz_service, case, {}, "anonymous")
    if label not in PUBLIC:
        status = response.status_code
        # Whatever the body (even one FastAPI cannot decode, which it reports before
        # the route's dependencies run: app/api/errors.py checks the caller first), a
        # protected operation says 401 (or 404/405 when the generated path no longer
        # matches the route).
        assert status in (401, 404, 405), (
            f"{label} without credentials: {status} {response.text[:300]}"
        )
    TALLY.finished.add(f"anonymous {label}")


# ------------------------------------------------------- payloads shaped like objects
#
# The schema cannot say "exactly one of features, rgb + depth, points" nor "rows of 3 or
# 4", so schemathesis almost never draws a well-formed point cloud or crop (none in a
# run, measured). These strategies draw near-valid objects, with edge values, so the
# payloads get through parsing into decoding, feature preparation and the writer.

EDGE_FLOATS = st.sampled_from(
    [0.0, -0.0, 5e-324, 1e-320, 1e-40, 1.0, -1.0, 3.0e38, -3.4e38, 3.5e38, 1e39, 1e308]
)
# Mostly within float32 (the store's precision), and its edges, and beyond now and then.
FLOATS = st.one_of(
    st.floats(-1e4, 1e4),
    st.floats(width=32, allow_nan=False, allow_infinity=False),
    EDGE_FLOATS,
    st.floats(allow_nan=False, allow_infinity=False),
)
STREAMS = st.sampled_from(["default", "lidar", "rgbd", "other"]) | st.from_regex(
    r"\A[A-Za-z0-9_.:-]{1,8}\Z"
)


@st.composite
def point_clouds(draw: st.DrawFn) -> list[list[float]]:
    width = draw(st.sampled_from([3, 4, 3, 4, 3, 4, 2, 5]))
    rows = draw(st.integers(1, 5))  # the limit is 4: 5 rows is a 413
    cloud = [draw(st.lists(FLOATS, min_size=width, max_size=width)) for _ in range(rows)]
    if draw(st.integers(0, 9)) == 0 and rows > 1:  # a ragged cloud
        cloud[-1] = [*cloud[-1], 1.0]
    return cloud


@st.composite
def pngs(draw: st.DrawFn, height: int, width: int, kind: str) -> bytes:
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    mode = draw(
        st.sampled_from(
            {
                "rgb": ["RGB", "RGB", "RGBA", "L", "P", "LA", "I;16"],
                "depth": ["I;16", "I;16", "I;16", "L", "RGB"],
                "mask": ["L", "1", "I;16", "RGB"],
            }[kind]
        )
    )
    if mode == "I;16":
        zeros = draw(st.booleans())
        pixels = np.zeros((height, width), np.uint16)
        if not zeros:
            pixels = rng.integers(0, 65535, (height, width), endpoint=True).astype(np.uint16)
        return _png(pixels)
    channels = {"RGB": 3, "RGBA": 4, "LA": 2}.get(mode)
    shape = (height, width) if channels is None else (height, width, channels)
    pixels = rng.integers(0, 256, shape).astype(np.uint8)
    image = Image.fromarray(pixels)
    if mode in ("P", "1"):
        image = Image.fromarray(pixels).convert(mode)
    buf = io.BytesIO()
    image.save(buf, format="PNG")
    return buf.getvalue()


@st.composite
def crops(draw: st.DrawFn) -> dict[str, Any]:
    h, w = draw(st.integers(1, 66)), draw(st.integers(1, 66))  # 4096 pixels is the limit
    other = (h, w) if draw(st.integers(0, 5)) else (draw(st.integers(1, 8)), w)
    body: dict[str, Any] = {
        "rgb": _b64(draw(pngs(h, w, "rgb"))),
        "depth": _b64(draw(pngs(*other, "depth"))),
    }
    if draw(st.booleans()):
        body["mask"] = _b64(draw(pngs(h, w, "mask")))
    if draw(st.booleans()):
        body["loc"] = [draw(st.integers(0, 100_000)), draw(st.integers(0, 100_000))]
    return body


@st.composite
def objects(draw: st.DrawFn) -> dict[str, Any]:
    kind = draw(st.sampled_from(["points", "rgbd", "features", "points", "rgbd"]))
    if kind == "features":
        length = draw(st.sampled_from([8, 8, 8, 1, 3, 9]))
        features = draw(st.lists(FLOATS, min_size=length, max_size=length))
        body: dict[str, Any] = {"features": features}
    elif kind == "points":
        body = {"points": draw(point_clouds())}
    else:
        body = draw(crops())
    # Mostly the stream of its kind (a stream keeps the dimension it started with).
    home = {"features": "default", "points": "lidar", "rgbd": "rgbd"}[kind]
    body["stream"] = draw(st.sampled_from([home, home, home]) | STREAMS)
    if draw(st.booleans()):
        body["source_ref"] = draw(st.text(max_size=8) | st.text(max_size=8) | st.just("r" * 201))
    return body


BATCHES = st.lists(objects(), min_size=1, max_size=9)  # the limit is 8


def _check_refusal(
    svc: FuzzService, label: str, send: Callable[[], httpx.Response]
) -> httpx.Response:
    """Send once, with the same checks as the schema-driven cases (minus the schema's own)."""
    before = svc.snapshot()
    response = send()
    TALLY.requests[f"shaped {label}"] += 1
    TALLY.statuses[response.status_code] += 1
    status = response.status_code
    assert status < 500, f"{label}: {status} {response.text[:500]}"
    if 400 <= status < 500:
        assert response.json()["detail"], response.text
        assert svc.snapshot() == before, f"{label}: a refused {status} changed what is stored"
    return response


def _pictures_render(svc: FuzzService, created: dict[str, Any]) -> None:
    """The pages' pictures of a stored object: every one is a 200 PNG."""
    sup = svc.headers("supervisor")
    oid = created["id"]
    names = ["preview", "features"] + (["depth"] if "depth" in created["media"] else [])
    names += ["top", "side", "front"] if "points" in created["media"] else []
    for name in names:
        r = svc.client.get(f"/api/v1/objects/{oid}/views/{name}.png", headers=sup)
        assert r.status_code == 200, (name, r.status_code, r.text[:300])
    for name in created["media"]:
        r = svc.client.get(f"/api/v1/objects/{oid}/media/{name}", headers=sup)
        assert r.status_code == 200, (name, r.status_code, r.text[:300])


@settings(FUZZ, max_examples=150)
@given(body=objects())
def test_shaped_objects(fuzz_service: FuzzService, body: dict[str, Any]) -> None:
    svc = fuzz_service
    r = _check_refusal(
        svc,
        "POST /api/v1/objects",
        lambda: svc.client.post("/api/v1/objects", json=body, headers=svc.headers("robot")),
    )
    if r.status_code == 201 and max(_magnitudes(body)) < 1e30:
        _pictures_render(svc, r.json())
    TALLY.finished.add("shaped POST /api/v1/objects")


@settings(FUZZ, max_examples=40)
@given(batch=BATCHES)
def test_shaped_batches(fuzz_service: FuzzService, batch: list[dict[str, Any]]) -> None:
    svc = fuzz_service
    _check_refusal(
        svc,
        "POST /api/v1/objects/batch",
        lambda: svc.client.post(
            "/api/v1/objects/batch", json={"objects": batch}, headers=svc.headers("robot")
        ),
    )
    TALLY.finished.add("shaped POST /api/v1/objects/batch")


def _magnitudes(body: dict[str, Any]) -> list[float]:
    values = [abs(x) for x in body.get("features", [])]
    values += [abs(x) for row in body.get("points", []) for x in row]
    return values or [0.0]


def _canon(snapshot: dict[str, Any]) -> dict[str, Any]:
    """A writer snapshot with the stored similarities as exact bit patterns (NaN == NaN)."""
    return {**snapshot, "stored": [float(d).hex() for d in snapshot["stored"]]}


def test_the_live_graph_is_what_the_store_reloads(fuzz_service: FuzzService) -> None:
    """After thousands of refusals, the writer's in-memory graphs are exactly the stored ones.

    A refused request that left a vertex, a label or an open query behind in memory (but
    rolled back in the store) would surface here, where the snapshots only see the store.
    """
    live = fuzz_service.state.writer
    assert live.backlog == 0
    fresh = Writer(fuzz_service.state.repo, fuzz_service.settings)
    fresh.load()
    assert sorted(fresh.stream_names()) == sorted(live.stream_names())
    for stream in live.stream_names():
        assert _canon(fresh.snapshot(stream)) == _canon(live.snapshot(stream)), stream


def test_the_run_generated_enough_requests() -> None:
    """At least 2,000 generated requests when every operation ran in both modes."""
    expected = {f"{tag} {label}" for tag in ("signed-in", "anonymous") for label in OPERATIONS}
    expected |= {"shaped POST /api/v1/objects", "shaped POST /api/v1/objects/batch"}
    if not expected <= TALLY.finished:
        pytest.skip(f"a partial run: {len(expected - TALLY.finished)} operation runs missing")
    assert TALLY.total >= 2000, TALLY.requests


def test_the_checks_are_not_vacuous(fuzz_service: FuzzService) -> None:
    """The harness itself: a non-conforming 2xx fails, a 5xx fails, the snapshot sees writes."""
    svc = fuzz_service
    case = SCHEMA["/api/v1/stats"]["GET"].Case()

    def answer(status: int, body: Any) -> schemathesis.Response:
        return schemathesis.Response(
            status_code=status,
            headers={"content-type": ["application/json"]},
            content=json.dumps(body).encode(),
            request=requests.Request("GET", f"{BASE_URL}/api/v1/stats").prepare(),
            elapsed=0.001,
            verify=True,
        )

    with pytest.raises(FailureGroup, match="Response violates schema"):
        case.validate_response(answer(200, {"objects": "many"}), checks=CHECKS)
    with pytest.raises(FailureGroup, match="Server error"):
        case.validate_response(answer(500, {"detail": "boom"}), checks=CHECKS)
    before = svc.snapshot()
    r = svc.client.post(
        "/api/v1/objects", json={"features": [1.0] * 8}, headers=svc.headers("robot")
    )
    assert r.status_code == 201, r.text
    assert svc.snapshot() != before


# ---------------------------------------------------------------------- targeted cases


def _proc_status_mb(field: str) -> float | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(f"{field}:"):
                return int(line.split()[1]) / 1024
    except (OSError, ValueError):
        pass
    return None


class PeakMemory:
    """How far this process's resident memory (the service runs in it) rose during a block.

    On Linux the peak (VmHWM) is reset by writing 5 to /proc/self/clear_refs, so the rise
    is measured from the block's start; elsewhere from the run's peak so far (ru_maxrss),
    which can only hide a rise, never invent one.
    """

    def __enter__(self) -> PeakMemory:
        try:
            Path("/proc/self/clear_refs").write_text("5")
            self.start = _proc_status_mb("VmRSS")
        except OSError:
            self.start = None
        if self.start is None:
            self.start = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        return self

    def __exit__(self, *exc: object) -> None:
        peak = _proc_status_mb("VmHWM")
        if peak is None:
            peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        assert self.start is not None
        self.rise_mb = peak - self.start


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    crc = zlib.crc32(kind + data) & 0xFFFFFFFF
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", crc)


def bomb_png(width: int, height: int, bit_depth: int, colour_type: int) -> bytes:
    """A PNG whose header claims ``width`` × ``height`` on a few KB of zlib'd zeros."""
    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, colour_type, 0, 0, 0)
    idat = zlib.compress(b"\x00" * (4 << 20), 9)  # 4 MiB of zero rows in ~4 KB
    return (
        b"\x89PNG\r\n\x1a\n"
        + _png_chunk(b"IHDR", ihdr)
        + _png_chunk(b"IDAT", idat)
        + _png_chunk(b"IEND", b"")
    )


def _png(array: Any) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(array).save(buf, format="PNG")
    return buf.getvalue()


def _b64(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def _detail(r: httpx.Response) -> str:
    return json.dumps(r.json()["detail"], ensure_ascii=False).lower()


@pytest.fixture(scope="module")
def limits_service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[FuzzService]:
    """A service with the real HMP workers and small limits (8 MiB bodies, 50 points)."""
    with pytest.MonkeyPatch.context() as mp:
        for name in [n for n in os.environ if n.startswith("OSCL_")]:
            mp.delenv(name)
        mp.setattr(security, "_hasher", PasswordHasher(time_cost=1, memory_cost=64, parallelism=1))
        settings_ = Settings(
            data_dir=Path(tmp_path_factory.mktemp("limits")),
            **{**SERVICE_SETTINGS, "max_points": 50, "max_body_bytes": 8 * 2**20},
        )
        with TestClient(create_app(settings_)) as client:
            state: ServiceState = client.app.state.oscl  # type: ignore[attr-defined]
            svc = FuzzService(client, settings_, state.features)  # type: ignore[arg-type]
            seed(svc)
            yield svc


@pytest.fixture
def unchanged(limits_service: FuzzService) -> Iterator[FuzzService]:
    """The limits service, checked to be unchanged by the test."""
    before = limits_service.snapshot()
    yield limits_service
    assert limits_service.snapshot() == before, "a refused request changed what is stored"


NESTED = 10_000
LISTS = "[" * NESTED + "]" * NESTED
OBJECTS = '{"a":' * NESTED + "1" + "}" * NESTED


@pytest.mark.parametrize(
    ("role", "path", "body"),
    [
        # Parsed by pydantic's JSON reader (the objects routes read the raw body).
        ("robot", "/api/v1/objects", '{"features": ' + "[" * NESTED + "1.0" + "]" * NESTED + "}"),
        ("robot", "/api/v1/objects", '{"source_ref": ' + OBJECTS + "}"),
        ("robot", "/api/v1/objects/batch", '{"objects": ' + LISTS + "}"),
        # Parsed by FastAPI (json.loads: a RecursionError, which FastAPI answers with a 400).
        ("supervisor", "/api/v1/queries/1/answer", '{"label": ' + LISTS + "}"),
        ("supervisor", "/api/v1/objects/1/label", LISTS),
        ("admin", "/api/v1/users", '{"name": ' + LISTS + "}"),
        ("admin", "/api/v1/keys", LISTS),
    ],
    ids=["features", "source_ref", "batch", "answer", "label", "users", "keys"],
)
def test_deeply_nested_json_is_refused(
    unchanged: FuzzService, role: str, path: str, body: str
) -> None:
    svc = unchanged
    r = svc.client.post(
        path,
        content=body.encode(),
        headers={**svc.headers(role), "Content-Type": "application/json"},
    )
    # A small route's body (an answer, a label, an account, a key) over its 16 KiB cap: 413.
    assert r.status_code in (400, 413, 422), (r.status_code, r.text[:300])
    assert r.json()["detail"]


@pytest.mark.parametrize(
    ("role", "method", "path"),
    [
        ("supervisor", "GET", "/api/v1/objects/{big}"),
        ("supervisor", "GET", "/api/v1/objects/1/cluster?after={big}"),
        ("supervisor", "GET", "/api/v1/objects?after={big}"),
        ("supervisor", "GET", "/api/v1/objects/{big}/media/rgb"),
        ("supervisor", "GET", "/api/v1/objects/{big}/views/preview.png"),
        ("supervisor", "DELETE", "/api/v1/objects/{big}/label"),
        ("supervisor", "GET", "/api/v1/queries/{big}"),
        ("supervisor", "GET", "/api/v1/queries?offset={big}"),
        ("supervisor", "GET", "/api/v1/queries/{big}/card"),
        ("supervisor", "DELETE", "/api/v1/queries/{big}/lease"),
        ("supervisor", "GET", "/api/v1/clusters/{big}"),
        ("supervisor", "GET", "/api/v1/clusters?offset={big}"),
        ("admin", "POST", "/api/v1/users/{big}/disable"),
        ("admin", "DELETE", "/api/v1/keys/{big}"),
    ],
)
@pytest.mark.parametrize("big", [2**63, -(2**63) - 1, 10**30])
def test_ids_beyond_64_bits_are_refused(
    unchanged: FuzzService, role: str, method: str, path: str, big: int
) -> None:
    """Found by the fuzzer: SQLite cannot bind them (an OverflowError, a 500) before the fix."""
    svc = unchanged
    r = svc.client.request(method, path.format(big=big), headers=svc.headers(role))
    if big < 0 and "=" in path:  # a negative cursor is refused by its own minimum (0)
        assert r.status_code == 422, r.text
        return
    assert r.status_code == 422, (r.status_code, r.text[:300])
    assert "9223372036854775807" in r.text or "-9223372036854775808" in r.text, r.text


@pytest.mark.parametrize(
    ("role", "query", "closed"),
    [
        (None, "?after=0", 1008),  # no credentials
        ("supervisor", f"?after={2**63}", 1008),  # beyond 64 bits: refused, not a crash
        ("supervisor", "?after=-1", 1008),
        ("supervisor", "?after=abc", 1008),
        ("supervisor", "?after=0&stream=%00%FF", 1008),  # not a stream name (NUL)
        ("supervisor", "?after=0&stream=nowhere", None),  # an unknown stream: nothing to replay
        ("supervisor", f"?after={2**63 - 1}", None),
    ],
)
def test_event_socket_parameters(
    unchanged: FuzzService, role: str | None, query: str, closed: int | None
) -> None:
    """``WS /api/v1/events`` is not in the OpenAPI document; its inputs are checked here."""
    svc = unchanged
    url = f"/api/v1/events{query}"
    if closed is not None:
        with (
            pytest.raises(WebSocketDisconnect) as info,
            svc.client.websocket_connect(url, headers=svc.headers(role)),
        ):
            pass  # pragma: no cover - the server closes before accepting
        assert info.value.code == closed
        return
    with svc.client.websocket_connect(url, headers=svc.headers(role)) as ws:
        assert ws.receive_json()["type"] == "ready"


# Every string a client sends, with a control character in it.
CONTROL = ["\x00", "\x01", "\x1b[31m", "\x7f", "\x85", "\u009f"]
STRING_FIELDS = [
    ("robot", "/api/v1/objects", lambda bad: {"features": [0.0] * 8, "source_ref": bad}),
    ("robot", "/api/v1/objects", lambda bad: {"features": [0.0] * 8, "ground_truth": bad}),
    ("robot", "/api/v1/objects", lambda bad: {"features": [0.0] * 8, "stream": bad}),
    (
        "robot",
        "/api/v1/objects/batch",
        lambda bad: {"objects": [{"features": [0.0] * 8, "source_ref": bad}]},
    ),
    ("supervisor", "/api/v1/queries/1/answer", lambda bad: {"label": f"mug{bad}"}),
    ("supervisor", "/api/v1/objects/1/label", lambda bad: {"label": f"{bad}mug"}),
    (
        "admin",
        "/api/v1/users",
        lambda bad: {"name": f"n{bad}", "role": "supervisor", "password": "a long password"},
    ),
    (
        "admin",
        "/api/v1/users",
        lambda bad: {"name": "nul", "role": "supervisor", "password": f"a long {bad} password"},
    ),
    ("admin", "/api/v1/keys", lambda bad: {"name": f"k{bad}"}),
]


@pytest.mark.parametrize("bad", CONTROL, ids=[repr(c) for c in CONTROL])
@pytest.mark.parametrize(("role", "path", "body"), STRING_FIELDS)
def test_control_characters_in_strings_are_refused(
    unchanged: FuzzService, role: str, path: str, body: Any, bad: str
) -> None:
    """A NUL failed a whole group commit on PostgreSQL; none is stored, on either store."""
    svc = unchanged
    r = svc.client.post(path, json=body(bad), headers=svc.headers(role))
    assert r.status_code == 422, (r.status_code, r.text[:300])


@pytest.mark.parametrize("bad", ["%00", "%01", "%7F", "%C2%85"])
@pytest.mark.parametrize(
    ("method", "path"),
    [
        ("GET", "/api/v1/objects?stream={}"),
        ("GET", "/api/v1/queries?stream={}"),
        ("POST", "/api/v1/queries/next?stream={}"),
        ("GET", "/api/v1/labels?stream={}"),
        ("GET", "/api/v1/clusters?stream={}"),
        ("GET", "/api/v1/objects/1/media/rgb{}"),
    ],
)
def test_control_characters_in_parameters_are_refused(
    unchanged: FuzzService, method: str, path: str, bad: str
) -> None:
    svc = unchanged
    r = svc.client.request(method, path.format(bad), headers=svc.headers("supervisor"))
    assert r.status_code == 422, (r.status_code, r.text[:300])


@pytest.mark.parametrize("bad", ["\x00", "\x1f"])
def test_control_characters_in_a_sign_in_are_refused(unchanged: FuzzService, bad: str) -> None:
    svc = unchanged
    for form in ({"username": f"sup{bad}", "password": "x"}, {"username": "sup", "password": bad}):
        r = svc.client.post("/api/v1/auth/token", data=form)
        assert r.status_code == 422, (r.status_code, r.text[:300])


def _oversized(head: bytes, item: bytes, tail: bytes, total: int = 60 * 2**20) -> Iterator[bytes]:
    block = item * (65_536 // len(item))
    yield head
    for _ in range(total // len(block)):
        yield block
    yield tail


@pytest.mark.parametrize(
    ("path", "head", "item", "tail"),
    [
        ("/api/v1/objects", b'{"features": [', b"0,", b"0]}"),
        ("/api/v1/objects", b'{"features": [', b"[],", b"[]]}"),
        ("/api/v1/objects", b'{"points": [', b"[0.5,0.5,0.5],", b"[0.5,0.5,0.5]]}"),
        ("/api/v1/objects", b'{"source_ref": "a", "points": [[', b"1,", b"1]]}"),
        ("/api/v1/objects/batch", b'{"objects": [', b"{},", b"{}]}"),
        ("/api/v1/objects/batch", b'{"objects": [{"features": [', b"0,", b"0]}]}"),
    ],
    ids=["features", "empty-lists", "points", "one-row", "tiny-objects", "batch-features"],
)
def test_oversized_arrays_are_refused_before_they_are_parsed(
    unchanged: FuzzService, path: str, head: bytes, item: bytes, tail: bytes
) -> None:
    """60 MiB of one long list (within the 64 MiB of a default body): a 413 after a few MiB."""
    svc = unchanged
    headers = [(b"content-type", b"application/json"), (b"x-api-key", svc.robot_key.encode())]
    with PeakMemory() as memory:
        out = _raw_asgi(svc, path, headers, _oversized(head, item, tail))
    assert out["status"] == 413, out
    assert b"the limit is" in out["body"]
    assert out["read"] < 4 * 2**20, f"read {out['read'] / 2**20:.1f} MiB"
    assert memory.rise_mb < 100, f"+{memory.rise_mb:.0f} MB"


def test_a_5_mb_source_ref_is_refused(unchanged: FuzzService) -> None:
    svc = unchanged
    r = svc.client.post(
        "/api/v1/objects",
        json={"features": [0.0] * 8, "source_ref": "x" * (5 * 2**20)},
        headers=svc.headers("robot"),
    )
    assert r.status_code == 422, (r.status_code, r.text[:300])
    assert "source_ref" in _detail(r)
    assert len(r.content) < 10_000, "the refusal echoes the 5 MB input back"


@pytest.mark.parametrize("which", ["rgb", "depth", "mask"])
def test_a_decompression_bomb_png_is_refused_from_its_header(
    unchanged: FuzzService, which: str
) -> None:
    svc = unchanged
    rgb = _png(np.zeros((8, 8, 3), np.uint8))
    depth = _png(np.full((8, 8), 1000, np.uint16))
    bombs = {
        "rgb": bomb_png(20_000, 20_000, 8, 2),  # 8-bit RGB: 1.2 GB decoded
        "depth": bomb_png(20_000, 20_000, 16, 0),  # 16-bit grey: 800 MB decoded
        "mask": bomb_png(20_000, 20_000, 8, 0),
    }
    assert len(bombs[which]) < 16_000
    body: dict[str, Any] = {"rgb": _b64(rgb), "depth": _b64(depth), "stream": "bomb"}
    body[which] = _b64(bombs[which])
    with PeakMemory() as memory:
        r = svc.client.post("/api/v1/objects", json=body, headers=svc.headers("robot"))
    assert r.status_code in (413, 422), (r.status_code, r.text[:300])
    assert "20000" in _detail(r), r.text
    assert "max_pixels" in _detail(r), r.text
    assert memory.rise_mb < 200, f"the image was allocated: +{memory.rise_mb:.0f} MB"


def _raw_asgi(svc: FuzzService, path: str, headers: list[tuple[bytes, bytes]], chunks: Any) -> Any:
    """Call the app directly (on the TestClient's event loop) with a streamed body."""
    app = svc.client.app
    sent: dict[str, Any] = {"status": None, "body": b"", "read": 0}

    async def call() -> None:
        it = iter(chunks)

        async def receive() -> MutableMapping[str, Any]:
            try:
                chunk = next(it)
            except StopIteration:
                return {"type": "http.request", "body": b"", "more_body": False}
            sent["read"] += len(chunk)
            return {"type": "http.request", "body": chunk, "more_body": True}

        async def send(message: MutableMapping[str, Any]) -> None:
            if message["type"] == "http.response.start":
                sent["status"] = message["status"]
            elif message["type"] == "http.response.body":
                sent["body"] += message.get("body", b"")

        scope = {
            "type": "http",
            "asgi": {"version": "3.0"},
            "http_version": "1.1",
            "method": "POST",
            "scheme": "http",
            "path": path,
            "raw_path": path.encode(),
            "root_path": "",
            "query_string": b"",
            "headers": [(b"host", b"testserver"), *headers],
            "client": ("testclient", 50000),
            "server": ("testserver", 80),
            "state": {},
        }
        await app(scope, receive, send)

    svc.client.portal.call(call)  # type: ignore[union-attr]
    return sent


def _ten_million_points() -> Iterator[bytes]:
    row = b"[0.5,0.5,0.5],"
    block = row * 65_536
    yield b'{"points": ['
    for _ in range(10_000_000 // 65_536):
        yield block
    yield row * (10_000_000 % 65_536 - 1) + b"[0.5,0.5,0.5]]}"


@pytest.mark.slow
def test_ten_million_points_are_refused_while_streaming(unchanged: FuzzService) -> None:
    """No Content-Length: the body limit counts what arrives and stops reading at 8 MiB."""
    svc = unchanged
    key = svc.robot_key.encode()
    with PeakMemory() as memory:
        out = _raw_asgi(
            svc,
            "/api/v1/objects",
            [(b"content-type", b"application/json"), (b"x-api-key", key)],
            _ten_million_points(),
        )
    assert out["status"] == 413, out
    assert b"limit" in out["body"]
    assert out["read"] <= svc.settings.max_body_bytes + 2**20, "read on past the limit"
    assert memory.rise_mb < 200, f"+{memory.rise_mb:.0f} MB"


def test_ten_million_points_are_refused_from_content_length(unchanged: FuzzService) -> None:
    """A declared Content-Length over the limit is refused before a byte is read."""
    svc = unchanged
    size = 10_000_000 * len(b"[0.5,0.5,0.5],") + 12
    out = _raw_asgi(
        svc,
        "/api/v1/objects",
        [
            (b"content-type", b"application/json"),
            (b"x-api-key", svc.robot_key.encode()),
            (b"content-length", str(size).encode()),
        ],
        _ten_million_points(),
    )
    assert out["status"] == 413, out
    assert out["read"] == 0


def test_points_over_the_row_limit_are_refused(unchanged: FuzzService) -> None:
    svc = unchanged
    pts = [[1.0, 2.0, 3.0]] * 51
    r = svc.client.post("/api/v1/objects", json={"points": pts}, headers=svc.headers("robot"))
    assert r.status_code == 413, (r.status_code, r.text[:300])
    assert "50" in _detail(r)


def _post_points(svc: FuzzService, points: list[list[float]]) -> httpx.Response:
    r: httpx.Response = svc.client.post(
        "/api/v1/objects", json={"points": points, "stream": "lidar"}, headers=svc.headers("robot")
    )
    return r


def _render_all(svc: FuzzService, object_id: int) -> None:
    """What the pages ask for about a point cloud: every picture of it, its cluster."""
    sup = svc.headers("supervisor")
    for view in ("top", "side", "front", "preview", "features"):
        got = svc.client.get(f"/api/v1/objects/{object_id}/views/{view}.png", headers=sup)
        assert got.status_code == 200, (view, got.status_code, got.text[:300])
        assert got.headers["content-type"] == "image/png"


@pytest.mark.slow
@pytest.mark.parametrize(
    ("points", "status"),
    [
        ([[0.0, 0.0, 0.0]], 422),  # at the sensor origin: no direction
        ([[1e-320, 0.0, 0.0]], 422),  # a float64 subnormal: 0 in float32
        ([[1e39, 0.0, 0.0]], 422),  # finite in JSON, infinite in float32
        ([[1.0, 2.0, 3.0], [1.5, 2.0, 3.0], [1.0, 2.5, 3.5, 0.5]], 422),  # ragged rows
        ([[1.0, 2.0, 3.0], [1.5, 2.0, 3.0], [1.0, 2.5, 3.5]], 201),
        ([[3.0e38, 3.0e38, 3.0e38], [-3.0e38, 1.0, 1.0]], 201),  # near float32's largest
    ],
)
def test_point_clouds_through_the_real_workers(
    limits_service: FuzzService, points: list[list[float]], status: int
) -> None:
    svc = limits_service
    before = svc.snapshot()
    r = _post_points(svc, points)
    assert r.status_code == status, (r.status_code, r.text[:300])
    if status >= 400:
        assert r.json()["detail"]
        assert svc.snapshot() == before
    elif max(abs(x) for p in points for x in p) < 1e30:
        _render_all(svc, r.json()["id"])


@pytest.mark.slow
def test_a_cloud_spanning_float32s_range_renders(limits_service: FuzzService) -> None:
    svc = limits_service
    r = _post_points(svc, [[3.0e38, 3.0e38, 3.0e38], [-3.0e38, 1.0, 1.0]])
    assert r.status_code == 201, r.text
    _render_all(svc, r.json()["id"])

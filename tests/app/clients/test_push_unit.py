"""``app.push``: the payloads a robot's push sends, checked against an in-memory server.

Every test drives :func:`push_dataset` through an ``httpx.MockTransport`` whose
handler plays the server's side of the HTTP contract, so no server runs here.
"""

from __future__ import annotations

import argparse
import ast
import base64
import json
import socket
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from PIL import Image

from app import push
from app.push import PushError, PushSummary, format_summary, iter_payloads, push_dataset, transport
from app.push import cli as push_cli
from oscl_core.exceptions import InvalidInputError, MalformedFileError
from oscl_core.readers import iter_kitti_crops, read_rgbd_arrays
from tests.conftest import REPO

KITTI_CROPS = (
    REPO.parent / "shared" / "data" / "kitti_raw_2011_09_26_drive_0001" / "derived_object_crops"
)
URL = "http://oscl.test"
KEY = "robot-key"


class FakeServer:
    """The robot-facing half of the contract: stores objects, answers ObjectPublic.

    Every third object is a center that raises a query; the others are
    satellites whose label is already propagated.
    """

    def __init__(
        self, fail: Callable[[int, httpx.Request], httpx.Response | None] | None = None
    ) -> None:
        self.fail = fail
        self.requests: list[httpx.Request] = []
        self.stored: list[dict[str, Any]] = []

    def _public(self, obj: dict[str, Any]) -> dict[str, Any]:
        i = len(self.stored)
        self.stored.append(obj)
        center = i % 3 == 0
        return {
            "id": i + 1,
            "stream": obj.get("stream", "default"),
            "vertex": i,
            "role": "center" if center else "satellite",
            "cluster": 3 * (i // 3) + 1,
            "label": None if center else "mug",
            "label_source": "pending" if center else "propagated",
            "suggested": None,
            "query_id": i // 3 + 1 if center else None,
            "source_ref": obj.get("source_ref"),
            "created_at": "2026-01-01T00:00:00Z",
        }

    def __call__(self, request: httpx.Request) -> httpx.Response:
        self.requests.append(request)
        assert request.headers["X-API-Key"] == KEY
        assert request.headers["Content-Type"] == "application/json"
        if self.fail is not None:
            refusal = self.fail(len(self.requests), request)
            if refusal is not None:
                return refusal
        body = json.loads(request.content)
        if request.url.path == "/api/v1/objects":
            return httpx.Response(201, json=self._public(body))
        assert request.url.path == "/api/v1/objects/batch"
        assert set(body) == {"objects"}
        assert 1 <= len(body["objects"]) <= 256
        data = [self._public(o) for o in body["objects"]]
        return httpx.Response(201, json={"data": data, "count": len(data)})

    def bodies(self) -> list[Any]:
        return [json.loads(r.content) for r in self.requests]


def _push(server: FakeServer, path: Path, **kwargs: Any) -> PushSummary:
    kwargs.setdefault("progress", False)
    return push_dataset(URL, KEY, path, transport=httpx.MockTransport(server), **kwargs)


@pytest.fixture
def npz(tmp_path: Path) -> Path:
    rng = np.random.default_rng(3)
    path = tmp_path / "stream.npz"
    np.savez(path, X=rng.normal(size=(10, 5)), y=np.array([f"c{k % 4}" for k in range(10)]))
    return path


def _stream(path: Path) -> tuple[np.ndarray, np.ndarray]:
    with np.load(path) as z:
        return z["X"], z["y"]


# --------------------------------------------------------------------------- features


def test_npz_one_at_a_time_posts_features_in_order(npz: Path) -> None:
    server = FakeServer()
    summary = _push(server, npz, batch=1, stream="lab")
    X, y = _stream(npz)
    assert [r.url.path for r in server.requests] == ["/api/v1/objects"] * 10
    for k, body in enumerate(server.bodies()):
        assert set(body) == {"features", "stream", "ground_truth"}
        assert body["stream"] == "lab"
        assert body["ground_truth"] == y[k]
        # float64 vectors go out at full precision: JSON round-trips them exactly.
        np.testing.assert_array_equal(np.array(body["features"]), X[k])
    assert (summary.sent, summary.requests, summary.retries) == (10, 10, 0)
    assert (summary.centers, summary.queries, summary.labelled) == (4, 4, 6)
    assert (summary.kind, summary.stream) == ("features", "lab")


def test_batches_split_the_stream_and_keep_its_order(npz: Path) -> None:
    server = FakeServer()
    summary = _push(server, npz, batch=4)
    assert [r.url.path for r in server.requests] == ["/api/v1/objects/batch"] * 3
    sizes = [len(b["objects"]) for b in server.bodies()]
    assert sizes == [4, 4, 2]
    X, y = _stream(npz)
    sent = np.array([o["features"] for o in server.stored])
    np.testing.assert_array_equal(sent, X)
    assert [o["ground_truth"] for o in server.stored] == list(y)
    assert (summary.sent, summary.requests, summary.centers, summary.labelled) == (10, 3, 4, 6)


def test_limit_stops_the_stream(npz: Path) -> None:
    server = FakeServer()
    summary = _push(server, npz, batch=4, limit=5)
    assert [len(b["objects"]) for b in server.bodies()] == [4, 1]
    assert summary.sent == 5
    kind, total, payloads = iter_payloads(npz, limit=5)
    assert (kind, total, len(list(payloads))) == ("features", 5, 5)


def test_float32_vectors_round_trip_exactly(tmp_path: Path) -> None:
    X = np.random.default_rng(0).random((3, 7), dtype=np.float32)
    path = tmp_path / "f32.npz"
    np.savez(path, X=X, y=np.array([1, 2, 3]))
    server = FakeServer()
    _push(server, path, batch=2)
    sent = np.array([o["features"] for o in server.stored], dtype=np.float32)
    np.testing.assert_array_equal(sent, X)
    assert [o["ground_truth"] for o in server.stored] == ["1", "2", "3"]


def test_npz_source_column_becomes_source_ref(tmp_path: Path) -> None:
    path = tmp_path / "features.npz"
    sources = np.array(["/data/mug/mug_1/mug_1_1_1_crop.png", "/data/mug/mug_1/mug_1_1_2_crop.png"])
    np.savez(path, X=np.ones((2, 3)), y=np.array(["mug", "mug"]), source=sources)
    server = FakeServer()
    _push(server, path, batch=1)
    assert [o["source_ref"] for o in server.stored] == ["mug_1_1_1_crop.png", "mug_1_1_2_crop.png"]


# --------------------------------------------------------------------------- retries and errors


def test_503_is_retried_with_backoff_then_succeeds(npz: Path) -> None:
    def fail(n: int, request: httpx.Request) -> httpx.Response | None:
        if n in (2, 3):  # the second batch meets a busy store twice
            return httpx.Response(503, json={"detail": "store unavailable"})
        return None

    server = FakeServer(fail)
    waits: list[float] = []
    said: list[str] = []
    summary = _push(server, npz, batch=4, sleep=waits.append, notice=said.append)
    assert waits == [0.5, 1.0]
    n = len(transport._BACKOFF_S)
    assert said == [
        f"server at {URL} answered 503, retrying in 0.5 s (1/{n})",
        f"server at {URL} answered 503, retrying in 1 s (2/{n})",
    ]
    assert summary.retries == 2
    assert summary.sent == 10
    assert len(server.stored) == 10  # nothing stored twice
    bodies = server.bodies()
    assert bodies[1] == bodies[2] == bodies[3]


def test_retry_after_header_is_honoured(npz: Path) -> None:
    def fail(n: int, request: httpx.Request) -> httpx.Response | None:
        return httpx.Response(503, headers={"Retry-After": "3"}) if n == 1 else None

    waits: list[float] = []
    _push(FakeServer(fail), npz, batch=16, sleep=waits.append)
    assert waits == [3.0]


def test_a_store_that_stays_down_stops_the_push(npz: Path) -> None:
    def fail(n: int, request: httpx.Request) -> httpx.Response | None:
        return httpx.Response(503, json={"detail": "store unavailable"}) if n > 1 else None

    waits: list[float] = []
    with pytest.raises(PushError, match="store unavailable") as info:
        _push(FakeServer(fail), npz, batch=4, sleep=waits.append)
    assert info.value.status == 503
    assert info.value.acknowledged == 4
    assert len(waits) == len(transport._BACKOFF_S)


def test_connection_errors_are_retried_then_reported(npz: Path) -> None:
    calls = []

    def refuse(request: httpx.Request) -> httpx.Response:
        calls.append(request)
        raise httpx.ConnectError("connection refused", request=request)

    waits: list[float] = []
    said: list[str] = []
    with pytest.raises(PushError, match=r"cannot reach the server at http://oscl\.test") as info:
        push_dataset(
            URL,
            KEY,
            npz,
            progress=False,
            transport=httpx.MockTransport(refuse),
            sleep=waits.append,
            notice=said.append,
        )
    assert len(calls) == len(transport._BACKOFF_S) + 1
    assert waits == list(transport._BACKOFF_S)
    # Every wait is announced as it starts: what failed, how long, which try of how many.
    n = len(transport._BACKOFF_S)
    assert said == [
        f"server not reachable at {URL} (connection refused), retrying in {w:g} s ({k}/{n})"
        for k, w in enumerate(transport._BACKOFF_S, start=1)
    ]
    assert f"gave up after {n + 1} tries at object 0 ({sum(waits):.0f} s of retries)" in str(
        info.value
    )


def test_a_read_timeout_is_not_retried(npz: Path) -> None:
    calls = []

    def slow(request: httpx.Request) -> httpx.Response:
        calls.append(request)
        raise httpx.ReadTimeout("timed out", request=request)

    with pytest.raises(PushError, match="may or may not be stored"):
        push_dataset(
            URL, KEY, npz, progress=False, transport=httpx.MockTransport(slow), sleep=lambda s: None
        )
    assert len(calls) == 1  # posting again could store the batch twice


def test_422_in_a_batch_names_the_object(npz: Path) -> None:
    def fail(n: int, request: httpx.Request) -> httpx.Response | None:
        if n == 2:
            detail = [
                {"loc": ["body", "objects", 2, "features"], "msg": "must be finite", "type": "x"}
            ]
            return httpx.Response(422, json={"detail": detail})
        return None

    server = FakeServer(fail)
    with pytest.raises(PushError) as info:
        _push(server, npz, batch=4, sleep=lambda s: None)
    message = str(info.value)
    assert "object 6" in message  # index 2 of the batch that starts at object 4
    assert "must be finite" in message
    assert "422" in message
    assert info.value.acknowledged == 4
    assert info.value.status == 422
    assert len(server.requests) == 2  # stopped: the rest of the stream was not sent


def test_422_with_a_plain_message_names_the_object(npz: Path) -> None:
    def fail(n: int, request: httpx.Request) -> httpx.Response | None:
        detail = "objects[1]: features has 5 dimensions, the stream has 2000"
        return httpx.Response(422, json={"detail": detail}) if n == 1 else None

    with pytest.raises(PushError, match=r"refused object 1 \(422: objects\[1\]: features has 5"):
        _push(FakeServer(fail), npz, batch=4)


def test_401_reports_a_rejected_key(npz: Path) -> None:
    def fail(n: int, request: httpx.Request) -> httpx.Response | None:
        return httpx.Response(401, json={"detail": "invalid API key"})

    with pytest.raises(PushError, match=r"rejected the API key \(401: invalid API key\)") as info:
        _push(FakeServer(fail), npz)
    assert info.value.status == 401


def test_bad_arguments_are_refused_before_any_request(npz: Path) -> None:
    server = FakeServer()
    with pytest.raises(InvalidInputError, match="batch"):
        _push(server, npz, batch=257)
    with pytest.raises(InvalidInputError, match="limit"):
        _push(server, npz, limit=0)
    with pytest.raises(InvalidInputError, match="no such file"):
        _push(server, npz.with_name("missing.npz"))
    with pytest.raises(InvalidInputError, match="neither a KITTI crop folder"):
        _push(server, npz.parent)
    assert server.requests == []


# --------------------------------------------------------------------------- KITTI crops


def test_kitti_crops_become_points_payloads() -> None:
    if not (KITTI_CROPS / "index.csv").exists():
        pytest.skip(f"the KITTI drive-0001 crops are not at {KITTI_CROPS} (shared/ is absent)")
    server = FakeServer()
    summary = _push(server, KITTI_CROPS, batch=2, limit=3)
    assert summary.kind == "lidar"
    assert summary.sent == 3
    crops = [c for _, c in zip(range(3), iter_kitti_crops(KITTI_CROPS), strict=False)]
    assert len(server.stored) == 3
    for crop, body in zip(crops, server.stored, strict=True):
        assert set(body) == {"points_f32", "point_fields", "stream", "ground_truth", "source_ref"}
        assert body["point_fields"] == 4
        raw = base64.b64decode(body["points_f32"])
        points = np.frombuffer(raw, dtype="<f4").reshape(-1, 4)
        np.testing.assert_array_equal(points, crop.points)  # exact
        assert body["ground_truth"] == crop.label
        assert body["source_ref"] == f"{crop.frame}/{crop.track_id}"


def test_kitti_refusal_names_the_source_ref() -> None:
    if not (KITTI_CROPS / "index.csv").exists():
        pytest.skip(f"the KITTI drive-0001 crops are not at {KITTI_CROPS} (shared/ is absent)")

    def fail(n: int, request: httpx.Request) -> httpx.Response | None:
        return httpx.Response(422, json={"detail": "too few points"}) if n == 2 else None

    second = next(c for k, c in enumerate(iter_kitti_crops(KITTI_CROPS)) if k == 1)
    ref = f"{second.frame}/{second.track_id}"
    with pytest.raises(PushError, match=rf"object 1 \(source_ref '{ref}'\)"):
        _push(FakeServer(fail), KITTI_CROPS, batch=1, limit=3)


# --------------------------------------------------------------------------- RGB-D crops


def _write_crop(folder: Path, base: str, seed: int, loc: str | None = "10,20") -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    h, w = 12, 9
    rgb = rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)
    # Depths above 255 and up to 16 bits: an 8-bit encoding would lose them.
    depth = rng.integers(0, 65536, size=(h, w), dtype=np.uint16)
    mask = rng.random((h, w)) > 0.5
    folder.mkdir(parents=True, exist_ok=True)
    Image.fromarray(rgb).save(folder / f"{base}_crop.png")
    Image.fromarray(depth).save(folder / f"{base}_depthcrop.png")  # I;16: 16-bit grey PNG
    Image.fromarray(mask.astype(np.uint8) * 255).save(folder / f"{base}_maskcrop.png")
    if loc is not None:
        (folder / f"{base}_loc.txt").write_text(loc)
    return {"rgb": rgb, "depth": depth, "mask": mask}


def test_rgbd_payload_round_trips(tmp_path: Path) -> None:
    root = tmp_path / "wrgbd"
    first = _write_crop(root / "mug" / "mug_1", "mug_1_1_1", seed=1)
    second = _write_crop(root / "mug" / "mug_1", "mug_1_1_2", seed=2, loc=None)
    third = _write_crop(root / "apple" / "apple_1", "apple_1_1_1", seed=3)
    server = FakeServer()
    summary = _push(server, root, batch=2)
    assert summary.kind == "rgbd"
    assert summary.sent == 3
    # Sorted by class, instance, file: apple before mug.
    expected = [
        (third, "apple", "apple_1_1_1_crop.png"),
        (first, "mug", "mug_1_1_1_crop.png"),
        (second, "mug", "mug_1_1_2_crop.png"),
    ]
    for (arrays, label, name), body in zip(expected, server.stored, strict=True):
        assert body["ground_truth"] == label
        assert body["source_ref"] == name
        assert body["stream"] == "default"
        # The server's own decoder reads back exactly the arrays written.
        crop = read_rgbd_arrays(
            base64.b64decode(body["rgb"]),
            base64.b64decode(body["depth"]),
            base64.b64decode(body["mask"]),
        )
        np.testing.assert_array_equal(crop.rgb, arrays["rgb"])
        np.testing.assert_array_equal(crop.depth, arrays["depth"])
        assert crop.mask is not None
        np.testing.assert_array_equal(crop.mask, arrays["mask"])
    # loc.txt "10,20" is the 1-based column, row: the 0-based (row, col) is (19, 9).
    assert server.stored[0]["loc"] == [19, 9]
    assert server.stored[1]["loc"] == [19, 9]
    assert "loc" not in server.stored[2]
    assert set(server.stored[2]) == {"rgb", "depth", "mask", "stream", "ground_truth", "source_ref"}


def test_a_malformed_crop_stops_the_push_where_it_is(tmp_path: Path) -> None:
    root = tmp_path / "wrgbd"
    _write_crop(root / "mug" / "mug_1", "mug_1_1_1", seed=1)
    _write_crop(root / "mug" / "mug_1", "mug_1_1_2", seed=2)
    bad = root / "mug" / "mug_1" / "mug_1_1_2_depthcrop.png"
    Image.fromarray(np.zeros((12, 9), dtype=np.uint8)).save(bad)  # 8-bit depth
    server = FakeServer()
    with pytest.raises(MalformedFileError, match="16-bit"):
        _push(server, root, batch=1)
    assert len(server.stored) == 1  # the good crop before it was sent, in order


def test_crops_at_any_depth_are_labelled_by_their_file_names(tmp_path: Path) -> None:
    # Not a <class>/<instance>/ tree: crops three and four folders down, one without depth.
    root = tmp_path / "samples"
    apple = _write_crop(root / "a" / "b" / "c", "apple_1_1_1", seed=1)
    phone = _write_crop(root / "x" / "y" / "z" / "w", "cell_phone_1_1_6", seed=2)
    (root / "x" / "y" / "z" / "w" / "cell_phone_1_1_6_depthcrop.png").unlink()
    plate = _write_crop(root / "x" / "y" / "z" / "w", "food_bag_2_1_3", seed=3, loc=None)
    server = FakeServer()
    said: list[str] = []
    summary = _push(server, root, batch=8, notice=said.append)
    assert summary.kind == "rgbd"
    assert summary.sent == 2
    assert [(b["ground_truth"], b["source_ref"]) for b in server.stored] == [
        ("apple", "apple_1_1_1_crop.png"),
        ("food_bag", "food_bag_2_1_3_crop.png"),
    ]
    for arrays, body in zip((apple, plate), server.stored, strict=True):
        crop = read_rgbd_arrays(base64.b64decode(body["rgb"]), base64.b64decode(body["depth"]))
        np.testing.assert_array_equal(crop.depth, arrays["depth"])
    assert phone["depth"].any()  # written, then its depth crop removed
    assert said == [
        f"skipped {root / 'x' / 'y' / 'z' / 'w' / 'cell_phone_1_1_6_crop.png'}: "
        "no cell_phone_1_1_6_depthcrop.png beside it"
    ]


def test_rgb_crops_without_any_depth_are_refused(tmp_path: Path) -> None:
    _write_crop(tmp_path / "p" / "q" / "r", "mug_1_1_1", seed=1)
    (tmp_path / "p" / "q" / "r" / "mug_1_1_1_depthcrop.png").unlink()
    with pytest.raises(InvalidInputError, match=r"1 RGB crop\(s\) .* but none with its depth"):
        _push(FakeServer(), tmp_path)


def test_the_shared_wrgbd_sample_is_pushed_as_shipped(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    # README: `oscl push ../shared/data/wrgbd_samples` (the RGB-only cell phone is skipped).
    sample = KITTI_CROPS.parents[1] / "wrgbd_samples"
    if not sample.is_dir():
        pytest.skip(f"{sample} is not present (shared/data is not beside the repo)")
    server = FakeServer()
    monkeypatch.setenv(push.API_KEY_ENV, KEY)
    real = push.push_dataset
    monkeypatch.setattr(
        push_cli,  # where run_push looks it up
        "push_dataset",
        lambda *a, **k: real(*a, **{**k, "transport": httpx.MockTransport(server)}),
    )
    assert push.run_push(_parse(["--url", URL, "--quiet", str(sample)])) == 0
    out, err = capsys.readouterr()
    assert out.startswith("pushed 1 rgbd objects to stream default")
    assert "oscl push: skipped " in err
    assert "cell_phone_1_1_6_crop.png: no cell_phone_1_1_6_depthcrop.png beside it" in err
    [body] = server.stored
    assert (body["ground_truth"], body["source_ref"]) == ("apple", "apple_1_1_1_crop.png")
    assert body["loc"] == [211, 275]


# --------------------------------------------------------------------------- command line


def _parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="oscl push")
    push.add_push_arguments(parser)
    return parser.parse_args(argv)


def test_arguments_and_defaults() -> None:
    args = _parse(["--url", URL, "data.npz"])
    assert (args.path, args.url, args.api_key, args.stream) == ("data.npz", URL, None, "default")
    assert (args.batch, args.limit, args.timeout, args.quiet) == (32, None, 60.0, False)


def test_run_push_without_a_key_explains(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], npz: Path
) -> None:
    monkeypatch.delenv(push.API_KEY_ENV, raising=False)
    assert push.run_push(_parse(["--url", URL, str(npz)])) == 2
    assert "no API key" in capsys.readouterr().err


def test_run_push_against_an_unreachable_server(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], npz: Path
) -> None:
    monkeypatch.setenv(push.API_KEY_ENV, KEY)
    monkeypatch.setattr(transport, "_BACKOFF_S", (0.0,))
    # A port that was free a moment ago: nothing listens, the connection is refused at once.
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        url = f"http://127.0.0.1:{s.getsockname()[1]}"
    rc = push.run_push(_parse(["--url", url, "--quiet", str(npz)]))
    err = capsys.readouterr().err
    assert rc == 1
    first, last = err.strip().splitlines()
    # The wait is said on stderr while it lasts (not silent), then the one-line error.
    assert first.startswith(f"oscl push: server not reachable at {url} (")
    assert first.endswith("retrying in 0 s (1/1)")
    assert last.startswith(f"oscl push: error: cannot reach the server at {url}")
    assert "gave up after 2 tries at object 0 (0 s of retries)" in last
    assert "Traceback" not in err


def test_format_summary_reads_well() -> None:
    s = PushSummary("lidar", "kitti", 572, 40, 41, 500, 18, 2, 4.0)
    text = format_summary(s)
    assert text.startswith("pushed 572 lidar objects to stream kitti in 18 requests, 2 retried")
    assert "40 centers, 41 label queries, 500 labelled at acknowledgement (87.4%)" in text
    assert s.objects_per_s == 143.0
    assert PushSummary("features", "s", 0, 0, 0, 0, 0, 0, 0.0).objects_per_s == 0.0


# --------------------------------------------------------------------------- layering

SERVER_SIDE = (
    "app.services",
    "app.db",
    "app.api",
    "app.web",
    "app.main",
    "app.cli",
    "fastapi",
    "starlette",
    "uvicorn",
    "sqlalchemy",
    "alembic",
    "jinja2",
)


def _imports(path: Path) -> list[str]:
    """The modules ``path`` imports (lazy imports too), relative ones resolved."""
    package = path.relative_to(REPO).with_suffix("").parts[:-1]
    names = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = package[: len(package) - node.level + 1] if node.level else ()
            names.append(".".join([*base, *([node.module] if node.module else [])]))
    return names


def test_imports_are_resolved_from_the_importing_package() -> None:
    names = _imports(REPO / "app" / "transfer" / "cli.py")
    assert "app.push" in names  # from ..push import API_KEY_ENV
    assert "app.transfer.client" in names  # from .client import ...


def test_the_clients_import_nothing_of_the_server() -> None:
    # A robot runs `oscl push` (and an operator `oscl export`) without the service: the
    # clients need the engine's readers, httpx, numpy and Pillow, not the server's stack.
    app_dir = Path(push.__file__).parents[1]
    files = [*sorted((app_dir / "push").glob("*.py")), *sorted((app_dir / "transfer").glob("*.py"))]
    offenders = [
        f"{path.relative_to(REPO)}: {name}"
        for path in files
        for name in _imports(path)
        if any(name == m or name.startswith(f"{m}.") for m in SERVER_SIDE)
    ]
    assert len(files) >= 8
    assert offenders == []

"""The worker pool's pieces that need no broker: posting order, the wire format, the cache."""

from __future__ import annotations

import asyncio
import hashlib
import json
import time
from concurrent.futures import Future
from multiprocessing import Pipe
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.api.errors import status_of
from app.errors import Misconfigured
from app.services.remote import PostingOrder, RemoteFeatureService, _Pending, job_sizes
from app.settings import Settings
from app.worker.extract import (
    MISMATCH,
    DictionariesUnavailable,
    DictionaryCache,
    _run_job,
    own_dictionaries,
)
from app.worker.protocol import (
    MAX_CROPS,
    crop_ids,
    decode_job,
    encode_job,
    job_queue_arguments,
    split_job,
)


def test_a_robots_turns_come_in_the_order_taken_whoever_is_ready_first() -> None:
    order = PostingOrder()
    inserted: list[str] = []

    async def post(robot: int, name: str, work_s: float) -> None:
        async with order.turn(robot) as turn:
            await asyncio.sleep(work_s)  # the features, computed meanwhile
            await turn()
            inserted.append(name)

    async def main() -> None:
        # Robot 1 posts slow, fast, fast; robot 2 posts once, and is not held up by robot 1.
        tasks = [asyncio.create_task(post(1, "1-slow", 0.2))]
        await asyncio.sleep(0)
        tasks.append(asyncio.create_task(post(1, "1-fast", 0.0)))
        await asyncio.sleep(0)
        tasks.append(asyncio.create_task(post(2, "2-fast", 0.01)))
        await asyncio.sleep(0)
        tasks.append(asyncio.create_task(post(1, "1-fast-2", 0.0)))
        await asyncio.gather(*tasks)

    asyncio.run(main())
    assert inserted == ["2-fast", "1-slow", "1-fast", "1-fast-2"]
    assert order._tails == {}


def test_a_failed_post_lets_the_next_one_through() -> None:
    order = PostingOrder()
    inserted: list[str] = []

    async def failing() -> None:
        async with order.turn(7):
            await asyncio.sleep(0.05)
            raise ValueError("a bad crop")

    async def fine() -> None:
        async with order.turn(7) as turn:
            await turn()
            inserted.append("second")

    async def main() -> None:
        first = asyncio.create_task(failing())
        await asyncio.sleep(0)
        await fine()
        with pytest.raises(ValueError, match="a bad crop"):
            await first

    asyncio.run(main())
    assert inserted == ["second"]


def test_jobs_round_trip_and_malformed_ones_are_named() -> None:
    rgb = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    depth = np.full((2, 3), 800, np.uint16)
    points = np.arange(12, dtype=np.float32).reshape(4, 3)
    crops: list[tuple[str, str, dict[str, np.ndarray]]] = [
        ("c1", "rgbd", {"rgb": rgb, "depth": depth, "loc": np.array([4, 5])}),
        ("c2", "lidar", {"points": points}),
        ("c3", "rgbd", {"rgb": rgb, "depth": depth, "loc": np.array([], np.int64)}),
    ]
    body, headers = encode_job(crops, "/d.npz", "ab", 0.2)
    # The raw bytes of the arrays, nothing else.
    assert len(body) == 2 * (rgb.nbytes + depth.nbytes) + 16 + points.nbytes
    job = decode_job(body, headers)
    assert (job.dictionaries, job.digest, job.resolution_deg) == ("/d.npz", "ab", 0.2)
    assert [(c.ident, c.kind, c.loc) for c in job.crops] == [
        ("c1", "rgbd", (4, 5)),
        ("c2", "lidar", None),
        ("c3", "rgbd", None),
    ]
    assert np.array_equal(job.crops[0].arrays["rgb"], rgb)
    assert job.crops[0].arrays["depth"].dtype == np.uint16
    assert np.array_equal(job.crops[1].arrays["points"], points)
    job.crops[1].arrays["points"][0, 0] = 7  # a copy, writable, not a view of the body
    assert crop_ids(headers) == ["c1", "c2", "c3"]

    # Split into one job per crop, each the same crop as before.
    parts = split_job(body, headers)
    assert [crop_ids(h) for _, h in parts] == [["c1"], ["c2"], ["c3"]]
    assert sum(len(b) for b, _ in parts) == len(body)
    [again] = decode_job(*parts[1]).crops
    assert np.array_equal(again.arrays["points"], points)
    assert decode_job(*parts[0]).digest == "ab"

    def broken(**change: Any) -> dict[str, Any]:
        manifest = json.loads(headers["crops"])
        manifest[1].update(change)
        return {**headers, "crops": json.dumps(manifest)}

    with pytest.raises(ValueError, match="unknown crop kind 'sonar'"):
        decode_job(body, broken(kind="sonar"))
    with pytest.raises(ValueError, match="crop 1: a lidar crop without points"):
        decode_job(body, broken(arrays=[["rgb", "|u1", [2, 3, 3]]]))
    with pytest.raises(ValueError, match="has the dtype 'O'"):
        decode_job(body, broken(arrays=[["points", "O", [4, 3]]]))
    with pytest.raises(ValueError, match="has the shape"):
        decode_job(body, broken(arrays=[["points", "<f4", [-4, 3]]]))
    with pytest.raises(ValueError, match="crop 1: the body ends inside array 'points'"):
        decode_job(body[:50], headers)
    with pytest.raises(ValueError, match="4 bytes beyond its arrays"):
        decode_job(body + b"junk", headers)
    with pytest.raises(ValueError, match="not JSON"):
        decode_job(body, {**headers, "crops": "[{"})
    with pytest.raises(ValueError, match="without its crops header"):
        crop_ids({})
    with pytest.raises(ValueError, match="without an id"):
        crop_ids({"crops": json.dumps([{"kind": "lidar"}])})
    with pytest.raises(ValueError, match="cannot carry rgb as <c16"):
        encode_job([("c", "rgbd", {"rgb": np.zeros(2, complex)})], "", "", 0.2)
    # Two deliveries, then the dead-letter queue.
    assert job_queue_arguments("q")["x-delivery-limit"] == 1
    assert job_queue_arguments("q")["x-dead-letter-routing-key"] == "q.dead"


def test_waiting_crops_leave_one_a_job_while_jobs_are_free_else_together() -> None:
    assert job_sizes(0, 3) == []
    assert job_sizes(1, 3) == [1]  # an idle pool: a crop leaves alone
    assert job_sizes(2, 3) == [1, 1]
    assert job_sizes(5, 0) == []  # every worker busy, one job ahead: the crops wait
    assert job_sizes(7, 1) == [7]
    assert job_sizes(7, 2) == [4, 3]
    assert job_sizes(20, 1) == [8]  # at most MAX_CROPS (8) a job; the rest waits
    assert job_sizes(20, 3) == [7, 7, 6]
    assert job_sizes(20, 3, most=4) == [4, 4, 4]
    for n in range(40):
        for free in range(6):
            sizes = job_sizes(n, free)
            assert sum(sizes) == min(n, free * MAX_CROPS)
            assert len(sizes) == min(n, free)
            assert not sizes or max(sizes) - min(sizes) <= 1


def test_the_dictionary_cache_loads_each_digest_once_and_checks_it(tmp_path: Path) -> None:
    from oscl_core.features.dictionaries import learn_hmp_dictionaries, synthetic_scenes
    from oscl_core.features.pipeline import prepare_rgbd

    sizes = {"gray": (12, 24), "rgb": (24, 48), "depth": (12, 24), "normal": (24, 48)}
    scenes = synthetic_scenes(3, size=48, seed=1)
    d = learn_hmp_dictionaries(
        lambda: (prepare_rgbd(rgb, depth) for rgb, depth in scenes),
        sizes,
        patches_per_image=150,
        layer2_per_image=40,
        n_iter=1,
        seed=0,
    )
    path = tmp_path / "d.npz"
    d.save(path)
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    cache = DictionaryCache(size=2)
    first = cache.get(str(path), digest, 0.2)
    assert cache.get(str(path), digest, 0.2) is first
    assert cache.loads == 1
    with pytest.raises(DictionariesUnavailable, match="not the server's dictionaries"):
        cache.get(str(path), "0" * 64, 0.2)
    with pytest.raises(DictionariesUnavailable, match="cannot read"):
        cache.get(str(tmp_path / "missing.npz"), "1" * 64, 0.2)
    # The content, not the path, is the key: a cached digest needs no file.
    assert cache.get(str(tmp_path / "missing.npz"), digest, 0.2) is first
    assert cache.loads == 1


def _tiny_dictionaries(path: Path, seed: int) -> str:
    """A tiny learned set saved at ``path``; its SHA-256."""
    from oscl_core.features.dictionaries import learn_hmp_dictionaries, synthetic_scenes
    from oscl_core.features.pipeline import prepare_rgbd

    sizes = {"gray": (12, 24), "rgb": (24, 48), "depth": (12, 24), "normal": (24, 48)}
    scenes = synthetic_scenes(3, size=48, seed=seed)
    d = learn_hmp_dictionaries(
        lambda: (prepare_rgbd(rgb, depth) for rgb, depth in scenes),
        sizes,
        patches_per_image=150,
        layer2_per_image=40,
        n_iter=1,
        seed=0,
    )
    d.save(path)
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_a_worker_finds_the_servers_set_by_digest_wherever_it_keeps_it(tmp_path: Path) -> None:
    """The same content at another path (its own set, or its store) serves a job whose
    path is the server's; a worker with other dictionaries refuses it, naming the digest
    and where to put the server's file, with a 500 (not retried) rather than a 503."""
    server_file = tmp_path / "server" / "d.npz"
    server_file.parent.mkdir()
    digest = _tiny_dictionaries(server_file, seed=1)
    mine = tmp_path / "worker" / "copy.npz"
    mine.parent.mkdir()
    mine.write_bytes(server_file.read_bytes())
    other = tmp_path / "worker" / "other.npz"
    other_digest = _tiny_dictionaries(other, seed=2)
    assert other_digest != digest
    gone = str(tmp_path / "elsewhere" / "d.npz")  # the server's path: not on this worker
    assert own_dictionaries([mine, other, tmp_path / "missing.npz"]) == {
        digest: str(mine),
        other_digest: str(other),
    }

    # Its own set, at another path.
    cache = DictionaryCache(own=own_dictionaries([mine]))
    assert cache.get(gone, digest, 0.2) is cache.get(str(mine), digest, 0.2)
    assert cache.loads == 1
    # Its store, by digest.
    store = tmp_path / "store"
    store.mkdir()
    (store / f"{digest}.npz").write_bytes(server_file.read_bytes())
    assert DictionaryCache(store=store).get(gone, digest, 0.2) is not None
    # Other dictionaries only: refused, naming the digest and what to do.
    cache = DictionaryCache(own=own_dictionaries([other]), store=tmp_path / "empty")
    with pytest.raises(DictionariesUnavailable) as refused:
        cache.get(gone, digest, 0.2)
    said = str(refused.value)
    assert f"has not the server's dictionaries (SHA-256 {digest[:12]}" in said
    assert f"cannot read {gone}" in said
    assert f"{other} ({other_digest[:12]}" in said
    assert str(tmp_path / "empty" / f"{digest}.npz") in said
    # The same content at the job's path is still found (workers sharing the server's files).
    assert cache.get(str(server_file), digest, 0.2) is not None
    # A file at the job's path with other bytes is not taken for the server's: the whole
    # job (here two crops) is refused with a 500 by the extraction process.
    points = {"points": np.zeros((3, 3), np.float32)}
    body, headers = encode_job(
        [("a", "lidar", points), ("b", "lidar", points)], str(other), digest, 0.2
    )
    mine_end, theirs = Pipe()
    _run_job(theirs, DictionaryCache(), body, headers)
    assert mine_end.recv() == ("loading",)
    kind, status, message, loads = mine_end.recv()
    assert (kind, status, loads) == ("job", MISMATCH, 0)
    assert MISMATCH == 500
    assert f"{other} on this worker is not the server's dictionaries" in str(message)
    assert not mine_end.poll()


def test_a_workers_500_reaches_the_robot_as_a_500_naming_the_mismatch() -> None:
    class Reply:
        correlation_id = "job-1"
        headers = {"status": 500, "error": b"this worker has not the server's dictionaries"}
        body = b""

    # No broker at that port: the service's connection fails in its own thread; the reply
    # handler is driven directly.
    svc = RemoteFeatureService(Settings(broker_url="amqp://guest:guest@127.0.0.1:9/"))
    try:
        fut: Future[Any] = Future()
        svc._pending["job-1"] = _Pending(fut, deadline=float("inf"))
        asyncio.run(svc._on_reply(Reply()))  # type: ignore[arg-type]
        exc = fut.exception(timeout=5)
    finally:
        svc.close()
    assert isinstance(exc, Misconfigured)
    assert status_of(exc) == 500
    assert str(exc) == "a feature worker: this worker has not the server's dictionaries"


def test_health_names_an_unreachable_broker() -> None:
    svc = RemoteFeatureService(Settings(broker_url="amqp://guest:guest@127.0.0.1:9/"))
    try:
        deadline = time.monotonic() + 10
        while not svc.health().get("problem", "").startswith("the feature broker is unreachable"):
            assert time.monotonic() < deadline, svc.health()
            time.sleep(0.05)
        health = svc.health()
    finally:
        svc.close()
    assert health["status"] == "unreachable"
    assert (health["queue"], health["ready_jobs"], health["workers"]) == (
        "oscl.features",
        None,
        None,
    )


def test_a_second_reply_resolves_nothing() -> None:
    """A worker killed after it answered a crop (its job ran again): the crop's first
    reply is its feature; the second, with other bytes, changes nothing and fails nothing."""

    class Reply:
        correlation_id = "crop-1"

        def __init__(self, value: float) -> None:
            self.body = np.full(4, value, "<f4").tobytes()
            self.headers = {"status": 200, "extract_ms": 2.0, "job_extract_ms": 5.0}

    svc = RemoteFeatureService(Settings(broker_url="amqp://guest:guest@127.0.0.1:9/"))
    try:
        fut: Future[Any] = Future()
        svc._pending["crop-1"] = _Pending(fut, deadline=float("inf"))
        asyncio.run(svc._on_reply(Reply(1.0)))  # type: ignore[arg-type]
        asyncio.run(svc._on_reply(Reply(2.0)))  # type: ignore[arg-type]
        feature = fut.result(timeout=5)
    finally:
        svc.close()
    assert feature.tolist() == [1.0] * 4
    assert svc._pending == {}
    assert list(svc.extract_ms) == [2.0]  # one reply counted; its wait less 5 ms of its job
    assert len(svc.overhead_ms) == 1


def test_a_replys_trace_is_kept_with_the_servers_own_stamps() -> None:
    """The worker's µs stamps (``trace``) come back as seconds, between the server's
    posted/sent/confirmed and answered, in ``TRACE`` order; a malformed trace is left out."""
    from app.services.remote import TRACE

    worker = [1_000_000_000_000_000 + 1000 * k for k in range(len(TRACE) - 4)]

    class Reply:
        body = np.zeros(2, "<f4").tobytes()

        def __init__(self, ident: str, trace: Any) -> None:
            self.correlation_id = ident
            self.headers = {"status": 200, "extract_ms": 1.0, "job_extract_ms": 1.0}
            self.headers["trace"] = trace

    svc = RemoteFeatureService(Settings(broker_url="amqp://guest:guest@127.0.0.1:9/"))
    try:
        for ident in ("a", "b"):
            svc._pending[ident] = _Pending(Future(), deadline=float("inf"), sent=5.0)
        before = time.time()
        asyncio.run(svc._on_reply(Reply("a", worker)))  # type: ignore[arg-type]
        asyncio.run(svc._on_reply(Reply("b", worker[:-1])))  # type: ignore[arg-type]
    finally:
        svc.close()
    [trace] = svc.traces
    assert len(trace) == len(TRACE)
    at = dict(zip(TRACE, trace, strict=True))
    assert at["sent"] == 5.0
    assert at["posted"] <= before <= at["answered"]
    assert [at[k] for k in TRACE[3:-1]] == [t / 1e6 for t in worker]

"""The worker pool's pieces that need no broker: posting order, the wire format, the cache."""

from __future__ import annotations

import asyncio
import hashlib
import time
from concurrent.futures import Future
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.api.errors import status_of
from app.errors import Misconfigured
from app.services.remote import PostingOrder, RemoteFeatureService, _Pending
from app.settings import Settings
from app.worker.extract import (
    MISMATCH,
    DictionariesUnavailable,
    DictionaryCache,
    _prepare,
    own_dictionaries,
)
from app.worker.protocol import decode_job, encode_job, job_queue_arguments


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
    body, headers = encode_job(
        "rgbd", {"rgb": rgb, "depth": depth, "loc": np.array([4, 5])}, "/d.npz", "ab", 0.2
    )
    job = decode_job(body, headers)
    assert (job.kind, job.dictionaries, job.digest, job.loc) == ("rgbd", "/d.npz", "ab", (4, 5))
    assert np.array_equal(job.arrays["rgb"], rgb)
    assert job.arrays["depth"].dtype == np.uint16
    with pytest.raises(ValueError, match="unknown job kind"):
        decode_job(body, {**headers, "kind": "sonar"})
    with pytest.raises(ValueError, match=r"not an \.npz"):
        decode_job(b"junk", headers)
    lidar_body, lidar_headers = encode_job("lidar", {"rgb": rgb}, "/d.npz", "ab", 0.2)
    with pytest.raises(ValueError, match="without points"):
        decode_job(lidar_body, lidar_headers)
    # Two deliveries, then the dead-letter queue.
    assert job_queue_arguments("q")["x-delivery-limit"] == 1
    assert job_queue_arguments("q")["x-dead-letter-routing-key"] == "q.dead"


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
    # A file at the job's path with other bytes is not taken for the server's.
    body, headers = encode_job(
        "lidar", {"points": np.zeros((3, 3), np.float32)}, str(other), digest, 0.2
    )
    status, message = _prepare(DictionaryCache(), body, headers)
    assert status == MISMATCH == 500
    assert f"{other} on this worker is not the server's dictionaries" in str(message)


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

"""The worker pool's pieces that need no broker: posting order, the wire format, the cache."""

from __future__ import annotations

import asyncio
import hashlib
from pathlib import Path

import numpy as np
import pytest

from app.services.remote import PostingOrder
from app.worker.extract import DictionariesUnavailable, DictionaryCache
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
    from oscl_core.dictionaries import learn_hmp_dictionaries, synthetic_scenes
    from oscl_core.features import prepare_rgbd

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

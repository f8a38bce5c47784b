"""The push hub: a slow client is cut off alone; the others get every event in order."""

from __future__ import annotations

import asyncio

from app.services.notifier import Hub


def _events(start: int, n: int, stream: str = "s") -> list[dict[str, object]]:
    return [
        {"id": i, "type": "object.created", "stream": stream, "data": {}}
        for i in range(start, start + n)
    ]


def test_a_full_queue_cuts_off_only_that_client() -> None:
    async def scenario() -> tuple[list[int], bool, bool, int]:
        hub = Hub(asyncio.get_running_loop(), max_queue=5)
        slow = hub.subscribe()
        fast = hub.subscribe()
        got: list[int] = []
        for batch in range(4):
            hub.publish(_events(batch * 3, 3))
            while not fast.queue.empty():  # the fast client keeps up
                got.append(int(fast.queue.get_nowait()["id"]))
        return got, slow.overflowed.is_set(), fast.overflowed.is_set(), hub.clients

    got, slow_cut, fast_cut, clients = asyncio.run(scenario())
    assert got == list(range(12))
    assert slow_cut
    assert not fast_cut
    assert clients == 1  # the slow one was dropped from the hub


def test_stream_filter_keeps_unscoped_events() -> None:
    async def scenario() -> list[int]:
        hub = Hub(asyncio.get_running_loop(), max_queue=100)
        sub = hub.subscribe("a")
        hub.publish(
            _events(1, 2, "a") + _events(3, 2, "b") + [{"id": 5, "type": "x", "stream": None}]
        )
        return [int(sub.queue.get_nowait()["id"]) for _ in range(sub.queue.qsize())]

    assert asyncio.run(scenario()) == [1, 2, 5]


def test_publish_threadsafe_hands_over_to_the_loop() -> None:
    async def scenario() -> list[int]:
        loop = asyncio.get_running_loop()
        hub = Hub(loop, max_queue=10)
        sub = hub.subscribe()
        await loop.run_in_executor(None, hub.publish_threadsafe, _events(7, 2))
        return [int((await asyncio.wait_for(sub.queue.get(), 5))["id"]) for _ in range(2)]

    assert asyncio.run(scenario()) == [7, 8]

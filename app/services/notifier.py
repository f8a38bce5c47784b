"""Push: a small hub that fans committed events out to WebSocket clients.

Each client gets a bounded queue. Publishing never waits on a client: when a
client's queue is full (a slow or dead peer), that client alone is cut off with
close code 1013 ("try again later") and reconnects with ``?after=<last id>`` to
replay what it missed from the event log. One slow client never stalls the others.

A subscription remembers who opened it (the key or user, and the digest of the token
or session it signed in with), so that revoking that credential ends it at once
(:meth:`Hub.end`): the socket is closed with the reason, as REST would refuse it.
"""

from __future__ import annotations

import asyncio
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any, Literal

__all__ = ["Hub", "Subscription"]


@dataclass(eq=False)
class Subscription:
    stream: str | None
    queue: asyncio.Queue[dict[str, Any]]
    overflowed: asyncio.Event = field(default_factory=asyncio.Event)
    # Who holds it: ("robot", key id) or ("user", user id), and the credential's digest.
    holder: tuple[Literal["robot", "user"], int] | None = None
    credential: str | None = None
    ended: asyncio.Event = field(default_factory=asyncio.Event)
    reason: str = ""  # why it was ended

    def wants(self, event: dict[str, Any]) -> bool:
        return self.stream is None or event.get("stream") in (None, self.stream)


class Hub:
    """connect / disconnect / publish, on the event loop's thread."""

    def __init__(self, loop: asyncio.AbstractEventLoop, max_queue: int) -> None:
        self.loop = loop
        self.max_queue = max_queue
        self._subs: set[Subscription] = set()
        self.published = 0

    def subscribe(
        self,
        stream: str | None = None,
        holder: tuple[Literal["robot", "user"], int] | None = None,
        credential: str | None = None,
    ) -> Subscription:
        sub = Subscription(stream, asyncio.Queue(self.max_queue), holder=holder)
        sub.credential = credential
        self._subs.add(sub)
        return sub

    def end(
        self,
        reason: str,
        *,
        holder: tuple[Literal["robot", "user"], int] | None = None,
        credential: str | None = None,
    ) -> None:
        """End the subscriptions of ``holder`` or of ``credential`` (a revocation).

        Safe from any thread: off the loop's thread it is handed to the loop.
        """
        try:
            here: asyncio.AbstractEventLoop | None = asyncio.get_running_loop()
        except RuntimeError:  # a worker thread (a sync route, the CLI's tests)
            here = None
        if here is not self.loop:
            if not self.loop.is_closed():
                self.loop.call_soon_threadsafe(
                    lambda: self.end(reason, holder=holder, credential=credential)
                )
            return
        for sub in list(self._subs):
            if (holder is not None and sub.holder == holder) or (
                credential is not None and sub.credential == credential
            ):
                sub.reason = reason
                sub.ended.set()
                self._subs.discard(sub)

    def unsubscribe(self, sub: Subscription) -> None:
        self._subs.discard(sub)

    @property
    def clients(self) -> int:
        return len(self._subs)

    def publish(self, events: Iterable[dict[str, Any]]) -> None:
        """Queue events for every client (call on the loop's thread)."""
        events = list(events)
        self.published += len(events)
        for sub in list(self._subs):
            for e in events:
                if not sub.wants(e):
                    continue
                try:
                    sub.queue.put_nowait(e)
                except asyncio.QueueFull:
                    sub.overflowed.set()
                    self._subs.discard(sub)
                    break

    def publish_threadsafe(self, events: list[dict[str, Any]]) -> None:
        """Hand events over from the writer thread."""
        if not self.loop.is_closed():
            self.loop.call_soon_threadsafe(self.publish, events)

"""``WS /api/v1/events``: committed events, live, with replay from the event log.

A client that connects with ``?after=<id>`` first gets every logged event with a
larger id, then a ``{"type": "ready", "last_event_id": N}`` message, then live
events; ids only grow, so a client that keeps the last id it saw and reconnects
with it misses nothing and sees nothing twice. An ``after`` beyond the newest logged
event (the store was reset or restored) gets ``"reset": true`` in ``ready``, with our
newest id: the client must reload its state rather than trust what it holds.

A socket lives no longer than its credential: revoking its key, disabling its user or
signing its token or session out closes it at once (close code 1008, the reason in
words), and its credential is checked again every ``OSCL_WS_RECHECK_S`` seconds, which
catches an expiry and a change made by another process (``oscl keys revoke``).

A robot key scoped to streams gets their events only; asking for another stream's
(``?stream=``) is closed at once (code 1008, the reason naming the key's streams).
"""

from __future__ import annotations

import asyncio
import json
import logging
from typing import Any, Literal

from fastapi import APIRouter, Query, WebSocket, WebSocketDisconnect
from starlette.concurrency import run_in_threadpool

from ...errors import ServiceError
from ...services.notifier import Subscription
from ..deps import (
    INT64_MAX,
    StreamFilter,
    authenticate,
    credential_digest,
    from_this_site,
    get_services,
)

__all__ = ["router"]

router = APIRouter(tags=["events"])
log = logging.getLogger("oscl.events")
REPLAY_PAGE = 1000
SEND_TIMEOUT_S = 10.0


CLOSED_CREDENTIAL = 1008  # policy violation: the credential is no longer valid


async def _send(ws: WebSocket, event: dict[str, Any]) -> None:
    text = json.dumps(event, separators=(",", ":"))
    await asyncio.wait_for(ws.send_text(text), SEND_TIMEOUT_S)


@router.websocket("/api/v1/events")
async def events(
    ws: WebSocket,
    after: int | None = Query(
        None, ge=0, le=INT64_MAX, description="replay logged events after this id"
    ),
    stream: StreamFilter = None,
) -> None:
    svc = get_services(ws)
    logged = svc.reads.events
    try:
        who = await run_in_threadpool(authenticate, ws, "GET")
    except ServiceError as exc:
        await ws.close(code=1008, reason=str(exc)[:120])
        return
    if who.via == "cookie" and not from_this_site(ws):
        # A cookie-authenticated socket must come from our own pages (no cross-site hijack).
        await ws.close(code=1008, reason="cross-origin WebSocket refused")
        return
    await ws.accept()
    scope = who.streams
    if scope is not None:
        if stream is not None and stream not in scope:
            # Accepted first: a close before the handshake is a bare HTTP 403 without words.
            names = ", ".join(repr(s) for s in scope)
            reason = f"this API key reads stream(s) {names} only, not {stream!r}"
            await ws.close(code=CLOSED_CREDENTIAL, reason=reason[:120])
            return
        if len(scope) == 1:
            stream = scope[0]  # the hub then queues that stream's events only
    kind: Literal["robot", "user"] = "robot" if who.kind == "robot" else "user"
    sub = svc.hub.subscribe(stream, holder=(kind, who.id), credential=credential_digest(ws))
    recheck = asyncio.create_task(_recheck(ws, sub, svc.settings.ws_recheck_s))
    last = -1
    try:
        if after is not None:
            last = after
            while True:
                rows = await run_in_threadpool(logged.events_after, last, REPLAY_PAGE, stream)
                for e in rows:
                    if _shown(e, scope):
                        await _send(ws, e)
                if rows:
                    last = rows[-1]["id"]
                if len(rows) < REPLAY_PAGE:
                    break
        ready: dict[str, Any] = {"type": "ready", "last_event_id": last if last >= 0 else None}
        if after is not None and last == after and after > 0:
            newest = await run_in_threadpool(logged.last_event_id)
            if after > newest:
                # The client's id is from another log (the store was reset or restored
                # from a backup): start it from ours, or it would skip our events ≤ after.
                last = newest
                ready.update(last_event_id=newest or None, reset=True)
        await ws.send_json(ready)
        closed = asyncio.create_task(_until_closed(ws))
        overflow = asyncio.create_task(sub.overflowed.wait())
        ended = asyncio.create_task(sub.ended.wait())
        try:
            while True:
                get = asyncio.create_task(sub.queue.get())
                done, _ = await asyncio.wait(
                    {get, closed, overflow, ended}, return_when=asyncio.FIRST_COMPLETED
                )
                if ended in done:
                    get.cancel()
                    await ws.close(code=CLOSED_CREDENTIAL, reason=sub.reason[:120])
                    return
                if get not in done:
                    get.cancel()
                    if overflow in done:
                        await ws.close(code=1013, reason=f"too slow; reconnect with ?after={last}")
                    return
                e = get.result()
                if e["id"] > last:
                    if _shown(e, scope):
                        await _send(ws, e)
                    last = e["id"]
        finally:
            closed.cancel()
            overflow.cancel()
            ended.cancel()
    except (WebSocketDisconnect, TimeoutError, RuntimeError):
        return
    finally:
        recheck.cancel()
        svc.hub.unsubscribe(sub)


def _shown(event: dict[str, Any], scope: tuple[str, ...] | None) -> bool:
    """Whether a key scoped to ``scope`` sees the event (as a ``?stream=`` filter would)."""
    return scope is None or event.get("stream") in (None, *scope)


async def _recheck(ws: WebSocket, sub: Subscription, every_s: float) -> None:
    """Check the socket's credential again every ``every_s``; end it once it is refused."""
    while not sub.ended.is_set():
        await asyncio.sleep(every_s)
        try:
            await run_in_threadpool(authenticate, ws, "GET")
        except ServiceError as exc:
            sub.reason = str(exc)
            sub.ended.set()
            return
        except Exception:  # the store is unreachable: that is no reason to cut a client off
            log.debug("could not re-check a socket's credential", exc_info=True)


async def _until_closed(ws: WebSocket) -> None:
    """Read (and ignore) what the client sends, until it goes away."""
    try:
        while True:
            await ws.receive_text()
    except (WebSocketDisconnect, RuntimeError):
        return

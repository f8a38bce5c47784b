"""The api role's writer: each command forwarded to its stream's owner through the store.

``oscl serve --role api`` keeps no graph. Its routes call the same
:class:`~app.services.commands.Commands` methods as in the single process; here each
one finds the stream its command changes (named, or the stream of the object or
query it names, read from the store), resolves the features computed here, stores
the command in the inbox (:mod:`app.db.inbox`, codec :mod:`app.services.inbox`) and
waits for the owner's outcome: woken by ``NOTIFY oscl_done`` (``LISTEN`` on one
connection per process), and reading its row every ``POLL_S`` anyway. The caller is
answered only once the owner's commit is stored, with the owner's result or refusal.

No owner within ``forward_timeout_s`` (none is running, or the stream's owner died
and its lease has not expired yet): the row is cancelled and the caller gets 503
with ``Retry-After``, which then means "not stored" (a row that is being committed
at that moment, or a claim, lease or release the owner has begun to apply, is waited
for instead, and answered as it ends; if no writer ends it within
:data:`OUTCOME_WAIT_S` more, the answer is 504: the outcome is unknown). So a write is
acknowledged iff it is stored, under the ids in its acknowledgement.

In this role a command changes one stream: a request that spans streams (a batch of
objects for several streams, labels for objects of several streams) is a 422. A
supervisor's "next query of any stream" is forwarded to the stream of the best free
pending query in the store; the rule of one lease per supervisor holds within a
stream's owner, not across owners.
"""

from __future__ import annotations

import logging
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import replace
from typing import Any

from sqlalchemy import Engine, text

from oscl_core.exceptions import InvalidInputError

from ..db.faults import StoreHealth, classify
from ..db.inbox import DONE_CHANNEL, Inbox, Listener
from ..errors import NotFound, OutcomeUnknown, Unavailable
from ..settings import Settings
from . import commands as c
from .apply import _vector
from .inbox import decode_error, decode_result, encode

__all__ = ["Forwarder"]

log = logging.getLogger("oscl.forward")
POLL_S = 0.5  # a waiter reads its row at least this often (a NOTIFY may be missed)
THREADS = 64  # commands waiting at once per process
# How long a caller waits, past its bound, for a row that a writer is committing or has
# taken (a lease operation it began to apply): long enough for the stream's takeover
# (the lease's expiry, the new owner's load of the graph, the row applied again) when
# that writer died. Past it the outcome is unknown, and the caller hears so (504)
# rather than waiting for good (and holding a thread, and the process's stop).
OUTCOME_WAIT_S = 120.0


class Forwarder(c.Commands):
    """The ``writer`` of an api process (and of a writer process's own HTTP routes).

    ``owner``: the process's :class:`~app.services.owner.StreamOwner` in the writer
    role, whose state ``/healthz`` reports; None in the api role.
    """

    def __init__(self, engine: Engine, settings: Settings, owner: Any = None) -> None:
        self.engine = engine
        self.settings = settings
        self.owner = owner
        self.inbox = Inbox(engine)
        self.health = owner.health if owner is not None else StoreHealth("forwarded writes", log)
        self.fenced: Unavailable | None = None
        self._pool: ThreadPoolExecutor | None = None
        self._janitor = ThreadPoolExecutor(1, thread_name_prefix="oscl-inbox-janitor")
        self._waiters: dict[int, threading.Event] = {}
        self._lock = threading.Lock()
        self._listener = Listener(engine.url.render_as_string(False), DONE_CHANNEL, self._done)
        self.waiting = 0

    # ------------------------------------------------------------ lifecycle
    def start(self) -> None:
        self._pool = ThreadPoolExecutor(THREADS, thread_name_prefix="oscl-forward")
        self._janitor = ThreadPoolExecutor(1, thread_name_prefix="oscl-inbox-janitor")
        self._listener.start()

    def stop(self) -> None:
        pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
            self._janitor.shutdown(wait=True)
        self._listener.stop()

    @property
    def running(self) -> bool:
        if self.owner is not None:
            return bool(self.owner.running)
        return self._pool is not None

    @property
    def backlog(self) -> int:
        return self.waiting

    def stream_names(self) -> list[str]:
        with self.engine.connect() as conn:
            rows = conn.execute(text("SELECT name FROM streams ORDER BY name")).scalars()
            return [str(n) for n in rows]

    # -------------------------------------------------------------- submit
    def submit(self, command: c.Command) -> Future[Any]:
        pool = self._pool
        if pool is None:
            future: Future[Any] = Future()
            future.set_exception(Unavailable("the service is shutting down"))
            return future
        return pool.submit(self._forward, command)

    def _forward(self, command: c.Command) -> Any:
        self.waiting += 1
        try:
            stream, command = self._route(command)
            if stream is None:
                return None  # a claim with no free query anywhere
            kind, body, blob = encode(command)
            try:
                row_id = self.inbox.enqueue(stream, kind, body, blob)
            except Exception as exc:
                fault = classify(exc)
                self.health.failed(fault)
                raise Unavailable(fault.describe(), retry_after=fault.retry_after) from exc
            return self._wait(row_id, stream)
        finally:
            self.waiting -= 1

    def _wait(self, row_id: int, stream: str) -> Any:
        event = threading.Event()
        with self._lock:
            self._waiters[row_id] = event
        bound = self.settings.forward_timeout_s
        deadline = time.monotonic() + bound
        unknown_at: float | None = None
        try:
            while True:
                out = self.inbox.outcome(row_id)
                if out is not None:
                    self._janitor.submit(self._forget, row_id)  # off the caller's path
                    self.health.succeeded()
                    if out.ok:
                        return decode_result(out.result)
                    raise decode_error(out.result or "{}")
                left = deadline - time.monotonic()
                if left <= 0:
                    cancelled = self.inbox.cancel(row_id)
                    if cancelled:
                        retry = max(1, round(self.settings.stream_lease_s))
                        raise Unavailable(
                            f"no writer stored the write to stream {stream!r} within "
                            f"{bound:g} s (is one running?); it was not stored",
                            retry_after=retry,
                        )
                    if cancelled is False and self.inbox.outcome(row_id) is None:
                        raise Unavailable(f"the write to stream {stream!r} was lost in the inbox")
                    now = time.monotonic()  # being committed, or taken: its outcome
                    if unknown_at is None:
                        unknown_at = now + OUTCOME_WAIT_S
                    elif now > unknown_at:
                        raise OutcomeUnknown(
                            f"a writer began to apply the write to stream {stream!r} and no "
                            f"writer has finished it within {bound + OUTCOME_WAIT_S:g} s; it "
                            "may or may not be stored (read it back before trying again)"
                        )
                    deadline = now + POLL_S
                    continue
                event.wait(min(POLL_S, left))
                event.clear()
        finally:
            with self._lock:
                self._waiters.pop(row_id, None)

    def _forget(self, row_id: int) -> None:
        try:
            self.inbox.forget(row_id)
        except Exception:  # a done row left behind is only space
            log.debug("deleting inbox row %d failed", row_id, exc_info=True)

    def _done(self, payload: str | None) -> None:
        with self._lock:
            if not payload:  # a reconnection, or too many ids: everyone reads
                events = list(self._waiters.values())
            else:
                events = [
                    e for i in payload.split(",") if (e := self._waiters.get(int(i))) is not None
                ]
        for e in events:
            e.set()

    # ------------------------------------------------------------- routing
    def _route(self, command: c.Command) -> tuple[str | None, c.Command]:
        """The stream whose owner applies ``command`` (and the command, features ready)."""
        match command:
            case c.Insert():
                names = {o.stream for o in command.objects}
                objects = tuple(replace(o, vector=_vector(o)) for o in command.objects)
                return _one(names, "objects"), c.Insert(objects)
            case c.Answer() | c.Lease() | c.Release():
                return self._stream_of("queries", [command.query_id], "query"), command
            case c.SetLabel():
                return self._stream_of("objects", [command.object_id], "object"), command
            case c.LabelMany():
                ids = [o for o, _ in command.labels]
                return self._stream_of("objects", ids, "object"), command
            case c.ImportLabels():
                ids = [o for o, _, _ in command.items]
                return self._stream_of("objects", ids, "object"), command
            case c.Claim():
                if command.stream is not None:
                    return command.stream, command
                best = self._best_stream(command.user_id, command.skip)
                return best, replace(command, stream=best)
            case c.Configure() | c.RenameLabel():
                return command.stream, command
        raise TypeError(f"no route for {type(command).__name__}")  # pragma: no cover

    def _stream_of(self, table: str, ids: list[int], what: str) -> str:
        if not ids:
            raise InvalidInputError(f"no {what} named")
        with self.engine.connect() as conn:
            rows = conn.execute(
                text(
                    f"SELECT t.id, s.name FROM {table} t JOIN streams s ON s.id = t.stream_id "
                    "WHERE t.id = ANY(CAST(:ids AS bigint[]))"
                ),
                {"ids": sorted(set(ids))},
            ).all()
        found = {int(r[0]): str(r[1]) for r in rows}
        for i in ids:
            if i not in found:
                raise NotFound(f"no {what} {i}")
        return _one(set(found.values()), f"{what}s")

    def _best_stream(self, user_id: int, skip: frozenset[int]) -> str | None:
        """The stream of the most valuable pending query free for ``user_id``."""
        with self.engine.connect() as conn:
            name = conn.execute(
                text(
                    "SELECT s.name FROM queries q JOIN streams s ON s.id = q.stream_id "
                    "WHERE q.status = 'pending' AND s.archived_at IS NULL "
                    "AND NOT (q.id = ANY(CAST(:skip AS bigint[]))) "
                    "AND (q.leased_by IS NULL OR q.leased_by = :user "
                    "OR q.lease_expires_at <= now()) "
                    "ORDER BY coalesce(q.priority, q.cluster_size) DESC, q.id LIMIT 1"
                ),
                {"skip": sorted(skip), "user": user_id},
            ).scalar_one_or_none()
        return None if name is None else str(name)


def _one(names: set[str], what: str) -> str:
    if len(names) == 1:
        return next(iter(names))
    shown = ", ".join(repr(n) for n in sorted(names))
    raise InvalidInputError(
        f"the {what} of this request belong to streams {shown}: behind an api process "
        "one request changes one stream (send one request per stream)"
    )

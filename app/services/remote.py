"""Server-side HMP features on a pool of ``oscl worker`` processes behind RabbitMQ.

Used instead of :class:`~app.services.features.FeatureService` when
``OSCL_BROKER_URL`` is set. A raw object becomes a persistent job on the durable
queue (:mod:`app.worker.protocol`); its reply comes back to this server's own
exclusive reply queue and resolves the request's future. Everything AMQP runs on
one event loop in a thread of its own, so the request loop never waits on the broker.

* The broker down (or unreachable): the post gets 503 at once (a reconnect is tried
  at most once a second); a connection lost while jobs wait fails them with 503 too.
  Their jobs stay queued and may still be computed; the replies find no queue and
  are dropped. Nothing is acknowledged that is not stored.
* Backpressure: with ``broker_max_queue`` jobs waiting (the broker's count, polled
  twice a second) or unanswered (this server's own), a post gets 503 with a
  ``Retry-After`` from the queue's depth, the recent time per job and the workers
  consuming, and nothing is queued.
* The dictionaries: a job carries their SHA-256 (hashed once per change of the file),
  and the path only as a hint; a worker finds a set of that content wherever it has one
  (:mod:`app.worker.extract`). A worker without it answers 500, and the post gets a 500
  naming the digest (:class:`~app.errors.Misconfigured`): not a 503, since a robot's
  retry fails the same way until an operator gives that worker the server's file.
* Several crops per job: this server keeps one job in flight per worker consuming,
  and ``AHEAD`` more (the next for the first worker to finish); crops that come while
  those are out wait here, in the outbox, and leave together, at most ``MAX_CROPS`` a
  job (:func:`job_sizes`), when a job is answered. So a busy pool pays the broker's
  round trip once per job rather than per crop, while a crop that comes to an idle
  pool leaves at once, alone. The outbox counts against ``broker_max_queue`` like the
  broker's queue, and its crops time out like the queued ones. Each crop has its own
  reply; a job that crashed workers twice is split into one job per crop by the
  worker that takes the dead letter, so a poison crop ends as a 422 for its object
  only.
* A reply that comes twice (a worker killed after it replied, before its
  acknowledgement, so the job ran again) resolves nothing the second time.
* Order: :meth:`RemoteFeatureService.in_order` lets a robot's posts reach the writer
  in the order they arrived, whatever order the workers finish them in.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import threading
import time
import uuid
from collections import deque
from collections.abc import AsyncIterator, Awaitable, Callable
from concurrent.futures import Future
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import aio_pika
import numpy as np
from aio_pika.abc import AbstractChannel, AbstractConnection, AbstractIncomingMessage, AbstractQueue
from numpy.typing import NDArray

from oscl_core.exceptions import InvalidInputError
from oscl_core.features.pipeline import FeatureExtractor

from ..errors import Misconfigured, Unavailable
from ..settings import Settings
from ..worker.extract import file_digest
from ..worker.protocol import MAX_CROPS, dead_queue, encode_job, job_queue_arguments
from .dictionaries import default_dictionaries_path, load_dictionaries

__all__ = ["PostingOrder", "RemoteFeatureService", "job_sizes"]

#: Jobs in flight beyond one per consuming worker: each worker's next job waits in the
#: broker's queue, so it need not wait for a publish once it has answered.
AHEAD = 1
CONNECT_TIMEOUT_S = 3.0
RECONNECT_EVERY_S = 1.0
POLL_EVERY_S = 0.5
#: The moments of a crop's trip (:attr:`RemoteFeatureService.traces`): here, on the
#: worker (``trace`` in the reply, :mod:`app.worker.run`), here again.
TRACE = (
    "posted",  # the request's thread submitted it
    "sent",  # its job encoded, the publish begins
    "confirmed",  # the broker confirmed the publish (may come after the reply)
    "delivered",  # the worker has the job
    "piped",  # handed to the pipe to its extraction process
    "received",  # which has it
    "started",  # this crop's extraction begins
    "ended",  # and ends
    "back",  # the worker has the feature
    "replied",  # the reply's publish begins
    "answered",  # the reply is here (the broker loop)
)


@dataclass
class _Pending:
    future: Future[NDArray[np.float32]]
    deadline: float
    t0: float = field(default_factory=time.monotonic)
    job: str | None = None  # the job it was sent in, once sent
    #: Wall clock (``time.time()``): posted, its job published, the publish confirmed.
    posted: float = field(default_factory=time.time)
    sent: float = math.nan
    confirmed: float = math.nan


@dataclass
class _Crop:
    """A crop waiting in the outbox for the sender to put it in a job."""

    ident: str
    kind: str
    arrays: dict[str, NDArray[Any]]
    dictionaries: tuple[str, str]  # (path, digest)


def job_sizes(waiting: int, free: int, most: int = MAX_CROPS) -> list[int]:
    """How many crops each job gets when ``waiting`` crops may leave in up to ``free``
    jobs: one crop a job while there are free jobs for them, else the crops spread over
    the ``free`` jobs, at most ``most`` each (the rest waits); the sizes differ by one
    at most, the larger first."""
    jobs = min(waiting, free)
    if jobs <= 0:
        return []
    small, extra = divmod(min(waiting, jobs * most), jobs)
    return [small + 1] * extra + [small] * (jobs - extra)


def _text(value: Any) -> str:
    return value.decode(errors="replace") if isinstance(value, bytes | bytearray) else str(value)


class PostingOrder:
    """Per robot, one turn after the other in the order the turns were taken.

    Used on the request loop: a post takes its turn when it arrives, computes its
    features meanwhile, and waits (``await wait()``) for the robot's previous posts
    to have reached the writer, or failed, before it hands its objects over.
    """

    def __init__(self) -> None:
        self._tails: dict[int, asyncio.Future[None]] = {}

    @asynccontextmanager
    async def turn(self, robot: int) -> AsyncIterator[Callable[[], Awaitable[None]]]:
        previous = self._tails.get(robot)
        mine: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        self._tails[robot] = mine

        async def wait() -> None:
            if previous is not None:
                await asyncio.shield(previous)

        try:
            yield wait
        finally:
            mine.set_result(None)
            if self._tails.get(robot) is mine:
                del self._tails[robot]


class RemoteFeatureService:
    """Features of posted crops computed by the worker pool (same calls as FeatureService)."""

    def __init__(self, settings: Settings) -> None:
        assert settings.broker_url is not None
        self.settings = settings
        self.order = PostingOrder()
        self._lock = threading.Lock()
        self._pending: dict[str, _Pending] = {}
        self._depth = 0  # ready jobs in the broker's queue, as last polled
        self._consumers = 0
        self._job_s = 0.1  # a running mean of the time from publish to reply
        #: The last replies' round trip less the extraction it waited for (its own and that
        #: of the crops before it in its job), in ms: what the broker, the encoding and the
        #: worker's own hand-offs cost; ``extract_ms`` the crops' own extraction, and
        #: ``job_crops`` the crops of the last jobs sent.
        self.overhead_ms: deque[float] = deque(maxlen=1000)
        self.extract_ms: deque[float] = deque(maxlen=1000)
        self.job_crops: deque[int] = deque(maxlen=1000)
        #: Per 200 reply, the wall clock (s) along its way, in :data:`TRACE` order.
        self.traces: deque[tuple[float, ...]] = deque(maxlen=1000)
        self._outbox: list[_Crop] = []
        self._unanswered: dict[str, int] = {}  # job sent → its crops not answered yet
        self._dict_lock = threading.Lock()
        self._path: Path | None = None
        self._stat: tuple[int, int, int] | None = None
        self._digest = ""
        self._dims: tuple[int, int] | None = None
        # Only touched on the broker loop:
        self._connection: AbstractConnection | None = None
        self._channel: AbstractChannel | None = None
        self._reply: AbstractQueue | None = None
        self._retry_at = 0.0
        self._down = ""
        self._loop = asyncio.new_event_loop()
        self._connecting = asyncio.Lock()
        self._wake = asyncio.Event()
        self._tasks: list[asyncio.Task[None]] = []
        self._thread = threading.Thread(target=self._run, name="oscl-broker", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------ dictionaries
    def _dictionaries(self) -> tuple[str, str]:
        """(absolute path, SHA-256) of the dictionaries now; a changed file is read again."""
        with self._dict_lock:
            if self._path is None:
                path, cache = self.settings.dictionaries, self.settings.cache_dir
                load_dictionaries(path, cache)  # the default set is learned once if missing
                self._path = (Path(path) if path else default_dictionaries_path(cache)).resolve()
            st = os.stat(self._path)
            key = (st.st_mtime_ns, st.st_size, st.st_ino)
            if key != self._stat:
                self._digest, self._stat, self._dims = file_digest(self._path), key, None
            return str(self._path), self._digest

    @property
    def dims(self) -> tuple[int, int]:
        """(RGB-D dimension, LiDAR dimension) of the features of the current dictionaries."""
        path, _ = self._dictionaries()
        with self._dict_lock:
            if self._dims is None:
                from oscl_core.features.hmp import HMPDictionaries

                probe = FeatureExtractor(HMPDictionaries.load(path))
                self._dims = (probe.rgbd_dim, probe.lidar_dim)
            return self._dims

    # --------------------------------------------------------------- requests
    def in_order(self, robot: int) -> Any:
        """An async context: its value, awaited, waits for the robot's earlier posts."""
        return self.order.turn(robot)

    def rgbd(
        self, rgb: NDArray[np.uint8], depth: NDArray[np.uint16], loc: tuple[int, int] | None
    ) -> Future[NDArray[np.float32]]:
        arrays: dict[str, NDArray[Any]] = {"rgb": rgb, "depth": depth}
        arrays["loc"] = np.asarray(loc if loc is not None else [], dtype=np.int64)
        return self._submit("rgbd", arrays)

    def lidar(self, points: NDArray[np.float32]) -> Future[NDArray[np.float32]]:
        return self._submit("lidar", {"points": points})

    def health(self) -> dict[str, Any]:
        """For ``/healthz``: whether the broker is reachable, its queue, the ready jobs
        and the workers consuming them (as last polled), and why it is not reachable."""
        channel = self._channel
        connected = channel is not None and not channel.is_closed
        with self._lock:
            depth, workers = self._depth, self._consumers
        body: dict[str, Any] = {
            "status": "ok" if connected else "unreachable",
            "queue": self.settings.broker_queue,
            "ready_jobs": depth if connected else None,
            "workers": workers if connected else None,
        }
        if not connected:
            body["problem"] = self._down or "not connected yet"
        return body

    def _retry_after(self, depth: int) -> int:
        per_worker = depth * self._job_s / max(1, self._consumers)
        return int(min(60, max(1, math.ceil(per_worker))))

    def _submit(self, kind: str, arrays: dict[str, NDArray[Any]]) -> Future[NDArray[np.float32]]:
        dictionaries = self._dictionaries()
        bound = self.settings.broker_max_queue
        with self._lock:
            depth = max(self._depth, len(self._pending))
            if depth >= bound:
                raise Unavailable(
                    f"the feature queue holds {depth} jobs (the bound is {bound}); retry later",
                    retry_after=self._retry_after(depth),
                )
            ident = uuid.uuid4().hex
            fut: Future[NDArray[np.float32]] = Future()
            timeout = self.settings.broker_reply_timeout_s
            self._pending[ident] = _Pending(fut, time.monotonic() + timeout)
            self._outbox.append(_Crop(ident, kind, arrays, dictionaries))
            first = len(self._outbox) == 1
        if first:  # else the sender has been woken already and has not taken the outbox
            self._loop.call_soon_threadsafe(self._wake.set)
        return fut

    def _take(self, ident: str) -> _Pending | None:
        """The crop's waiting post, taken (once); its job is done when its last crop is."""
        with self._lock:
            p = self._pending.pop(ident, None)
            if p is None or p.job is None:
                return p
            left = self._unanswered.get(p.job, 0) - 1
            if left > 0:
                self._unanswered[p.job] = left
                return p
            self._unanswered.pop(p.job, None)
        with contextlib.suppress(RuntimeError):  # a loop closed at the very end
            self._loop.call_soon_threadsafe(self._wake.set)  # room for a job
        return p

    def _fail(self, ident: str, exc: Exception) -> None:
        p = self._take(ident)
        if p is not None and not p.future.done():
            p.future.set_exception(exc)

    def _fail_all(self, message: str) -> None:
        with self._lock:
            pending, self._pending = self._pending, {}
            self._outbox.clear()
            self._unanswered.clear()
        for p in pending.values():
            if not p.future.done():
                p.future.set_exception(Unavailable(message))

    # ------------------------------------------------------------ broker loop
    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        self._tasks = [
            self._loop.create_task(self._housekeeping()),
            self._loop.create_task(self._connect_early()),
            self._loop.create_task(self._sender()),
        ]
        self._loop.run_forever()

    async def _connect_early(self) -> None:
        """Connect at start-up, so the first post does not wait for it (a failure waits)."""
        with contextlib.suppress(Unavailable):
            await self._connect()

    async def _connect(self) -> tuple[AbstractChannel, AbstractQueue]:
        async with self._connecting:
            if self._channel is not None and not self._channel.is_closed:
                assert self._reply is not None
                return self._channel, self._reply
            if time.monotonic() < self._retry_at:
                raise Unavailable(self._down)
            try:
                connection = await aio_pika.connect(
                    self.settings.broker_url, timeout=CONNECT_TIMEOUT_S
                )
            except (OSError, TimeoutError, aio_pika.exceptions.AMQPError) as exc:
                self._retry_at = time.monotonic() + RECONNECT_EVERY_S
                self._down = f"the feature broker is unreachable: {type(exc).__name__}: {exc}"
                raise Unavailable(self._down) from exc
            name = self.settings.broker_queue
            try:
                channel = await connection.channel(publisher_confirms=True)
                await channel.declare_queue(name, durable=True, arguments=job_queue_arguments(name))
                await channel.declare_queue(dead_queue(name), durable=True)
                reply = await channel.declare_queue(exclusive=True, auto_delete=True)
                await reply.consume(self._on_reply, no_ack=True)
            except aio_pika.exceptions.AMQPError as exc:
                # e.g. a queue of that name declared otherwise (not a quorum queue).
                await connection.close()
                self._retry_at = time.monotonic() + RECONNECT_EVERY_S
                self._down = f"cannot use the queue {name!r}: {type(exc).__name__}: {exc}"
                raise Unavailable(self._down) from exc
            connection.close_callbacks.add(self._on_close)
            self._connection, self._channel, self._reply = connection, channel, reply
            return channel, reply

    def _on_close(self, connection: Any, exc: BaseException | None = None) -> None:
        if connection is self._connection:
            self._connection = self._channel = self._reply = None
            with self._lock:
                self._depth = 0  # unknown until connected again; a post says why it fails
            self._fail_all(f"lost the connection to the feature broker ({exc}); retry")

    async def _sender(self) -> None:
        """Queue the outbox's crops in jobs, keeping at most one job per consuming worker
        and ``AHEAD`` more (the next for the first worker to finish) in flight: crops that
        come meanwhile wait here, and leave together in the next jobs (``job_sizes``)."""
        while True:
            await self._wake.wait()
            self._wake.clear()
            jobs: list[tuple[str, list[_Crop]]] = []
            with self._lock:
                waiting = [c for c in self._outbox if c.ident in self._pending]
                free = max(1, self._consumers) + AHEAD - len(self._unanswered)
                for size in job_sizes(len(waiting), free):
                    # One set of dictionaries a job: a job ends early where the file changed.
                    key = waiting[0].dictionaries
                    n = next(
                        (i for i, c in enumerate(waiting[:size]) if c.dictionaries != key), size
                    )
                    crops, waiting = waiting[:n], waiting[n:]
                    ident = uuid.uuid4().hex
                    jobs.append((ident, crops))
                    self._unanswered[ident] = len(crops)
                    for c in crops:
                        self._pending[c.ident].job = ident
                self._outbox = waiting
                if waiting and free > len(jobs):
                    self._wake.set()  # cut short at a change of dictionaries: go on
            # Confirmed together; what comes meanwhile is taken in the next round.
            await asyncio.gather(*(self._publish(ident, crops) for ident, crops in jobs))

    async def _publish(self, ident: str, crops: list[_Crop]) -> None:
        try:
            path, digest = crops[0].dictionaries
            body, headers = encode_job(
                [(c.ident, c.kind, c.arrays) for c in crops],
                path,
                digest,
                self.settings.resolution_deg,
            )
            channel, reply = await self._connect()
            message = aio_pika.Message(
                body,
                headers=headers,
                correlation_id=ident,
                reply_to=reply.name,
                delivery_mode=aio_pika.DeliveryMode.PERSISTENT,
                expiration=self.settings.broker_reply_timeout_s,
            )
            self.job_crops.append(len(crops))
            sent = time.time()
            with self._lock:
                waiting = [self._pending.get(c.ident) for c in crops]
            for p in waiting:
                if p is not None:
                    p.sent = sent
            # Confirmed: the job is in the durable queue when this returns.
            await channel.default_exchange.publish(message, routing_key=self.settings.broker_queue)
            confirmed = time.time()
            for p in waiting:
                if p is not None:
                    p.confirmed = confirmed
        except Unavailable as exc:
            for c in crops:
                self._fail(c.ident, exc)
        except Exception as exc:  # a broken channel, a refused publish, an array it cannot carry
            for c in crops:
                self._fail(c.ident, Unavailable(f"could not queue the feature job: {exc}"))

    async def _on_reply(self, message: AbstractIncomingMessage) -> None:
        answered = time.time()
        p = self._take(message.correlation_id or "")
        if p is None or p.future.done():
            return  # a second reply (the job ran twice), or one given up on
        self._job_s = 0.8 * self._job_s + 0.2 * (time.monotonic() - p.t0)
        headers = dict(message.headers or {})
        status = headers.get("status")
        if status == 200:
            extract_ms, job_ms = headers.get("extract_ms"), headers.get("job_extract_ms")
            if isinstance(extract_ms, int | float) and isinstance(job_ms, int | float):
                self.overhead_ms.append(1e3 * (time.monotonic() - p.t0) - float(job_ms))
                self.extract_ms.append(float(extract_ms))
            trace = headers.get("trace")
            if isinstance(trace, list) and len(trace) == len(TRACE) - 4:
                worker = tuple(float(t) / 1e6 for t in trace if isinstance(t, int))
                if len(worker) == len(trace):
                    self.traces.append((p.posted, p.sent, p.confirmed, *worker, answered))
            p.future.set_result(np.frombuffer(message.body, dtype="<f4").astype(np.float32))
        elif status == 422:
            p.future.set_exception(InvalidInputError(_text(headers.get("error"))))
        elif status == 500:
            p.future.set_exception(
                Misconfigured(f"a feature worker: {_text(headers.get('error'))}")
            )
        else:
            p.future.set_exception(Unavailable(f"a feature worker: {_text(headers.get('error'))}"))

    async def _housekeeping(self) -> None:
        while True:
            await asyncio.sleep(POLL_EVERY_S)
            now = time.monotonic()
            with self._lock:
                late = [k for k, p in self._pending.items() if p.deadline < now]
            for k in late:
                self._fail(
                    k,
                    Unavailable(
                        "no feature worker answered within "
                        f"{self.settings.broker_reply_timeout_s:g} s"
                    ),
                )
            if self._outbox:
                self._wake.set()  # the workers polled may be more than when it waited
            channel = self._channel
            if channel is None or channel.is_closed:
                # Reconnect in the background too (at most every RECONNECT_EVERY_S), so
                # that /healthz sees the broker back without waiting for a post.
                with contextlib.suppress(Unavailable):
                    await self._connect()
                continue
            try:
                q = await channel.declare_queue(self.settings.broker_queue, passive=True)
            except Exception:  # the connection's close callback fails what waits
                continue
            result = q.declaration_result
            with self._lock:
                self._depth = int(result.message_count or 0)
                self._consumers = int(result.consumer_count or 0)

    async def _shutdown(self) -> None:
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        connection, self._connection = self._connection, None
        if connection is not None:
            await connection.close()

    def close(self) -> None:
        if not self._thread.is_alive():
            return
        with contextlib.suppress(Exception):  # a broker that does not answer the close
            asyncio.run_coroutine_threadsafe(self._shutdown(), self._loop).result(10)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(10)
        if not self._thread.is_alive():
            self._loop.close()
        self._fail_all("the server is stopping")

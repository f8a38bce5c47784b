"""``oscl worker``: takes feature jobs from RabbitMQ, answers each job's server.

One worker takes one job (one or more crops) at a time (prefetch 1), answers each crop
as soon as it is coded, and acknowledges the job only after every reply (acks late),
on the same channel, which the broker handles in order: it has routed the replies
before it takes the ack. A worker killed mid-job, or before the acknowledgement, leaves
the job to be delivered again, to it or another worker. The crops are coded in a child
process (:mod:`app.worker.extract`) under the time limit, per crop; a child that dies or
runs past it is replaced and the job given back to the queue, which delivers it once
more and then dead-letters it (:mod:`app.worker.protocol`): every worker also reads the
dead letters, queues a job of several crops again as one job per crop, and answers a
job of one crop with a 422 for its object.

A job names the server's dictionaries by their SHA-256; the worker serves it with a set
of that content wherever it finds one (its own ``--dictionaries`` or default set, its
store ``<cache_dir>/dictionaries/<digest>.npz``, the path the job names), and answers it
with a 500 naming the digest where it has none (:mod:`app.worker.extract`).

SIGTERM or SIGINT: no new job is taken, the running one is finished and answered.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import signal
import time
from collections.abc import AsyncIterator
from multiprocessing import get_context
from multiprocessing.connection import Connection
from multiprocessing.process import BaseProcess
from pathlib import Path
from typing import Any

import aio_pika
from aio_pika.abc import AbstractChannel, AbstractIncomingMessage

from ..services.dictionaries import default_dictionaries_path
from ..settings import Settings
from .extract import MISMATCH, REFUSED, own_dictionaries, serve_jobs
from .protocol import crop_ids, dead_queue, job_queue_arguments, split_job

__all__ = ["add_worker_arguments", "run_worker", "work"]

log = logging.getLogger("oscl.worker")
START_TIMEOUT_S = 120.0
LOAD_TIMEOUT_S = 300.0


class Crashed(Exception):
    """The extraction process died or was killed at the time limit during a job."""


def dictionaries_store(settings: Settings) -> Path:
    """The folder of sets a worker finds by digest (``<digest>.npz``)."""
    return settings.cache_dir / "dictionaries"


def own_sets(settings: Settings) -> dict[str, str]:
    """``digest → path`` of the worker's own sets: ``settings.dictionaries`` and the default
    set (shipped, or learned into the cache), each hashed once."""
    paths = [Path(settings.dictionaries)] if settings.dictionaries else []
    paths.append(default_dictionaries_path(settings.cache_dir))
    return own_dictionaries(paths)


class ExtractionProcess:
    """The child process that codes crops; started again after each crash.

    ``own`` and ``store``: where its dictionaries are found by digest (``serve_jobs``).
    """

    def __init__(self, own: dict[str, str] | None = None, store: Path | None = None) -> None:
        self._proc: BaseProcess | None = None
        self._conn: Connection | None = None
        self.starts = 0
        self.own = dict(own or {})
        self.store = store

    def _start(self) -> Connection:
        ctx = get_context("spawn")
        mine, theirs = ctx.Pipe()
        proc = ctx.Process(
            target=serve_jobs,
            args=(theirs, self.own, self.store),
            daemon=True,
            name="oscl-extract",
        )
        proc.start()
        theirs.close()
        if not mine.poll(START_TIMEOUT_S):
            proc.kill()
            raise RuntimeError(f"the extraction process did not start in {START_TIMEOUT_S} s")
        _, pid = mine.recv()  # ("ready", pid)
        self._proc, self._conn = proc, mine
        self.starts += 1
        log.info("extraction process started", extra={"pid": pid, "starts": self.starts})
        return mine

    def _stop(self) -> None:
        proc, conn = self._proc, self._conn
        self._proc = self._conn = None
        if conn is not None:
            conn.close()
        if proc is not None:
            if proc.is_alive():
                proc.kill()
            proc.join(10)

    async def run(
        self, body: bytes, headers: dict[str, Any], crops: int, limit_s: float
    ) -> AsyncIterator[tuple[int, Any, int, float, tuple[float, ...]]]:
        """Per crop of the job, as each is done: (status, feature bytes or message,
        dictionary loads so far, extraction ms, wall-clock stamps: the job handed to the
        pipe, received there, the crop's extraction begun and ended, its answer read
        back here; empty where no crop ran); a job that cannot run here gives the same
        (status, message) for each crop. The time limit is per crop.

        The event loop itself waits on the pipe (no thread in between: each hand-off
        costs a scheduling delay on a busy machine). Raises :class:`Crashed`.
        """
        conn = self._conn if self._proc is not None and self._proc.is_alive() else None
        if conn is None:
            self._stop()
            conn = await asyncio.to_thread(self._start)
        done = 0
        try:
            piped = time.time()
            conn.send((body, headers))
            wait = limit_s
            while done < crops:
                if not await _readable(conn, wait):
                    self._stop()
                    if wait == limit_s:
                        raise Crashed(f"ran past the time limit of {limit_s:g} s")
                    raise Crashed(f"loading its dictionaries took over {LOAD_TIMEOUT_S:g} s")
                reply = conn.recv()
                if reply[0] in ("loading", "loaded"):  # a new set's load is not the job's time
                    wait = LOAD_TIMEOUT_S if reply[0] == "loading" else limit_s
                    continue
                wait = limit_s
                if reply[0] == "job":
                    _, status, message, loads = reply
                    for _ in range(crops - done):
                        done += 1
                        yield int(status), message, int(loads), 0.0, ()
                    return
                _, status, payload, loads, ms, child = reply
                done += 1
                yield int(status), payload, int(loads), float(ms), (piped, *child, time.time())
        except (EOFError, OSError, BrokenPipeError) as exc:
            proc = self._proc
            if proc is not None:  # gone: reaped at once, so its exit code can be told
                await asyncio.to_thread(proc.join, 5)
            code = proc.exitcode if proc is not None else None
            self._stop()
            raise Crashed(f"the extraction process died (exit code {code})") from exc
        finally:
            if done < crops:  # left early: the process may still be busy with this job
                self._stop()

    def close(self) -> None:
        self._stop()


async def _readable(conn: Connection, timeout: float) -> bool:
    """Whether ``conn`` has something to read (or was closed) within ``timeout`` s."""
    if conn.poll():
        return True
    loop = asyncio.get_running_loop()
    ready: asyncio.Future[None] = loop.create_future()
    fd = conn.fileno()

    def wake() -> None:
        if not ready.done():
            ready.set_result(None)

    loop.add_reader(fd, wake)
    try:
        await asyncio.wait_for(ready, timeout)
        return True
    except TimeoutError:
        return False
    finally:
        loop.remove_reader(fd)


async def _reply(
    channel: AbstractChannel,
    reply_to: str | None,
    crop: str,
    status: int,
    payload: Any,
    extract_ms: float = 0.0,
    job_extract_ms: float = 0.0,
    stamps: tuple[float, ...] = (),
) -> None:
    """Publish a crop's reply: returns once it is written to the broker's connection (on
    a channel with publisher confirms, once the broker confirmed it). ``stamps``: the
    wall clock at the job's delivery here and through its extraction (``trace`` in the
    reply, with the moment it is published last)."""
    if not reply_to:
        return
    if status == 200:
        headers: dict[str, Any] = {
            "status": 200,
            "extract_ms": round(extract_ms, 3),
            "job_extract_ms": round(job_extract_ms, 3),
        }
        if stamps:  # µs integers: AMQP's table floats are single precision
            headers["trace"] = [round(1e6 * t) for t in (*stamps, time.time())]
        msg = aio_pika.Message(payload, headers=headers, correlation_id=crop)
    else:
        msg = aio_pika.Message(
            b"", headers={"status": status, "error": str(payload)}, correlation_id=crop
        )
    # Not mandatory: a reply queue that is gone means its server gave the post up.
    await channel.default_exchange.publish(msg, routing_key=reply_to, mandatory=False)


def _original_expiration(headers: dict[str, Any], default_s: float) -> float:
    """Seconds a dead-lettered job had to live when it was queued (RabbitMQ moves its
    ``expiration`` into ``x-death``), else ``default_s``."""
    deaths = headers.get("x-death")
    for death in deaths if isinstance(deaths, list) else []:
        value = death.get("original-expiration") if isinstance(death, dict) else None
        if isinstance(value, bytes | bytearray):
            value = value.decode(errors="replace")
        try:
            return max(1.0, float(str(value)) / 1e3)
        except ValueError:
            continue
    return default_s


async def work(settings: Settings, stop: asyncio.Event) -> None:
    """Serve jobs until ``stop`` is set (the running job is finished first)."""
    assert settings.broker_url is not None
    queue_name = settings.broker_queue
    limit = settings.job_time_limit_s
    own = await asyncio.to_thread(own_sets, settings)
    if settings.dictionaries and str(settings.dictionaries) not in own.values():
        log.warning(
            "the worker's dictionaries file is not readable: its jobs are looked for elsewhere",
            extra={"dictionaries": str(settings.dictionaries)},
        )
    store = dictionaries_store(settings)
    extractor = ExtractionProcess(own, store)
    busy = asyncio.Lock()
    done = 0

    async def on_job(job: AbstractIncomingMessage) -> None:
        nonlocal done
        headers = dict(job.headers or {})
        count = headers.get("x-delivery-count")
        delivery = count if isinstance(count, int) else 0
        ident = job.correlation_id
        delivered = time.time()
        try:
            crops = crop_ids(headers)
        except ValueError as exc:
            log.warning("job dropped: nobody to answer", extra={"job": ident, "reason": str(exc)})
            await job.ack()
            return
        async with busy:
            log.info(
                "job started",
                extra={"job": ident, "crops": len(crops), "delivery": delivery + 1},
            )
            t0 = time.perf_counter()
            replies: list[asyncio.Task[None]] = []
            statuses: list[int] = []
            job_ms, loads = 0.0, 0
            try:
                # Each crop is answered as soon as it is done, while the next is coded.
                async for status, payload, loads, ms, stamps in extractor.run(  # noqa: B007
                    job.body, headers, len(crops), limit
                ):
                    job_ms += ms
                    crop = crops[len(statuses)]
                    statuses.append(status)
                    trace = (delivered, *stamps) if stamps else ()
                    replies.append(
                        asyncio.create_task(
                            _reply(channel, job.reply_to, crop, status, payload, ms, job_ms, trace)
                        )
                    )
                    if status == MISMATCH and len(statuses) == 1:  # once per job
                        log.warning(
                            "job refused: this worker has not the server's dictionaries",
                            extra={
                                "job": ident,
                                "digest": headers.get("digest"),
                                "reason": payload,
                            },
                        )
            except Crashed as exc:
                await asyncio.gather(*replies, return_exceptions=True)
                log.warning(
                    "job crashed its extraction process; given back to the queue",
                    extra={
                        "job": ident,
                        "delivery": delivery + 1,
                        "crops_answered": len(statuses),
                        "reason": str(exc),
                    },
                )
                await job.reject(requeue=True)
                return
            # Every reply written, then the ack, on the same channel: the broker handles
            # a channel's frames in order, so it has routed the replies to their queue
            # before it takes the ack. No confirm is awaited (it would add a round trip
            # between jobs, while the extraction process waits, and a transient reply it
            # confirmed is no safer).
            await asyncio.gather(*replies)
            await job.ack()
            done += 1
            log.info(
                "job done",
                extra={
                    "job": ident,
                    "crops": len(crops),
                    "status": statuses[0] if len(set(statuses)) == 1 else statuses,
                    "delivery": delivery + 1,
                    "ms": round(1e3 * (time.perf_counter() - t0), 1),
                    "extract_ms": round(job_ms, 1),
                    "dictionary_loads": loads,
                    "jobs_done": done,
                },
            )

    async def on_dead(job: AbstractIncomingMessage) -> None:
        headers = dict(job.headers or {})
        reason = str(headers.get("x-first-death-reason", ""))
        if reason == "expired":  # an expired job's server no longer waits for it
            await job.ack()
            return
        try:
            crops = crop_ids(headers)
        except ValueError:
            crops = []
        if len(crops) > 1:
            try:
                parts = split_job(job.body, headers)
            except ValueError:
                parts = []
            if parts:
                # One poison crop must not fail its neighbours: each crop gets a job (and
                # its two deliveries) of its own. Confirmed before the dead letter is acked.
                ttl = _original_expiration(headers, settings.broker_reply_timeout_s)
                for (body, part_headers), crop in zip(parts, crops, strict=True):
                    message = aio_pika.Message(
                        body,
                        headers=part_headers,
                        correlation_id=crop,
                        reply_to=job.reply_to,
                        delivery_mode=aio_pika.DeliveryMode.PERSISTENT,
                        expiration=ttl,
                    )
                    await dead_channel.default_exchange.publish(message, routing_key=queue_name)
                log.warning(
                    "a job that crashed workers twice is split into one job per crop",
                    extra={"job": job.correlation_id, "crops": len(crops)},
                )
                await job.ack()
                return
        refusal = (
            "feature extraction of this object crashed a feature worker twice "
            f"(or ran past the job time limit of {limit:g} s twice); it is not retried"
        )
        for crop in crops:
            await _reply(dead_channel, job.reply_to, crop, REFUSED, refusal)
        log.warning("poison job answered with 422", extra={"job": job.correlation_id})
        await job.ack()

    connection = await aio_pika.connect_robust(settings.broker_url)
    try:
        # Jobs and their replies on one channel (no publisher confirms: see on_job); the
        # dead letters on another, whose split jobs must be confirmed in the durable queue
        # before the dead letter is acknowledged.
        channel = await connection.channel(publisher_confirms=False)
        await channel.set_qos(prefetch_count=1)
        queue = await channel.declare_queue(
            queue_name, durable=True, arguments=job_queue_arguments(queue_name)
        )
        dead_channel = await connection.channel(publisher_confirms=True)
        await dead_channel.set_qos(prefetch_count=1)
        dead = await dead_channel.declare_queue(dead_queue(queue_name), durable=True)
        tags = [await queue.consume(on_job), await dead.consume(on_dead)]
        sets = ", ".join(f"{p} ({d[:12]}…)" for d, p in own.items()) or "none"
        log.info(
            "worker ready",
            extra={"queue": queue_name, "time_limit_s": limit, "dictionaries": sets},
        )
        await stop.wait()
        log.info("worker stopping: no new job is taken", extra={"busy": busy.locked()})
        await queue.cancel(tags[0])
        await dead.cancel(tags[1])
        async with busy:  # the running job is answered and acknowledged
            pass
        log.info("worker stopped", extra={"jobs_done": done})
    finally:
        await connection.close()
        extractor.close()


def add_worker_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--broker-url",
        help="AMQP URL of the RabbitMQ to take jobs from (default $OSCL_BROKER_URL)",
    )
    p.add_argument("--queue", help="the job queue (default $OSCL_BROKER_QUEUE or oscl.features)")
    p.add_argument(
        "--dictionaries",
        help="a copy of the servers' HMP dictionaries, at any path (default "
        "$OSCL_DICTIONARIES); jobs find a set by its SHA-256, here, in "
        "<cache_dir>/dictionaries/<sha256>.npz or at the path the job names",
    )
    p.add_argument(
        "--time-limit",
        type=float,
        help="seconds one job may take (default $OSCL_JOB_TIME_LIMIT_S or 60)",
    )


def run_worker(args: argparse.Namespace) -> int:
    """``oscl worker``: serve jobs until SIGTERM / SIGINT."""
    from ..logs import configure_logging

    overrides: dict[str, Any] = {}
    if args.broker_url:
        overrides["broker_url"] = args.broker_url
    if args.queue:
        overrides["broker_queue"] = args.queue
    if args.time_limit is not None:
        overrides["job_time_limit_s"] = args.time_limit
    if getattr(args, "dictionaries", None):
        overrides["dictionaries"] = args.dictionaries
    settings = Settings(**overrides)
    configure_logging(settings.log_level, settings.log_format)
    if not settings.broker_url:
        log.error("oscl worker needs a broker: set OSCL_BROKER_URL or pass --broker-url")
        return 2

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)
        await work(settings, stop)

    try:
        asyncio.run(main())
    except (OSError, aio_pika.exceptions.AMQPError) as exc:
        log.error("the broker is unreachable", extra={"error": f"{type(exc).__name__}: {exc}"})
        return 1
    return 0

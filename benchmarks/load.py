"""The load test of issue 6: robots posting for minutes, supervisors answering, a listener.

    python benchmarks/load.py --store both                      # 300 s on SQLite, then PostgreSQL
    python benchmarks/load.py --store sqlite --duration 20 --json load.json
    python benchmarks/load.py --store postgres --robots 8 --supervisors 2 --dim 2000 --batch 16

For each store the benchmark starts its own ``oscl serve`` (a temporary data
directory; for ``postgres`` a fresh database on ``--postgres``, dropped at the
end), makes a robot key and one account per supervisor with the CLI, posts a few
warm-up objects (kernels compile off the clock), then for ``--duration`` seconds:

- ``--robots`` closed-loop robots (asyncio, one ``httpx.AsyncClient`` and one
  connection each) post one object per request (``--batch N``: N per
  ``/objects/batch`` request) and send the next as soon as the last is
  acknowledged, which is the highest rate the machine sustains. The objects are
  one seeded stream of clustered unit vectors (``oscl_core.evaluation.synthetic``,
  ``--classes`` classes, as in ``service.py``), each with a unique ``source_ref``
  and its class as ``ground_truth``, so new centers, and with them queries, keep
  appearing all along;
- ``--supervisors`` supervisors lease the most valuable query
  (``POST /queries/next``) and answer it with its center's true class, again and
  again (a short pause when the queue is empty);
- a WebSocket client, subscribed to ``/api/v1/events`` from before the first
  post, stamps every ``object.created`` event as it arrives;
- every 5 s the server's resident memory (``VmRSS`` of the process and of its
  children, the feature workers) and CPU time are read from ``/proc``.

Printed per store (``--json FILE`` writes the same figures and the 5 s samples):

- per 30 s window (``--window``) and overall: objects acknowledged, objects/s,
  acknowledgement latency p50 / p99 / max (a request's send to its 201), queries
  raised, answers made, server RSS at the window's end and the RSS it added per
  object acknowledged in the window (``B/obj``; overall: after warm-up), and the
  server's CPU milliseconds per object acknowledged in the window (answers and
  pushes included); a slowdown over time shows as falling objects/s or rising
  p99 in the later windows, a leak as ``B/obj`` rising above the vector's size;
- answers: how many, the answer's HTTP latency and the lease's, answers refused
  with 409 (the center was dissolved between lease and answer), empty polls;
- WebSocket delivery: time from the robot's 201 to the matching
  ``object.created`` on the socket (negative when the event arrived first; both
  leave the server after the same commit), p50 / p99 / max;
- memory: the server keeps every feature vector in memory (``dim`` × 4 bytes
  each), so RSS grows with the stored objects by design. Reported is RSS after
  warm-up (60 s, or a third of a shorter run) and at the end, the bytes added per
  object stored in between (and the least-squares slope over the samples), and
  what is left beyond the vector: that is the leak signal;
- the store's size at the end (SQLite file + WAL; ``pg_database_size``) and the
  CPU seconds of the server, of this client and of its data generator.

Then the checks, one PASS / FAIL line each (exit status 1 on any FAIL): every
request acknowledged; every acknowledged ``source_ref`` stored exactly once, under
its acknowledged id, and no stored object that was not acknowledged (every object
fetched with ``GET /objects?after=&limit=``); object ids contiguous; one
``object.created`` in the event log per object (read from the store itself); one
``object.created`` on the WebSocket per acknowledged object; every acknowledged
answer stored with its label and supervisor.

The data generator is a separate process (seeded; its bodies are JSON written
with the vector's entries as integers times 10⁻⁷, the same values as
``service.py``'s seven decimals, for a third of the CPU): it works ahead into a
bounded queue, so encoding never holds this process's GIL while latencies are
timed, and its CPU time is printed. Client, generator and server share the
machine's cores.

Why ``--dim 2000`` by default: it is ``service.py``'s dimension (the figures
compare), the body (~20 KB) and the vector kept in memory (8 KB) are a real part
of each object's cost, and the graph stays small enough over 5 minutes that the
insertion does not take over. An exemplar insertion scans every center, and
centers grow with the stream (~2.3 % of the objects on this stream, as in the
paper's), so its cost grows linearly: alone, one kernel thread, d = 2,000, it
took 0.67 ms at 10,000 objects and 1.72 ms at 60,000. The 20 s development runs
(both stores, the 2-core machine busy at load average 5-6) acknowledged 94-109
objects/s, with the server at ~5 ms of CPU per object (answers and pushes
included): 300 s at that rate is ~30,000 objects, last insertions ~1.1 ms, a
fifth of the server's time. A quiet machine (``service.py``: ~410 objects/s of
single posts) would reach ~100,000 objects, last insertions ~2.5 ms, about half
the server's time in the last minute; the ``CPU ms/obj`` column shows that
growth window by window, apart from a slowdown of the service itself. A smaller
dimension buys little: the same insertion measured in CPU time (same load, 10,000
→ 30,000 objects) went 0.78 → 1.07 ms at d = 2,000, 0.47 → 0.66 ms at 1,000 and
0.32 → 0.44 ms at 500, and a server that is faster per object also stores more
objects in 300 s. Memory and disk at 120,000 objects: ~1.4 GiB of server RSS
(vectors 0.9 GiB), ~1.1 GiB of SQLite file or ~1.5 GiB of PostgreSQL database,
well within the 24 GiB machine.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import multiprocessing
import os
import platform
import queue
import sqlite3
import sys
import time
from collections import Counter, deque
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from multiprocessing.context import SpawnProcess
from multiprocessing.queues import Queue as ProcessQueue
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from _live import (
    API,
    DECIMALS,
    RETRY_503,
    WARM_UP_OBJECTS,
    BenchError,
    Server,
    bearer_token,
    cpu_seconds,
    fresh_database,
    latency_stats,
    process_tree,
    refusal,
    rss_bytes,
    start_server,
    stop_task,
    warm_up,
    ws_url,
)
from numpy.typing import NDArray

STORES = ("sqlite", "postgres")
DEFAULT_DIM = 2000
WINDOW_S = 30.0
SAMPLE_S = 5.0
WARM_S = 60.0
CHUNK = 256  # objects per generator message
AHEAD_CHUNKS = 16  # the generator's lead: 4,096 objects, ~80 MB of bodies at d = 2,000
STREAM_LENGTH = 1 << 22  # labels drawn up front by the generator; far more than 5 minutes need
IDLE_S = 0.05  # a supervisor's pause when no query is free
ERROR_PAUSE_S = 0.1  # after a failed request, before the next
CATCH_UP_S = 30.0  # how long the listener may lag behind the last acknowledgement
PG_ADMIN = "postgresql://postgres@127.0.0.1:5432/postgres"
MIB = 2**20


# --------------------------------------------------------------------------- the data


def vector_body(x: NDArray[Any], stream: str, ref: str, truth: str) -> bytes:
    """The ``ObjectCreate`` JSON of one vector, entries as integers times 10⁻⁷.

    The values are those of ``np.round(x, 7)`` (``service.py``'s bodies); writing
    integers with an exponent takes a third of the time of Python's float repr.

    >>> vector_body(np.array([0.5, -0.123456789, 0.0], np.float32), "s", "r-1", "c2")
    b'{"features":[5000000e-7,-1234568e-7,0e-7],"stream":"s","source_ref":"r-1","ground_truth":"c2"}'
    """
    q = np.rint(x.astype(np.float64) * 10**DECIMALS).astype(np.int64).tolist()
    exp = f"e-{DECIMALS}"
    features = (exp + ",").join(map(str, q)) + exp
    meta = json.dumps(
        {"stream": stream, "source_ref": ref, "ground_truth": truth}, separators=(",", ":")
    )
    return f'{{"features":[{features}],{meta[1:]}'.encode()


def batch_body(bodies: Sequence[bytes]) -> bytes:
    """``{"objects": [...]}`` around single-object bodies.

    >>> batch_body([b'{"a":1}', b'{"a":2}'])
    b'{"objects":[{"a":1},{"a":2}]}'
    """
    return b'{"objects":[' + b",".join(bodies) + b"]}"


def _generate(
    out: ProcessQueue[tuple[int, list[bytes], list[int]]],
    d: int,
    classes: int,
    seed: int,
    stream: str,
    tag: str,
) -> None:
    """The generator process: ``(first index, bodies, classes)`` chunks, until terminated."""
    from threadpoolctl import threadpool_limits

    from oscl_core.evaluation.synthetic import stream_chunks

    start = 0
    # One BLAS thread: a spinning pool would compete with the server for the cores.
    with threadpool_limits(1, user_api="blas"):
        chunks = stream_chunks(STREAM_LENGTH, d, n_classes=classes, seed=seed, chunk=CHUNK)
        for X, y in chunks:
            labels = y.tolist()
            bodies = [
                vector_body(x, stream, f"{tag}-{start + k}", f"class{c}")
                for k, (x, c) in enumerate(zip(X, labels, strict=True))
            ]
            out.put((start, bodies, labels))
            start += len(bodies)


class Feed:
    """This process's side of the generator: bodies in stream order, and every class drawn."""

    def __init__(self, d: int, classes: int, seed: int, stream: str, tag: str) -> None:
        ctx = multiprocessing.get_context("spawn")
        self._queue: ProcessQueue[tuple[int, list[bytes], list[int]]] = ctx.Queue(AHEAD_CHUNKS)
        self.process: SpawnProcess = ctx.Process(
            target=_generate,
            args=(self._queue, d, classes, seed, stream, tag),
            name="oscl-load-generator",
            daemon=True,
        )
        self.process.start()
        self.labels: list[int] = []
        self.waited_s = 0.0
        self._items: deque[tuple[int, bytes]] = deque()
        self._more = asyncio.Event()
        self.cpu_s: float | None = None

    def _get(self) -> tuple[int, list[bytes], list[int]] | None:
        try:
            return self._queue.get(timeout=1.0)
        except queue.Empty:
            return None

    async def run(self, low: int) -> None:
        """Keep at least ``low`` bodies here (a background task)."""
        loop = asyncio.get_running_loop()
        while True:
            if len(self._items) >= low:
                await asyncio.sleep(0.005)
                continue
            got = await loop.run_in_executor(None, self._get)
            if got is None:
                if not self.process.is_alive():
                    raise BenchError(f"the data generator exited ({self.process.exitcode})")
                continue
            start, bodies, labels = got
            assert start == len(self.labels), "generator chunks out of order"
            self.labels.extend(labels)
            self._items.extend(zip(range(start, start + len(bodies)), bodies, strict=True))
            self._more.set()

    @property
    def buffered(self) -> int:
        return len(self._items)

    async def take(self, n: int) -> list[tuple[int, bytes]]:
        """The next ``n`` (index, body) pairs, waiting for the generator if it fell behind."""
        out: list[tuple[int, bytes]] = []
        while len(out) < n:
            if not self._items:
                t0 = time.perf_counter()
                self._more.clear()
                await self._more.wait()
                self.waited_s += time.perf_counter() - t0
                continue
            out.append(self._items.popleft())
        return out

    def close(self) -> None:
        """Stop the generator (its CPU time is read first); idempotent."""
        if self.process.exitcode is not None:
            return
        pid = self.process.pid
        if pid is not None:
            self.cpu_s = cpu_seconds(pid)
        self.process.terminate()
        self.process.join(10)
        self._queue.cancel_join_thread()
        self._queue.close()


# --------------------------------------------------------------------------- the record


@dataclass
class Answer:
    query_id: int
    label: str
    supervisor: str
    done: float
    seconds: float


@dataclass
class Sample:
    t: float
    rss: int
    rss_children: int
    cpu_s: float
    objects: int
    answers: int


@dataclass
class Record:
    """Everything the clients saw, in ``time.perf_counter`` seconds."""

    t0: float = 0.0
    t_end: float = 0.0
    # per request: sent, acknowledged, objects in it
    sent: list[float] = field(default_factory=list)
    acked: list[float] = field(default_factory=list)
    sizes: list[int] = field(default_factory=list)
    # per acknowledged object, by stream index
    object_id: dict[int, int] = field(default_factory=dict)
    ack_at: dict[int, float] = field(default_factory=dict)
    sent_at: dict[int, float] = field(default_factory=dict)
    index_of: dict[int, int] = field(default_factory=dict)
    queries_at: list[float] = field(default_factory=list)
    centers: int = 0
    unacknowledged: set[int] = field(default_factory=set)
    errors: Counter[str] = field(default_factory=Counter)
    retried_503: int = 0
    # supervisors
    answers: list[Answer] = field(default_factory=list)
    lease_s: list[float] = field(default_factory=list)
    empty_polls: int = 0
    refused: Counter[str] = field(default_factory=Counter)
    truth_lookups: int = 0
    # the WebSocket
    created_at: dict[int, float] = field(default_factory=dict)
    ws_duplicates: int = 0
    ws_messages: int = 0
    ws_reconnects: int = 0
    # the server, every SAMPLE_S
    samples: list[Sample] = field(default_factory=list)

    def acknowledge(
        self, t0: float, t1: float, items: list[tuple[int, bytes]], acks: list[dict[str, Any]]
    ) -> None:
        self.sent.append(t0)
        self.acked.append(t1)
        self.sizes.append(len(items))
        for (i, _), a in zip(items, acks, strict=True):
            oid = int(a["id"])
            self.object_id[i] = oid
            self.index_of[oid] = i
            self.ack_at[i] = t1
            self.sent_at[i] = t0
            self.centers += a.get("role") == "center"
            if a.get("query_id") is not None:
                self.queries_at.append(t1)


# --------------------------------------------------------------------------- the clients


async def _post(
    client: httpx.AsyncClient, route: str, body: bytes, n: int, rec: Record
) -> list[dict[str, Any]] | str:
    """The acknowledgements of one request, or why there are none (retrying 503)."""
    for attempt in range(len(RETRY_503) + 1):
        try:
            response = await client.post(
                route, content=body, headers={"Content-Type": "application/json"}
            )
        except httpx.TransportError as exc:
            return type(exc).__name__
        if response.status_code == 503 and attempt < len(RETRY_503):
            rec.retried_503 += 1
            await asyncio.sleep(RETRY_503[attempt])
            continue
        if response.status_code in (401, 403):
            raise refusal(response, f"POST {route}")
        if response.status_code not in (200, 201):
            return f"{response.status_code} {response.text[:120]}"
        doc = response.json()
        acks: list[dict[str, Any]] = doc["data"] if route.endswith("/batch") else [doc]
        if len(acks) != n:
            return f"{len(acks)} acknowledgements for {n} objects"
        return acks
    raise AssertionError("unreachable")  # pragma: no cover


async def _robot(server: Server, feed: Feed, rec: Record, *, batch: int, deadline: float) -> None:
    route = f"{API}/objects/batch" if batch > 1 else f"{API}/objects"
    limits = httpx.Limits(max_connections=1, max_keepalive_connections=1)
    async with server.robot(timeout=60.0, limits=limits) as client:
        while time.perf_counter() < deadline:
            items = await feed.take(batch)
            body = items[0][1] if batch == 1 else batch_body([b for _, b in items])
            t0 = time.perf_counter()
            got = await _post(client, route, body, len(items), rec)
            t1 = time.perf_counter()
            if isinstance(got, str):
                rec.errors[got] += 1
                rec.unacknowledged.update(i for i, _ in items)
                _alive(server)
                await asyncio.sleep(ERROR_PAUSE_S)
            else:
                rec.acknowledge(t0, t1, items, got)


def _alive(server: Server) -> None:
    """Raise if the server started here has exited (no point in posting on)."""
    if server.process is not None and server.process.poll() is not None:
        raise BenchError(f"oscl serve exited with {server.process.returncode} during the run")


async def _truth(client: httpx.AsyncClient, object_id: int, feed: Feed, rec: Record) -> str:
    """The center's class: known from its acknowledgement, else asked of the server."""
    i = rec.index_of.get(object_id)
    if i is not None:
        return f"class{feed.labels[i]}"
    # Leased before its robot read the 201 (both follow the same commit).
    rec.truth_lookups += 1
    response = await client.get(f"{API}/objects/{object_id}")
    if response.status_code != 200:
        raise refusal(response, f"GET {API}/objects/{object_id}")
    return str(response.json()["ground_truth"])


async def _supervisor(
    server: Server, name: str, stream: str, feed: Feed, rec: Record, *, deadline: float
) -> None:
    assert server.password is not None
    async with httpx.AsyncClient(base_url=server.url, timeout=60.0) as client:
        token = await bearer_token(client, name, server.password)
        client.headers["Authorization"] = f"Bearer {token}"
        while time.perf_counter() < deadline:
            try:
                await _lease_and_answer(client, name, stream, feed, rec)
            except httpx.TransportError as exc:
                rec.refused[type(exc).__name__] += 1
                _alive(server)
                await asyncio.sleep(ERROR_PAUSE_S)


async def _lease_and_answer(
    client: httpx.AsyncClient, name: str, stream: str, feed: Feed, rec: Record
) -> None:
    """One supervisor's turn: lease the best query, answer it with its center's class."""
    t0 = time.perf_counter()
    response = await client.post(f"{API}/queries/next", params={"stream": stream})
    t1 = time.perf_counter()
    if response.status_code == 204:
        rec.empty_polls += 1
        await asyncio.sleep(IDLE_S)
        return
    if response.status_code in (401, 403):
        raise refusal(response, f"POST {API}/queries/next as {name}")
    if response.status_code != 200:
        rec.refused[f"lease {response.status_code}"] += 1
        await asyncio.sleep(IDLE_S)
        return
    rec.lease_s.append(t1 - t0)
    q = response.json()
    label = await _truth(client, int(q["object_id"]), feed, rec)
    t2 = time.perf_counter()
    response = await client.post(f"{API}/queries/{q['id']}/answer", json={"label": label})
    t3 = time.perf_counter()
    if response.status_code == 200:
        rec.answers.append(Answer(int(q["id"]), label, name, t3, t3 - t2))
    elif response.status_code in (401, 403):
        raise refusal(response, f"POST {API}/queries/{q['id']}/answer as {name}")
    else:
        # 409: the clusterer dissolved the center between the lease and the answer.
        rec.refused[f"answer {response.status_code}"] += 1


async def _listen(server: Server, token: str, rec: Record, ready: asyncio.Event) -> None:
    """Stamp every ``object.created``; after a cut-off, resume from the last event id."""
    import websockets

    after: int | None = None
    while True:
        url = f"{ws_url(server.url)}{API}/events"
        if after is not None:
            url += f"?after={after}"
        try:
            async with websockets.connect(
                url,
                additional_headers={"Authorization": f"Bearer {token}"},
                max_size=64 * MIB,
                open_timeout=10,
            ) as ws:
                async for raw in ws:
                    t = time.perf_counter()
                    msg = json.loads(raw)
                    kind = msg.get("type")
                    if kind == "ready":
                        if after is None:
                            after = msg.get("last_event_id") or 0
                        ready.set()
                        continue
                    rec.ws_messages += 1
                    after = max(after or 0, int(msg["id"]))
                    if kind == "object.created":
                        oid = int(msg["data"]["id"])
                        if oid in rec.created_at:
                            rec.ws_duplicates += 1
                        else:
                            rec.created_at[oid] = t
        except (OSError, websockets.exceptions.WebSocketException) as exc:
            if not ready.is_set():
                raise BenchError(f"WebSocket {API}/events: {type(exc).__name__}: {exc}") from None
        rec.ws_reconnects += 1
        await asyncio.sleep(0.2)


def _sample(pid: int, rec: Record) -> Sample:
    pids = process_tree(pid)
    rss = {p: rss_bytes(p) or 0 for p in pids}
    cpu = sum(cpu_seconds(p) or 0.0 for p in pids)
    return Sample(
        t=time.perf_counter() - rec.t0,
        rss=sum(rss.values()),
        rss_children=sum(v for p, v in rss.items() if p != pid),
        cpu_s=cpu,
        objects=len(rec.object_id),
        answers=len(rec.answers),
    )


async def _sampler(pid: int, rec: Record, stop: asyncio.Event) -> None:
    k = 0
    while not stop.is_set():
        rec.samples.append(await asyncio.to_thread(_sample, pid, rec))
        k += 1
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), rec.t0 + k * SAMPLE_S - time.perf_counter())


async def _caught_up(rec: Record, timeout: float) -> bool:
    """Wait until the socket has delivered every acknowledged object's event."""
    deadline = time.perf_counter() + timeout
    want = set(rec.index_of)
    while time.perf_counter() < deadline:
        if want <= rec.created_at.keys():
            return True
        await asyncio.sleep(0.1)
    return False


async def load(
    server: Server, feed: Feed, args: argparse.Namespace, stream: str
) -> tuple[Record, bool]:
    """The timed part: robots, supervisors, the listener and the sampler together."""
    assert server.process is not None
    rec = Record()
    feeding = asyncio.create_task(feed.run(low=max(4 * CHUNK, 2 * args.robots * args.batch)))
    try:
        async with httpx.AsyncClient(base_url=server.url, timeout=60.0) as c:
            assert server.username is not None
            assert server.password is not None
            token = await bearer_token(c, server.username, server.password)
        ready = asyncio.Event()
        listening = asyncio.create_task(_listen(server, token, rec, ready))
        await asyncio.wait_for(ready.wait(), 30.0)
        while feed.buffered < 2 * CHUNK:  # a head start before the clock
            await asyncio.sleep(0.05)
        stop = asyncio.Event()
        rec.t0 = time.perf_counter()
        deadline = rec.t0 + args.duration
        sampling = asyncio.create_task(_sampler(server.process.pid, rec, stop))
        await asyncio.gather(
            *(
                _robot(server, feed, rec, batch=args.batch, deadline=deadline)
                for _ in range(args.robots)
            ),
            *(
                _supervisor(server, name, stream, feed, rec, deadline=deadline)
                for name in server.supervisors
            ),
        )
        rec.t_end = time.perf_counter()
        caught_up = await _caught_up(rec, CATCH_UP_S)
        stop.set()
        await sampling
        rec.samples.append(_sample(server.process.pid, rec))
        await stop_task(listening)
    finally:
        await stop_task(feeding)
    return rec, caught_up


# --------------------------------------------------------------------------- after the run


def _pages(client: httpx.Client, route: str, params: dict[str, Any], *, key: str) -> list[Any]:
    """Every item of a paged list (``after`` = last id, or ``offset``)."""
    out: list[Any] = []
    while True:
        page = {**params, "limit": 1000}
        if key == "after":
            page["after"] = out[-1]["id"] if out else 0
        else:
            page["offset"] = len(out)
        response = client.get(route, params=page)
        if response.status_code != 200:
            raise refusal(response, f"GET {route}")
        data = response.json()["data"]
        out.extend(data)
        if len(data) < 1000:
            return out


def _store_contents(server: Server, stream: str) -> dict[str, Any]:
    """Every stored object and every answered query of ``stream``, through the API."""
    assert server.username is not None
    assert server.password is not None
    with httpx.Client(base_url=server.url, timeout=120.0) as c:
        response = c.post(
            f"{API}/auth/token", data={"username": server.username, "password": server.password}
        )
        if response.status_code != 200:
            raise refusal(response, f"POST {API}/auth/token")
        c.headers["Authorization"] = f"Bearer {response.json()['access_token']}"
        objects = _pages(c, f"{API}/objects", {}, key="after")
        answered = _pages(
            c, f"{API}/queries", {"status": "answered", "stream": stream}, key="offset"
        )
        stats = c.get(f"{API}/stats").json()
    return {"objects": objects, "answered": answered, "stats": stats}


def _event_log(store: str, server: Server, dsn: str | None) -> list[int]:
    """Object ids of every ``object.created`` in the store's event log, read directly."""
    sql = "SELECT data FROM events WHERE type = 'object.created'"
    if store == "sqlite":
        assert server.data_dir is not None
        uri = f"file:{server.data_dir / 'oscl.db'}?mode=ro"
        with contextlib.closing(sqlite3.connect(uri, uri=True)) as conn:
            rows = conn.execute(sql).fetchall()
    else:
        import psycopg

        assert dsn is not None
        with psycopg.connect(dsn) as pg:
            rows = pg.execute(sql).fetchall()
    return [int(json.loads(r[0])["id"]) for r in rows]


def _store_bytes(store: str, server: Server, dsn: str | None) -> dict[str, int]:
    if store == "sqlite":
        assert server.data_dir is not None
        base = server.data_dir / "oscl.db"
        sizes = {}
        for suffix in ("", "-wal", "-shm"):
            path = base.with_name(base.name + suffix)
            sizes["file" + suffix.replace("-", "_")] = path.stat().st_size if path.exists() else 0
        return {**sizes, "total": sum(sizes.values())}
    import psycopg

    assert dsn is not None
    with psycopg.connect(dsn) as pg:
        row = pg.execute("SELECT pg_database_size(current_database())").fetchone()
    assert row is not None
    return {"total": int(row[0])}


@contextlib.contextmanager
def _database(store: str, admin: str) -> Iterator[tuple[dict[str, str], str | None]]:
    """The server's environment and a psycopg DSN: a fresh PostgreSQL database, dropped after."""
    if store == "sqlite":
        yield {}, None
        return
    with fresh_database(admin, "oscl_load") as (url, dsn):
        yield {"OSCL_DATABASE_URL": url}, dsn


# --------------------------------------------------------------------------- figures


def _at(samples: list[Sample], t: float) -> Sample:
    """The last sample taken by ``t`` (a second's slack for the sampler's own delay)."""
    before = [s for s in samples if s.t <= t + 1.0]
    return before[-1] if before else samples[0]


def _windows(rec: Record, duration: float, width: float) -> list[dict[str, Any]]:
    """Objects, objects/s, ack latency, queries, answers and RSS per ``width`` seconds."""
    sent = np.asarray(rec.sent) - rec.t0
    acked = np.asarray(rec.acked) - rec.t0
    sizes = np.asarray(rec.sizes, dtype=np.int64)
    queries = np.asarray(rec.queries_at) - rec.t0
    answers = np.asarray([a.done for a in rec.answers]) - rec.t0
    n = max(1, int(np.ceil(duration / width - 1e-9)))
    last = max(duration, float(acked.max()) if acked.size else 0.0)

    def which(t: NDArray[np.float64]) -> NDArray[np.int64]:
        return np.minimum((t // width).astype(np.int64), n - 1)

    w_req, w_q, w_a = which(acked), which(queries), which(answers)
    out = []
    for w in range(n):
        lo, hi = w * width, (last if w == n - 1 else (w + 1) * width)
        mask = w_req == w
        objects = int(sizes[mask].sum())
        start, end = _at(rec.samples, lo), _at(rec.samples, hi)
        out.append(
            {
                "from_s": lo,
                "to_s": hi,
                "objects": objects,
                "objects_per_s": objects / (hi - lo) if hi > lo else 0.0,
                "ack": latency_stats(acked[mask] - sent[mask]),
                "queries": int((w_q == w).sum()),
                "answers": int((w_a == w).sum()),
                "rss_bytes": end.rss,
                "rss_bytes_per_object": (
                    (end.rss - start.rss) / (end.objects - start.objects)
                    if end.objects > start.objects
                    else None
                ),
                # Rises with the graph: an insertion scans every center.
                "server_cpu_ms_per_object": (
                    1e3 * (end.cpu_s - start.cpu_s) / objects if objects else None
                ),
            }
        )
    return out


def _memory(rec: Record, dim: int, duration: float) -> dict[str, Any]:
    """RSS after warm-up and at the end, and what each object stored in between cost."""
    warm = min(WARM_S, duration / 3)
    after = [s for s in rec.samples if s.t >= warm]
    first, end = after[0], rec.samples[-1]
    added = end.objects - first.objects
    per_object = (end.rss - first.rss) / added if added > 0 else None
    slope = None
    if len(after) >= 3 and len({s.objects for s in after}) >= 3:
        slope = float(np.polyfit([s.objects for s in after], [s.rss for s in after], 1)[0])
    vector = dim * 4
    return {
        "warm_s": warm,
        "rss_at_warm": first.rss,
        "objects_at_warm": first.objects,
        "t_at_warm": first.t,
        "rss_at_end": end.rss,
        "objects_at_end": end.objects,
        "t_at_end": end.t,
        "peak_rss": max(s.rss for s in rec.samples),
        "peak_rss_children": max(s.rss_children for s in rec.samples),
        "bytes_per_object": per_object,
        "fit_bytes_per_object": slope,
        "vector_bytes": vector,
        "beyond_vector_per_object": None if per_object is None else per_object - vector,
    }


def _check(
    rec: Record, contents: dict[str, Any], events: list[int], stream: str, tag: str, caught_up: bool
) -> list[tuple[bool, str]]:
    objects = contents["objects"]
    ids = [int(o["id"]) for o in objects]
    mine = [o for o in objects if o["stream"] == stream]
    prefix = f"{tag}-"
    refs = Counter(str(o.get("source_ref")) for o in mine)
    stored_id = {}
    for o in mine:
        ref = str(o.get("source_ref"))
        if ref.startswith(prefix) and ref[len(prefix) :].isdigit():
            stored_id[int(ref[len(prefix) :])] = int(o["id"])
    acked = rec.object_id
    lost = [i for i in acked if i not in stored_id]
    twice = [r for r, k in refs.items() if k > 1]
    moved = [i for i, oid in acked.items() if i in stored_id and stored_id[i] != oid]
    extras = [i for i in stored_id if i not in acked]
    unexplained = [i for i in extras if i not in rec.unacknowledged]
    foreign = [r for r in refs if not r.startswith(prefix)]
    elsewhere = len(objects) - len(mine)  # the warm-up's, in a stream of their own
    contiguous = sorted(ids) == list(range(1, len(ids) + 1))
    log = Counter(events)
    ws_missing = [oid for oid in rec.index_of if oid not in rec.created_at]
    answered = {int(q["id"]): q for q in contents["answered"]}
    bad_answers = [
        a
        for a in rec.answers
        if a.query_id not in answered
        or answered[a.query_id]["answer"] != a.label
        or answered[a.query_id]["answered_by"] != a.supervisor
    ]
    requests = len(rec.sent) + sum(rec.errors.values())
    errors = ", ".join(f"{k} ×{v}" for k, v in rec.errors.most_common(3))
    checks = [
        (
            not rec.errors,
            f"every request acknowledged ({requests:,} requests, "
            f"{sum(rec.errors.values())} failed{': ' + errors if errors else ''}, "
            f"{rec.retried_503} retried after 503)",
        ),
        (
            not lost and not twice and not moved,
            f"every acknowledged object stored exactly once under its acknowledged id "
            f"({len(acked):,} acknowledged; {len(lost)} lost, {len(twice)} stored twice, "
            f"{len(moved)} under another id)",
        ),
        (
            not unexplained and not foreign and elsewhere == WARM_UP_OBJECTS,
            f"no stored object that was not acknowledged ({len(extras)} stored without an "
            f"acknowledgement, {len(extras) - len(unexplained)} of them from failed requests; "
            f"{len(foreign)} with a foreign source_ref; {elsewhere} in other streams, "
            f"{WARM_UP_OBJECTS} posted there)",
        ),
        (
            contiguous and contents["stats"]["objects"] == len(ids),
            f"object ids contiguous: {len(ids):,} objects, ids "
            f"{min(ids, default=0)}–{max(ids, default=0)}, /stats says "
            f"{contents['stats']['objects']:,}",
        ),
        (
            sorted(log) == sorted(ids) and all(k == 1 for k in log.values()),
            f"event log: one object.created per object ({len(events):,} events, "
            f"{len(set(events)):,} distinct objects, {len(ids):,} objects)",
        ),
        (
            not ws_missing and rec.ws_duplicates == 0,
            f"WebSocket: one object.created per acknowledged object ({len(ws_missing)} missing"
            f"{'' if caught_up else f' after {CATCH_UP_S:.0f} s'}, {rec.ws_duplicates} twice, "
            f"{rec.ws_reconnects} reconnects)",
        ),
        (
            not bad_answers,
            f"every acknowledged answer stored with its label and supervisor "
            f"({len(rec.answers):,} answers, {len(bad_answers)} missing or different; "
            f"{len(answered):,} answered queries in the stream)",
        ),
    ]
    return checks


def run_store(args: argparse.Namespace, store: str) -> dict[str, Any]:
    """One full run against one store: start, load, measure, check, stop."""
    tag = f"load-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
    stream = f"{tag}-{store}"
    feed = Feed(args.dim, args.classes, args.seed, stream, tag)
    supervisors = [f"sup{k + 1}" for k in range(args.supervisors)]
    try:
        with (
            _database(store, args.postgres) as (env, dsn),
            start_server(
                log=args.server_log.with_suffix(f".{store}.log") if args.server_log else None,
                startup_timeout=args.startup_timeout,
                env=env,
                supervisors=supervisors,
            ) as server,
        ):
            assert server.process is not None
            asyncio.run(warm_up(server, args.dim, tag, args.seed))
            print(f"… {store}: {args.duration:g} s of load", file=sys.stderr)
            cpu0 = cpu_seconds() or 0.0
            rec, caught_up = asyncio.run(load(server, feed, args, stream))
            client_cpu = (cpu_seconds() or 0.0) - cpu0
            feed.close()
            print(f"… {store}: checking", file=sys.stderr)
            contents = _store_contents(server, stream)
            events = _event_log(store, server, dsn)
            db = _store_bytes(store, server, dsn)
            url = server.url
    finally:
        feed.close()
    # Throughput over the robots' time: from the start to the last acknowledgement.
    wall = (max(rec.acked) if rec.acked else rec.t_end) - rec.t0
    acked = np.asarray(rec.acked) - np.asarray(rec.sent)
    ws = [
        rec.created_at[oid] - rec.ack_at[i]
        for oid, i in rec.index_of.items()
        if oid in rec.created_at
    ]
    ws_send = [
        rec.created_at[oid] - rec.sent_at[i]
        for oid, i in rec.index_of.items()
        if oid in rec.created_at
    ]
    server_cpu = rec.samples[-1].cpu_s - rec.samples[0].cpu_s
    checks = _check(rec, contents, events, stream, tag, caught_up)
    return {
        "store": store,
        "url": url,
        "stream": stream,
        "wall_s": wall,
        "objects": len(rec.object_id),
        "requests": len(rec.sent),
        "objects_per_s": len(rec.object_id) / wall if wall > 0 else 0.0,
        "ack": latency_stats(acked),
        "centers": rec.centers,
        "queries": len(rec.queries_at),
        "windows": _windows(rec, args.duration, args.window),
        "answers": {
            "n": len(rec.answers),
            "answer": latency_stats([a.seconds for a in rec.answers]),
            "lease": latency_stats(rec.lease_s),
            "refused": dict(rec.refused),
            "empty_polls": rec.empty_polls,
            "truth_lookups": rec.truth_lookups,
            "by_supervisor": dict(Counter(a.supervisor for a in rec.answers)),
        },
        "websocket": {
            "after_ack": latency_stats(ws),
            "after_send": latency_stats(ws_send),
            "before_ack": int(sum(x < 0 for x in ws)),
            "messages": rec.ws_messages,
            "reconnects": rec.ws_reconnects,
            "caught_up": caught_up,
        },
        "memory": _memory(rec, args.dim, args.duration),
        "samples": [vars(s) for s in rec.samples],
        "store_bytes": db,
        "cpu": {
            "server_s": server_cpu,
            "client_s": client_cpu,
            "generator_s": feed.cpu_s,
            "generator_wait_s": feed.waited_s,
        },
        "stored_objects": len(contents["objects"]),
        "checks": [{"ok": ok, "what": what} for ok, what in checks],
    }


# --------------------------------------------------------------------------- printing


def _ms(s: dict[str, float]) -> str:
    if not s.get("n"):
        return "—"
    return f"{s['p50_ms']:.1f} / {s['p99_ms']:.1f} / {s['max_ms']:.1f}"


def _num(x: float | None) -> str:
    return "—" if x is None else f"{x:.2f}"


def _int(x: float | None) -> str:
    return "—" if x is None else f"{x:,.0f}"


def _mib(b: float | None) -> str:
    return "—" if b is None else f"{b / MIB:,.0f}"


def _print(args: argparse.Namespace, r: dict[str, Any], load_avg: list[float]) -> None:
    mode = "single posts" if args.batch == 1 else f"batches of {args.batch}"
    la = ", ".join(f"{x:.2f}" for x in load_avg) if load_avg else "n/a"
    print(f"oscl load  {r['store']}  {r['url']}  CPUs {os.cpu_count()}  load average before {la}")
    print(
        f"  {args.robots} robots ({mode}), {args.supervisors} supervisors, d={args.dim}, "
        f"{args.classes} classes, seed {args.seed}, {r['wall_s']:.1f} s"
    )
    print(
        f"  {'window':<12} {'objects':>8} {'obj/s':>7}  {'ack ms p50 / p99 / max':<24} "
        f"{'queries':>7} {'answers':>7} {'RSS MiB':>8} {'B/obj':>7} {'CPU ms/obj':>10}"
    )
    for w in r["windows"]:
        span = f"{w['from_s']:.0f}–{w['to_s']:.0f} s"
        print(
            f"  {span:<12} {w['objects']:>8,} {w['objects_per_s']:>7.1f}  {_ms(w['ack']):<24} "
            f"{w['queries']:>7,} {w['answers']:>7,} {_mib(w['rss_bytes']):>8} "
            f"{_int(w['rss_bytes_per_object']):>7} {_num(w['server_cpu_ms_per_object']):>10}"
        )
    a, ws, m, cpu = r["answers"], r["websocket"], r["memory"], r["cpu"]
    per_object_ms = 1e3 * cpu["server_s"] / r["objects"] if r["objects"] else None
    print(
        f"  {'all':<12} {r['objects']:>8,} {r['objects_per_s']:>7.1f}  {_ms(r['ack']):<24} "
        f"{r['queries']:>7,} {a['n']:>7,} {_mib(m['rss_at_end']):>8} "
        f"{_int(m['bytes_per_object']):>7} {_num(per_object_ms):>10}"
    )
    refused = ", ".join(f"{v} {k}" for k, v in a["refused"].items()) or "none refused"
    print(
        f"  answers     {a['n']:,}: answer ms {_ms(a['answer'])}, lease ms {_ms(a['lease'])}; "
        f"{refused}; {a['empty_polls']:,} empty polls"
    )
    print(
        f"  websocket   object.created after the robot's 201, ms {_ms(ws['after_ack'])} "
        f"({ws['before_ack']:,} of {ws['after_ack']['n']:,.0f} before the 201); after the send "
        f"{_ms(ws['after_send'])}; {ws['messages']:,} messages, {ws['reconnects']} reconnects"
    )
    per = m["bytes_per_object"]
    fit = m["fit_bytes_per_object"]
    beyond = m["beyond_vector_per_object"]
    print(
        f"  memory      server RSS {_mib(m['rss_at_warm'])} MiB at {m['t_at_warm']:.0f} s "
        f"({m['objects_at_warm']:,} objects) → {_mib(m['rss_at_end'])} MiB at "
        f"{m['t_at_end']:.0f} s ({m['objects_at_end']:,}); peak {_mib(m['peak_rss'])} MiB, "
        f"workers {_mib(m['peak_rss_children'])} MiB"
    )
    if per is not None:
        print(
            f"              {per:,.0f} B per object stored after warm-up"
            f"{'' if fit is None else f' (fit {fit:,.0f})'}; the vector is "
            f"{m['vector_bytes']:,} B: {beyond:+,.0f} B beyond it"
        )
    db = r["store_bytes"]
    if r["store"] == "sqlite":
        size = (
            f"SQLite {_mib(db['total'])} MiB (file {_mib(db['file'])}, WAL {_mib(db['file_wal'])})"
        )
    else:
        size = f"PostgreSQL pg_database_size {_mib(db['total'])} MiB"
    print(f"  store       {size}, {r['stored_objects']:,} objects")
    wall = r["wall_s"] or 1.0
    gen = cpu["generator_s"]
    print(
        f"  CPU         server {cpu['server_s']:.1f} s ({cpu['server_s'] / wall:.0%} of one core, "
        f"{_num(per_object_ms)} ms per object), client "
        f"{cpu['client_s']:.1f} s, generator {'—' if gen is None else f'{gen:.1f} s'} "
        f"(robots waited {cpu['generator_wait_s']:.1f} s for data)"
    )
    for c in r["checks"]:
        print(f"  {'PASS' if c['ok'] else 'FAIL'}  {c['what']}")


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--store", choices=(*STORES, "both"), default="both")
    p.add_argument("--duration", type=float, default=300.0, help="seconds of load (default 300)")
    p.add_argument("--robots", type=int, default=8, help="concurrent robots (default 8)")
    p.add_argument("--supervisors", type=int, default=2, help="answering clients (default 2)")
    p.add_argument(
        "--dim", type=int, default=DEFAULT_DIM, help=f"feature dimensions (default {DEFAULT_DIM})"
    )
    p.add_argument(
        "--batch", type=int, default=1, help="objects per request (default 1: single posts)"
    )
    p.add_argument(
        "--window", type=float, default=WINDOW_S, help=f"seconds per row (default {WINDOW_S:g})"
    )
    p.add_argument("--classes", type=int, default=20, help="synthetic classes (default 20)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--postgres",
        default=PG_ADMIN,
        help=f"PostgreSQL to create the test database on (default {PG_ADMIN})",
    )
    p.add_argument("--startup-timeout", type=float, default=120.0, help="seconds (default 120)")
    p.add_argument(
        "--server-log", type=Path, help="keep the server's output (FILE.<store>.log per store)"
    )
    p.add_argument("--json", type=Path, help="write the figures to this file")
    args = p.parse_args(argv)
    for name in ("robots", "supervisors", "dim", "batch", "classes"):
        if getattr(args, name) < 1:
            p.error(f"--{name} must be at least 1")
    if args.batch > 256:
        p.error("--batch must be at most 256 (the server's batch limit)")
    if args.duration <= 0 or args.window <= 0:
        p.error("--duration and --window must be positive")
    # The store is chosen by --store alone.
    os.environ.pop("OSCL_DATABASE_URL", None)

    stores = list(STORES) if args.store == "both" else [args.store]
    results: dict[str, Any] = {}
    ok = True
    for store in stores:
        load_avg: list[float] = []
        with contextlib.suppress(OSError):
            load_avg = list(os.getloadavg())
        try:
            r = run_store(args, store)
        except BenchError as exc:
            print(f"load.py: {store}: error: {exc}", file=sys.stderr)
            return 1
        except KeyboardInterrupt:
            print("load.py: interrupted", file=sys.stderr)
            return 130
        r["load_average_before"] = load_avg
        results[store] = r
        _print(args, r, load_avg)
        ok = ok and all(c["ok"] for c in r["checks"])
        if args.json:
            report = {
                "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
                "machine": {
                    "cpu_count": os.cpu_count(),
                    "platform": platform.platform(),
                    "python": platform.python_version(),
                },
                "runs": results,
                "ok": ok,
            }
            args.json.write_text(json.dumps(report, indent=2))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

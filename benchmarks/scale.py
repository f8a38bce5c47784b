"""Past one process (issue 14): api and writer roles on one PostgreSQL, against one process.

    python benchmarks/scale.py                                  # single,1x1,2x1,1x2,2x2
    python benchmarks/scale.py --configs 2x2 --objects 6000 --robots 8 --json scale.json
    python benchmarks/scale.py --configs single,1x1 --streams 1   # one stream: one owner

A config is ``AxW``: A ``oscl serve --role api`` processes in front of W ``oscl serve
--role writer`` processes; ``single`` (or ``1x0``) is today's one ``oscl serve``
(role ``all``) on the same PostgreSQL, the baseline. For each config, in turn:

- a fresh database on ``--postgres`` (``oscl_scale_<random>``, dropped at the end) and a
  robot key made with the CLI;
- the processes started at once (they migrate one by one) and waited for until every
  ``/healthz`` answers; then ``--warm`` objects on each stream through each api process,
  off the clock, so every writer has compiled its kernels and claimed its streams;
- ``--robots`` closed-loop robots (asyncio, one connection per api process each) post
  ``--objects`` objects between them, each with its own ``source_ref``, as
  ``features_f32`` (base64 float32; bodies made before the clock starts), one per
  request (``--batch B``: B consecutive objects of one stream per ``/objects/batch``):
  request r goes to stream ``r mod S`` (S = ``--streams``) and through api process
  ``(r div S) mod A``, so each stream's requests take every api process in turn; a
  503 is retried after a short pause, as ``service.py`` does (``retried``).

Before the timed phase, ``--idle`` seconds of nothing: the CPU each role spends idle
(heartbeats, relays, polls), a cost per process rather than per object. Measured over
the timed phase: objects/s (first post to last acknowledgement), the
acknowledgement latency p50 / p99 / max of a request (send → 201), the CPU seconds of
every oscl process and its children, summed per role, and of this database's
PostgreSQL backends (``pg_stat_activity``, sampled every 0.5 s: a backend that ends
between samples loses at most its last half second), each per object acknowledged;
the peak resident memory of each oscl process (sampled), the memory the writers
(role ``all``: the process) added per object; the database's growth per object
(``pg_database_size``; and of each table: the ``inbox``'s rows, the forwarded writes
with their vectors, are deleted once applied and stay as dead rows until a vacuum) and
the cluster's WAL per object (``pg_current_wal_lsn``: every database of the server, so
others' work counts too: an upper bound).

Then the check, per config: every request acknowledged (a 503 after the last retry
or any other status is a failure), every acknowledged ``source_ref`` stored exactly
once under its acknowledged id, and the objects in the store exactly the warm-up's
and the acknowledged ones (read from the database itself). Any failure: exit status 1
after the table. Client, servers and PostgreSQL share the machine's cores, and the
load average before each config is printed with it.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import contextlib
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from _live import (
    API,
    RETRY_503,
    ROOT,
    BenchError,
    Server,
    cpu_seconds,
    feature_stream,
    fresh_database,
    latency_stats,
    process_tree,
    rss_bytes,
    wait_healthy,
)
from numpy.typing import NDArray

PG_ADMIN = "postgresql://postgres@127.0.0.1:5432/postgres"
DEFAULT_CONFIGS = "single,1x1,2x1,1x2,2x2"
SAMPLE_S = 0.5
MIB = 2**20


# --------------------------------------------------------------------------- configs


@dataclass(frozen=True)
class Config:
    """A fleet: ``apis`` api processes and ``writers`` writers; both 0 is role ``all``."""

    apis: int
    writers: int

    @property
    def single(self) -> bool:
        return self.writers == 0

    @property
    def name(self) -> str:
        return "single" if self.single else f"{self.apis}x{self.writers}"


def parse_configs(text: str) -> list[Config]:
    """``single`` / ``1x0`` → one process of role all; ``AxW`` → A api, W writer processes.

    >>> [c.name for c in parse_configs("single, 2x1,1x0,1x2")]
    ['single', '2x1', 'single', '1x2']
    >>> parse_configs("0x1")
    Traceback (most recent call last):
    ...
    ValueError: config '0x1': writers need at least one api process in front
    """
    out = []
    for raw in text.split(","):
        item = raw.strip().lower()
        if not item:
            continue
        if item == "single":
            out.append(Config(0, 0))
            continue
        try:
            a, w = (int(part) for part in item.split("x"))
        except ValueError:
            raise ValueError(f"config {item!r}: expected 'single' or AxW, e.g. 2x1") from None
        if w == 0:
            out.append(Config(0, 0))
        elif a < 1:
            raise ValueError(f"config {item!r}: writers need at least one api process in front")
        else:
            out.append(Config(a, w))
    if not out:
        raise ValueError("no config given")
    return out


# --------------------------------------------------------------------------- the database


def _sql(dsn: str, query: str) -> list[tuple[Any, ...]]:
    import psycopg

    with psycopg.connect(dsn, connect_timeout=5) as conn:
        return list(conn.execute(query).fetchall())


def _db_bytes(dsn: str) -> int:
    return int(_sql(dsn, "SELECT pg_database_size(current_database())")[0][0])


def _table_bytes(dsn: str) -> dict[str, int]:
    """Each table's size with its indexes and TOAST (``pg_total_relation_size``)."""
    rows = _sql(
        dsn,
        "SELECT relname, pg_total_relation_size(oid) FROM pg_class "
        "WHERE relkind = 'r' AND relnamespace = 'public'::regnamespace",
    )
    return {str(name): int(size) for name, size in rows}


def _wal_lsn(dsn: str) -> int:
    """The cluster's WAL position in bytes (every database of the server writes to it)."""
    return int(_sql(dsn, "SELECT pg_current_wal_lsn() - '0/0'::pg_lsn")[0][0])


def _backend_pids(conn: Any) -> list[int]:
    """This database's PostgreSQL backends, but ``conn``'s own."""
    rows = conn.execute(
        "SELECT pid FROM pg_stat_activity WHERE datname = current_database() "
        "AND pid <> pg_backend_pid()"
    ).fetchall()
    return [int(r[0]) for r in rows]


# --------------------------------------------------------------------------- processes


@dataclass
class Proc:
    """One ``oscl serve`` of the fleet."""

    role: str  # all | api | writer
    server: Server

    @property
    def pid(self) -> int:
        assert self.server.process is not None
        return self.server.process.pid

    @property
    def name(self) -> str:
        assert self.server.data_dir is not None
        return self.server.data_dir.name

    @property
    def running(self) -> bool:
        return self.server.process is not None and self.server.process.poll() is None


def _oscl_cmd() -> list[str]:
    beside = Path(sys.executable).with_name("oscl")
    return [str(beside)] if beside.exists() else [sys.executable, "-m", "app.cli"]


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _robot_key(env: dict[str, str], data_dir: Path) -> str:
    cmd = [*_oscl_cmd(), "keys", "add", "bench", "--data-dir", str(data_dir)]
    done = subprocess.run(cmd, capture_output=True, cwd=ROOT, env=env, check=False)
    if done.returncode != 0:
        raise BenchError(
            f"`oscl keys add` failed ({done.returncode}): "
            f"{done.stderr.decode(errors='replace').strip()[-500:]}"
        )
    return done.stdout.decode().strip().splitlines()[-1].strip()


@contextlib.contextmanager
def fleet(
    config: Config, url: str, args: argparse.Namespace, tmp: Path
) -> Iterator[tuple[list[Proc], str]]:
    """The config's processes on ``url``, all healthy, stopped (SIGTERM) on exit; the key."""
    base = {k: v for k, v in os.environ.items() if not k.startswith("OSCL_")}
    env = base | {
        "OSCL_DATABASE_URL": url,
        "OSCL_LEARNER": args.learner,
        "OSCL_STREAM_LEASE_S": str(args.lease),
        "OSCL_HEARTBEAT_S": str(args.heartbeat),
        "OSCL_FORWARD_TIMEOUT_S": str(args.forward_timeout),
    }
    key = _robot_key(env, tmp)
    roles = ["all"] if config.single else ["writer"] * config.writers + ["api"] * config.apis
    procs: list[Proc] = []
    counts: dict[str, int] = {}
    try:
        for role in roles:
            counts[role] = counts.get(role, 0) + 1
            name = f"{role}{counts[role]}"
            data = tmp / name
            data.mkdir()
            port = _free_port()
            log = data / "serve.log"
            cmd = [*_oscl_cmd(), "serve", "--host", "127.0.0.1", "--port", str(port)]
            cmd += ["--data-dir", str(data), "--role", role]
            with log.open("wb") as fh:
                popen = subprocess.Popen(
                    cmd,
                    stdout=fh,
                    stderr=subprocess.STDOUT,
                    stdin=subprocess.DEVNULL,
                    cwd=ROOT,
                    env=env,
                )
            server = Server(f"http://127.0.0.1:{port}", key, None, None, True, log, popen, data)
            procs.append(Proc(role, server))
        # Started at once, waited for one by one: on two loaded cores a start is tens of s.
        deadline = time.monotonic() + args.startup_timeout
        for p in procs:
            wait_healthy(p.server, max(1.0, deadline - time.monotonic()))
        yield procs, key
    finally:
        for p in procs:
            if p.server.process is not None and p.server.process.poll() is None:
                p.server.process.send_signal(signal.SIGTERM)
        for p in procs:
            proc = p.server.process
            if proc is None:
                continue
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


# --------------------------------------------------------------------------- meters


def _tree_cpu(pid: int) -> float:
    return sum(cpu_seconds(p) or 0.0 for p in process_tree(pid))


def _tree_rss(pid: int) -> int:
    return sum(rss_bytes(p) or 0 for p in process_tree(pid))


class Sampler:
    """Every ``SAMPLE_S``: each oscl process's RSS (with its children) and the CPU
    seconds of this database's PostgreSQL backends, in a thread."""

    def __init__(self, procs: list[Proc], dsn: str) -> None:
        import psycopg

        self.procs = procs
        self._conn = psycopg.connect(dsn, autocommit=True, connect_timeout=5)
        self.peak_rss = {p.pid: _tree_rss(p.pid) for p in procs}
        self.start_rss = dict(self.peak_rss)
        self.end_rss = dict(self.peak_rss)
        # pid → (CPU seconds when first seen, when last seen); a backend first seen
        # after the start counts from 0 (it was born during the run).
        self._pg: dict[int, tuple[float, float]] = {}
        self._first = True
        self._stop = threading.Event()
        self._sample()
        self._first = False
        self._thread = threading.Thread(target=self._loop, name="scale-sampler", daemon=True)

    def _sample(self) -> None:
        for p in self.procs:
            rss = _tree_rss(p.pid)
            self.end_rss[p.pid] = rss
            self.peak_rss[p.pid] = max(self.peak_rss[p.pid], rss)
        for pid in _backend_pids(self._conn):
            cpu = cpu_seconds(pid)
            if cpu is None:
                continue
            first = self._pg.get(pid, (cpu if self._first else 0.0, cpu))[0]
            self._pg[pid] = (first, cpu)

    def _loop(self) -> None:
        while not self._stop.wait(SAMPLE_S):
            with contextlib.suppress(Exception):  # a lost sample, never a lost run
                self._sample()

    def __enter__(self) -> Sampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self._sample()
        self._conn.close()

    @property
    def postgres_cpu_s(self) -> float:
        return sum(last - first for first, last in self._pg.values())


# --------------------------------------------------------------------------- robots


@dataclass
class Record:
    """What the robots saw."""

    latency_s: list[float] = field(default_factory=list)
    acked: dict[str, int] = field(default_factory=dict)  # source_ref → acknowledged id
    failures: list[str] = field(default_factory=list)
    retried_503: int = 0
    first_post: float = 0.0
    last_ack: float = 0.0


@dataclass(frozen=True)
class Request:
    """One POST: the objects' ``source_ref``s, the body, the route."""

    refs: tuple[str, ...]
    body: bytes
    batched: bool

    @property
    def route(self) -> str:
        return f"{API}/objects/batch" if self.batched else f"{API}/objects"


def requests(
    X: NDArray[np.float32], y: NDArray[np.int64], streams: list[str], prefix: str, batch: int
) -> list[Request]:
    """Request r: objects r·B … r·B + B − 1, all on stream r mod len(streams) (behind an
    api process a request changes one stream); ``batch`` 1: single posts.

    >>> X = np.zeros((5, 2), dtype=np.float32)
    >>> [(q.refs, q.route) for q in requests(X, np.arange(5), ["a", "b"], "o", 1)][:2]
    [(('o0',), '/api/v1/objects'), (('o1',), '/api/v1/objects')]
    >>> [(q.refs, json.loads(q.body)["objects"][0]["stream"])
    ...  for q in requests(X, np.arange(5), ["a", "b"], "o", 2)]
    [(('o0', 'o1'), 'a'), (('o2', 'o3'), 'b'), (('o4',), 'a')]
    """
    out = []
    for r, start in enumerate(range(0, len(X), batch)):
        docs = []
        for j in range(start, min(start + batch, len(X))):
            docs.append(
                {
                    "features_f32": base64.b64encode(X[j].astype("<f4").tobytes()).decode(),
                    "stream": streams[r % len(streams)],
                    "source_ref": f"{prefix}{j}",
                    "ground_truth": f"class-{int(y[j])}",
                }
            )
        doc: Any = docs[0] if batch == 1 else {"objects": docs}
        body = json.dumps(doc, separators=(",", ":")).encode()
        out.append(Request(tuple(d["source_ref"] for d in docs), body, batch > 1))
    return out


async def _post(client: httpx.AsyncClient, req: Request, rec: Record) -> None:
    """One request, 503 retried on ``RETRY_503``'s schedule; the rest is a failure."""
    for attempt in range(len(RETRY_503) + 1):
        t0 = time.perf_counter()
        try:
            r = await client.post(
                req.route, content=req.body, headers={"Content-Type": "application/json"}
            )
        except httpx.TransportError as exc:
            rec.failures.append(f"{req.refs[0]}: {type(exc).__name__}: {exc}")
            return
        t1 = time.perf_counter()
        if r.status_code in (200, 201):
            doc = r.json()
            acks = doc["data"] if req.batched else [doc]
            if len(acks) != len(req.refs):
                rec.failures.append(f"{req.refs[0]}: {len(acks)} acks for {len(req.refs)}")
                return
            rec.latency_s.append(t1 - t0)
            rec.acked.update((ref, int(a["id"])) for ref, a in zip(req.refs, acks, strict=True))
            rec.last_ack = max(rec.last_ack, t1)
            return
        if r.status_code == 503 and attempt < len(RETRY_503):
            rec.retried_503 += 1
            await asyncio.sleep(RETRY_503[attempt])
            continue
        rec.failures.append(f"{req.refs[0]}: {r.status_code} {r.text[:200]}")
        return


async def post_all(
    urls: list[str], key: str, work: list[Request], robots: int, streams: int
) -> Record:
    """``robots`` closed loops; robot k posts requests k, k + R, …; request r (on stream
    r mod S) goes through api process (r div S) mod A, so each stream's requests take
    every api process in turn."""
    rec = Record()
    limits = httpx.Limits(max_connections=1, max_keepalive_connections=1)

    async def robot(k: int) -> None:
        clients = [
            httpx.AsyncClient(base_url=u, headers={"X-API-Key": key}, timeout=120.0, limits=limits)
            for u in urls
        ]
        try:
            for r in range(k, len(work), robots):
                await _post(clients[(r // streams) % len(clients)], work[r], rec)
        finally:
            for c in clients:
                await c.aclose()

    rec.first_post = time.perf_counter()
    await asyncio.gather(*(robot(k) for k in range(robots)))
    return rec


# --------------------------------------------------------------------------- one config


def _check(dsn: str, rec: Record, warm: set[str]) -> list[str]:
    """What the store holds against what was acknowledged; [] when they agree."""
    stored: dict[str, list[int]] = {}
    for ref, oid in _sql(dsn, "SELECT source_ref, id FROM objects"):
        stored.setdefault(str(ref), []).append(int(oid))
    problems = []
    twice = [r for r, ids in stored.items() if len(ids) > 1]
    if twice:
        problems.append(f"{len(twice)} source_refs stored more than once (e.g. {twice[0]})")
    wrong = [r for r, oid in rec.acked.items() if stored.get(r) != [oid]]
    if wrong:
        problems.append(f"{len(wrong)} acknowledged objects missing or under another id")
    extra = set(stored) - set(rec.acked) - warm
    if extra:
        problems.append(f"{len(extra)} objects stored that were never acknowledged")
    missing_warm = warm - set(stored)
    if missing_warm:
        problems.append(f"{len(missing_warm)} warm-up objects missing")
    return problems


def _owners(dsn: str, procs: list[Proc]) -> dict[str, int]:
    """Writer name → streams it holds a live lease on."""
    rows = _sql(dsn, "SELECT owner FROM stream_leases WHERE expires > clock_timestamp()")
    names = {p.pid: p.name for p in procs}
    out = {names[p.pid]: 0 for p in procs if p.role == "writer"}
    for (owner,) in rows:
        with contextlib.suppress(IndexError, ValueError, KeyError):
            out[names[int(str(owner).split(" pid ")[1].split()[0])]] += 1
    return out


def run_config(config: Config, args: argparse.Namespace, seed: int) -> dict[str, Any]:
    load = list(os.getloadavg())
    streams = [f"s{i}" for i in range(args.streams)]  # a fresh database per config
    X, y = feature_stream(args.objects, args.d, classes=args.classes, seed=seed)
    work = requests(X, y, streams, "o", args.batch)
    n_warm = args.warm * args.streams * max(1, config.apis)
    Xw, yw = feature_stream(n_warm, args.d, classes=4, seed=seed + 99)
    warm_work = requests(Xw, yw, streams, "w", 1)
    with (
        fresh_database(args.postgres, "oscl_scale") as (url, dsn),
        tempfile.TemporaryDirectory(prefix="oscl-scale-") as tmp,
    ):
        t_start = time.perf_counter()
        print(f"… {config.name}: starting", file=sys.stderr, flush=True)
        with fleet(config, url, args, Path(tmp)) as (procs, key):
            started_s = time.perf_counter() - t_start
            apis = [p for p in procs if p.role in ("api", "all")]
            urls = [p.server.url for p in apis]
            warm_rec = asyncio.run(post_all(urls, key, warm_work, args.robots, args.streams))
            if warm_rec.failures:
                raise BenchError(f"{config.name}: warm-up failed: {warm_rec.failures[0]}")
            print(
                f"… {config.name}: healthy after {started_s:.0f} s; posting {args.objects}",
                file=sys.stderr,
                flush=True,
            )
            # What the processes spend doing nothing (heartbeats, relays, polls).
            idle0 = {p.pid: _tree_cpu(p.pid) for p in procs}
            time.sleep(args.idle)
            idle = {p.role: 0.0 for p in procs}
            for p in procs:
                idle[p.role] += (_tree_cpu(p.pid) - idle0[p.pid]) / args.idle
            db0, wal0, tables0 = _db_bytes(dsn), _wal_lsn(dsn), _table_bytes(dsn)
            cpu0 = {p.pid: _tree_cpu(p.pid) for p in procs}
            client0 = cpu_seconds() or 0.0
            with Sampler(procs, dsn) as sampler:
                rec = asyncio.run(post_all(urls, key, work, args.robots, args.streams))
            client_cpu = (cpu_seconds() or 0.0) - client0
            cpu1 = {p.pid: _tree_cpu(p.pid) for p in procs}
            db1, wal1, tables1 = _db_bytes(dsn), _wal_lsn(dsn), _table_bytes(dsn)
            owners = _owners(dsn, procs)
            problems = _check(dsn, rec, set(warm_rec.acked))
            gone = [p.name for p in procs if not p.running]
            if gone:
                problems.append(f"exited during the run: {', '.join(gone)}")
    n = len(rec.acked)
    wall = (rec.last_ack - rec.first_post) if n else 0.0
    per_role: dict[str, float] = {}
    for p in procs:
        per_role[p.role] = per_role.get(p.role, 0.0) + cpu1[p.pid] - cpu0[p.pid]
    holders = [p for p in procs if p.role in ("writer", "all")]
    grown = sum(sampler.end_rss[p.pid] - sampler.start_rss[p.pid] for p in holders)
    return {
        "config": config.name,
        "apis": config.apis,
        "writers": config.writers,
        "load_average_before": load,
        "startup_s": started_s,
        "streams": args.streams,
        "robots": args.robots,
        "batch": args.batch,
        "objects": n,
        "wall_s": wall,
        "objects_per_s": n / wall if wall > 0 else 0.0,
        "ack": latency_stats(rec.latency_s),
        "retried_503": rec.retried_503,
        "failures": len(rec.failures),
        "failure_examples": rec.failures[:5],
        "cpu_s": {**per_role, "postgres": sampler.postgres_cpu_s},
        "cpu_ms_per_object": {
            k: 1e3 * v / n if n else None
            for k, v in {**per_role, "postgres": sampler.postgres_cpu_s}.items()
        },
        "peak_rss_mib": {p.name: sampler.peak_rss[p.pid] / MIB for p in procs},
        "client_cpu_s": client_cpu,
        "idle_cpu_share": idle,
        "holder_rss_bytes_per_object": grown / n if n else None,
        "db_bytes": {"before": db0, "after": db1},
        "db_bytes_per_object": (db1 - db0) / n if n else None,
        "wal_bytes_per_object": (wal1 - wal0) / n if n else None,
        "table_bytes_per_object": {
            t: (tables1[t] - tables0.get(t, 0)) / n
            for t in sorted(tables1)
            if n and tables1[t] != tables0.get(t, 0)
        },
        "stream_owners": owners,
        "problems": problems,
    }


# --------------------------------------------------------------------------- output


def _print(results: list[dict[str, Any]], args: argparse.Namespace) -> None:
    print(
        f"oscl scale  CPUs {os.cpu_count()}  d={args.d}  {args.objects} objects  "
        f"{args.robots} robots  {args.streams} streams  batch {args.batch}  "
        f"learner {args.learner}"
    )
    print(
        f"  {'config':<7} {'load':>5} {'obj/s':>7} {'ack ms p50 / p99 / max':>23}  "
        f"{'CPU ms/obj: oscl (api+writer | all), postgres':<46} {'503':>4}  check"
    )
    print(f"  {'':<7} {'':>5} {'':>7} {'':>23}  memory and disk")
    for r in results:
        if not r["objects"]:
            print(f"  {r['config']:<7} {r['load_average_before'][0]:>5.2f}  no object acknowledged")
            for msg in [*r["problems"], *r["failure_examples"]]:
                print(f"  {'':<7} FAIL: {msg}")
            continue
        cpu = r["cpu_ms_per_object"]
        ours = sum(v for k, v in cpu.items() if k != "postgres" and v is not None)
        split = " + ".join(f"{cpu[k]:.2f}" for k in ("api", "writer", "all") if k in cpu)
        ack = r["ack"]
        ack_txt = (
            f"{ack['p50_ms']:.1f} / {ack['p99_ms']:.1f} / {ack['max_ms']:.0f}" if ack["n"] else "—"
        )
        cpu_txt = f"{ours:.2f} ({split}), {cpu['postgres']:.2f}"
        ok = "PASS" if not r["problems"] and not r["failures"] else "FAIL"
        print(
            f"  {r['config']:<7} {r['load_average_before'][0]:>5.2f} "
            f"{r['objects_per_s']:>7.1f} {ack_txt:>23}  {cpu_txt:<46} "
            f"{r['retried_503']:>4}  {ok}"
        )
        rss = ", ".join(f"{k} {v:.0f}" for k, v in r["peak_rss_mib"].items())
        inbox = r["table_bytes_per_object"].get("inbox", 0.0)
        print(
            f"  {'':<7} {'':>5} {'':>7} {'':>23}  peak RSS MiB {rss}; "
            f"writers +{r['holder_rss_bytes_per_object']:.0f} B/obj; DB "
            f"+{r['db_bytes_per_object']:.0f} B/obj (inbox {inbox:.0f}), WAL "
            f"{r['wal_bytes_per_object']:.0f} B/obj"
        )
        idle = ", ".join(f"{k} {v:.1%}" for k, v in r["idle_cpu_share"].items())
        owned = ", ".join(f"{k} {v}" for k, v in r["stream_owners"].items())
        owned = f"; streams per writer: {owned}" if owned else ""
        print(f"  {'':<7} {'':>5} {'':>7} {'':>23}  idle CPU of a core: {idle}{owned}")
        for msg in [*r["problems"], *r["failure_examples"]]:
            print(f"  {'':<7} FAIL: {msg}")


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--configs", default=DEFAULT_CONFIGS, help=f"default {DEFAULT_CONFIGS}")
    p.add_argument("--objects", type=int, default=3000, help="timed objects per config (3000)")
    p.add_argument("--streams", type=int, default=6, help="streams, round-robin (default 6)")
    p.add_argument("--robots", type=int, default=4, help="concurrent robots (default 4)")
    p.add_argument("--batch", type=int, default=1, help="objects per request, one stream each (1)")
    p.add_argument("--d", type=int, default=2000, help="feature dimensions (default 2000)")
    p.add_argument("--classes", type=int, default=20, help="synthetic classes (default 20)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--warm", type=int, default=4, help="warm-up objects per stream and api process (4)"
    )
    p.add_argument(
        "--learner", choices=("active", "exemplar"), default="active", help="default active"
    )
    p.add_argument(
        "--idle", type=float, default=3.0, help="seconds of idle CPU measured before (3)"
    )
    p.add_argument("--lease", type=float, default=5.0, help="OSCL_STREAM_LEASE_S (5)")
    p.add_argument("--heartbeat", type=float, default=1.0, help="OSCL_HEARTBEAT_S (1)")
    p.add_argument(
        "--forward-timeout", type=float, default=10.0, help="OSCL_FORWARD_TIMEOUT_S (10)"
    )
    p.add_argument("--startup-timeout", type=float, default=300.0, help="seconds (300)")
    p.add_argument("--postgres", default=PG_ADMIN, help=f"where databases are made ({PG_ADMIN})")
    p.add_argument("--json", type=Path, help="write the figures to this file")
    args = p.parse_args(argv)
    try:
        configs = parse_configs(args.configs)
    except ValueError as exc:
        p.error(str(exc))
    for name in ("objects", "streams", "robots", "batch", "d", "classes"):
        if getattr(args, name) < 1:
            p.error(f"--{name} must be at least 1")
    if args.batch > 256:
        p.error("--batch must be at most 256 (the server's batch limit)")
    if args.idle <= 0:
        p.error("--idle must be positive")
    if args.heartbeat >= args.lease:
        p.error("--heartbeat must be shorter than --lease")

    started = time.perf_counter()
    results = []
    try:
        for config in configs:
            # The same stream for every config, so the figures compare.
            results.append(run_config(config, args, args.seed))
    except BenchError as exc:
        print(f"scale.py: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("scale.py: interrupted", file=sys.stderr)
        return 130
    _print(results, args)
    if args.json:
        report = {
            "args": vars(args) | {"json": str(args.json)},
            "machine": {
                "cpu_count": os.cpu_count(),
                "platform": platform.platform(),
                "python": platform.python_version(),
            },
            "total_s": time.perf_counter() - started,
            "results": results,
        }
        args.json.write_text(json.dumps(report, indent=2, default=str))
    failed = any(r["problems"] or r["failures"] or not r["objects"] for r in results)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())

"""The paper's scale through the running service: 41,876 objects of 42,000 dimensions.

    python benchmarks/long_stream.py                       # paper scale, ~20 min, ~8 GB RAM
    python benchmarks/long_stream.py --n 3000 --d 4200     # a quick look
    python benchmarks/long_stream.py --store postgres      # the same on PostgreSQL
    python benchmarks/long_stream.py --learner exemplar    # the paper's method

Issue 6, item 5. An ``oscl serve`` with its default (paper) learning settings gets the
synthetic stream of ``benchmarks/insertion.py``'s paper-scale run (51 Gaussian classes,
rank-5 covariance plus noise, L2-normalised float32; REFERENCE.md's RGB-D set has 51
categories and 41,876 crops) from ``--robots`` concurrent clients, each posting one
object per request as ``features_f32`` (base64 float32: the exact vector, 224 KB a
request, instead of ~400 KB of JSON numbers that the server would have to parse). A
scripted supervisor answers the queue all along with each center's ground truth. The
vectors are drawn on a thread of this process, a chunk ahead of the robots.

It prints, and writes to ``--json``:

- end-to-end time (first post to last acknowledgement; then until the queue is empty),
  objects/s, acknowledgement latency p50/p99/max, answers and their latency;
- the server's resident memory over time (its process and the feature workers),
  its peak (``VmHWM``) against the raw feature bytes, the database size (SQLite file
  + WAL, or ``pg_database_size``);
- the result: clusters, queries asked, labels by source and the transductive accuracy
  (every object's label against its ground truth, as the API returns them);
- the restart: SIGTERM, then a new server on the same store: seconds until
  ``/healthz`` answers (the graph is loaded back, no insertion is re-run), its peak
  memory while loading, and whether ``/api/v1/stats`` equals the one before.

Exits 1 if an acknowledged object is missing, the stats differ after the restart, or
a request failed.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import contextlib
import json
import os
import secrets
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _live import cpu_meter, free_port, process_tree, rss_bytes  # noqa: E402

from oscl_core.evaluation.synthetic import stream_chunks  # noqa: E402

PAPER_N, PAPER_D, PAPER_CLASSES = 41_876, 42_000, 51
PASSWORD = "long-stream-password"
PG_ADMIN = "postgresql://postgres@127.0.0.1:5432/postgres"
STREAM = "long"


# --------------------------------------------------------------------------- the server
def _oscl(*args: str, data_dir: Path, env: dict[str, str], stdin: str | None = None) -> str:
    cmd = [sys.executable, "-m", "app.cli", *args, "--data-dir", str(data_dir)]
    done = subprocess.run(
        cmd, input=stdin, capture_output=True, text=True, cwd=ROOT, env=env, check=False
    )
    if done.returncode != 0:
        raise SystemExit(f"`{' '.join(args)}` failed: {done.stderr.strip()[-400:]}")
    return done.stdout


@dataclass
class Server:
    data_dir: Path
    env: dict[str, str]
    port: int
    proc: subprocess.Popen[bytes] | None = None
    log: Path | None = None
    starts: int = 0

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self, timeout_s: float) -> float:
        """Start and wait for ``/healthz``; the seconds it took."""
        self.starts += 1
        self.log = self.data_dir / f"serve-{self.starts}.log"
        cmd = [sys.executable, "-m", "app.cli", "serve", "--host", "127.0.0.1"]
        cmd += ["--port", str(self.port), "--data-dir", str(self.data_dir)]
        t0 = time.perf_counter()
        with self.log.open("wb") as fh:
            self.proc = subprocess.Popen(
                cmd, stdout=fh, stderr=subprocess.STDOUT, cwd=ROOT, env=self.env
            )
        while time.perf_counter() - t0 < timeout_s:
            if self.proc.poll() is not None:
                raise SystemExit(f"oscl serve exited early:\n{self.log.read_text()[-2000:]}")
            with contextlib.suppress(httpx.TransportError):
                if httpx.get(f"{self.url}/healthz", timeout=2.0).status_code == 200:
                    return time.perf_counter() - t0
            time.sleep(0.1)
        raise SystemExit(f"oscl serve was not healthy within {timeout_s:.0f} s")

    def stop(self) -> float:
        """SIGTERM and wait; the seconds it took."""
        assert self.proc is not None
        t0 = time.perf_counter()
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(300)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        return time.perf_counter() - t0


def _status_kb(pid: int, field_name: str) -> int:
    """A ``/proc/<pid>/status`` figure in kB (``VmHWM``: the peak resident memory), 0 if gone."""
    with contextlib.suppress(OSError), open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith(field_name + ":"):
                return int(line.split()[1])
    return 0


def _tree_rss(pid: int) -> int:
    """Resident bytes of ``pid`` and its descendants (the feature workers)."""
    return sum(rss_bytes(p) or 0 for p in process_tree(pid))


class MemoryMeter:
    """Samples the resident memory of a process tree every ``every_s`` seconds."""

    def __init__(self, pid: int, every_s: float = 2.0) -> None:
        self.pid, self.every_s = pid, every_s
        self.samples: list[tuple[float, int]] = []  # (seconds, bytes)
        self._stop = threading.Event()
        self._t0 = time.perf_counter()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> MemoryMeter:
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.is_set():
            rss = _tree_rss(self.pid)
            self.samples.append((time.perf_counter() - self._t0, rss))
            self._stop.wait(self.every_s)

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()

    def peak_hwm(self) -> int:
        """The server process's own peak resident memory (``VmHWM``), bytes."""
        return _status_kb(self.pid, "VmHWM") * 1024


# --------------------------------------------------------------------------- the stream
def bodies(n: int, d: int, classes: int, seed: int, chunk: int) -> Iterator[list[bytes]]:
    """Request bodies, a chunk at a time: ``features_f32`` + the class as ground truth."""
    done = 0
    for X, y in stream_chunks(n, d, n_classes=classes, seed=seed, chunk=chunk):
        out = []
        for x, k in zip(X, y, strict=True):
            doc = {
                "features_f32": base64.b64encode(x.astype("<f4").tobytes()).decode(),
                "stream": STREAM,
                "source_ref": f"o{done}",
                "ground_truth": f"class-{int(k)}",
            }
            out.append(json.dumps(doc).encode())
            done += 1
        yield out


@dataclass
class Run:
    acks: list[float] = field(default_factory=list)  # seconds per acknowledged post
    acked: dict[str, int] = field(default_factory=dict)  # source_ref → object id
    answers: list[float] = field(default_factory=list)
    refused: list[str] = field(default_factory=list)  # answers refused with 409
    failures: list[str] = field(default_factory=list)
    first_post: float = 0.0
    last_ack: float = 0.0


async def robot(
    client: httpx.AsyncClient, work: asyncio.Queue[bytes | None], run: Run, progress: Any
) -> None:
    while (body := await work.get()) is not None:
        t0 = time.perf_counter()
        r = await client.post(
            "/api/v1/objects", content=body, headers={"Content-Type": "application/json"}
        )
        t1 = time.perf_counter()
        if r.status_code != 201:
            run.failures.append(f"POST {r.status_code}: {r.text[:200]}")
            continue
        rec = r.json()
        run.acks.append(t1 - t0)
        run.acked[rec["source_ref"]] = rec["id"]
        run.last_ack = t1
        progress(len(run.acks))


async def supervisor(client: httpx.AsyncClient, run: Run, posting: asyncio.Event) -> None:
    """Lease the most valuable query, answer it with its center's ground truth; until the
    robots are done and the queue is empty."""
    while True:
        t0 = time.perf_counter()
        r = await client.post("/api/v1/queries/next", params={"stream": STREAM})
        if r.status_code == 204:
            if posting.is_set():
                return
            await asyncio.sleep(0.5)
            continue
        if r.status_code != 200:
            run.failures.append(f"lease {r.status_code}: {r.text[:200]}")
            await asyncio.sleep(0.5)
            continue
        q = r.json()
        center = (await client.get(f"/api/v1/objects/{q['object_id']}")).json()
        a = await client.post(
            f"/api/v1/queries/{q['id']}/answer", json={"label": center["ground_truth"]}
        )
        if a.status_code == 409:
            # Between the lease and the answer the clusterer dissolved the center (the
            # query is withdrawn): the service's answer, not a failure.
            run.refused.append(a.json()["detail"])
            continue
        if a.status_code != 200:
            run.failures.append(f"answer {a.status_code}: {a.text[:200]}")
            continue
        run.answers.append(time.perf_counter() - t0)


async def feed(work: asyncio.Queue[bytes | None], args: argparse.Namespace, robots: int) -> None:
    """Draw the stream on a thread, one chunk ahead, into the robots' queue."""
    chunks = bodies(args.n, args.d, args.classes, args.seed, args.chunk)
    while (part := await asyncio.to_thread(next, chunks, None)) is not None:
        for b in part:
            await work.put(b)
    for _ in range(robots):
        await work.put(None)


async def drive(server: Server, key: str, token: str, args: argparse.Namespace) -> Run:
    run = Run()
    limits = httpx.Limits(max_connections=args.robots + 2)
    timeout = httpx.Timeout(300.0)
    robot_client = httpx.AsyncClient(
        base_url=server.url, headers={"X-API-Key": key}, limits=limits, timeout=timeout
    )
    sup_client = httpx.AsyncClient(
        base_url=server.url, headers={"Authorization": f"Bearer {token}"}, timeout=timeout
    )
    work: asyncio.Queue[bytes | None] = asyncio.Queue(maxsize=2 * args.chunk)
    posting_done = asyncio.Event()
    step = max(args.n // 20, 1)

    def progress(done: int) -> None:
        if done % step == 0:
            print(
                f"  {done:>6} acknowledged  {time.perf_counter() - run.first_post:7.1f} s",
                flush=True,
            )

    async with robot_client, sup_client:
        feeder = asyncio.create_task(feed(work, args, args.robots))
        await asyncio.sleep(0)
        run.first_post = time.perf_counter()
        sup = asyncio.create_task(supervisor(sup_client, run, posting_done))
        await asyncio.gather(
            *(robot(robot_client, work, run, progress) for _ in range(args.robots))
        )
        await feeder
        posting_done.set()
        await sup
    return run


# --------------------------------------------------------------------------- reading back
def all_objects(client: httpx.Client) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []
    after = 0
    while True:
        page = client.get("/api/v1/objects", params={"after": after, "limit": 1000}).json()["data"]
        out.extend(page)
        if len(page) < 1000:
            return out
        after = page[-1]["id"]


def db_bytes(server: Server, pg_db: str | None) -> int:
    if pg_db is None:
        return sum(p.stat().st_size for p in server.data_dir.glob("oscl.db*") if p.is_file())
    import psycopg

    with psycopg.connect(PG_ADMIN) as conn:
        row = conn.execute("SELECT pg_database_size(%s)", (pg_db,)).fetchone()
    return int(row[0]) if row else 0


def pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs) * 1000.0, q)) if xs else float("nan")


@contextlib.contextmanager
def postgres_database() -> Iterator[str]:
    import psycopg

    name = f"oscl_long_{secrets.token_hex(4)}"
    with psycopg.connect(PG_ADMIN, autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    try:
        yield name
    finally:
        with psycopg.connect(PG_ADMIN, autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--n", type=int, default=PAPER_N)
    p.add_argument("--d", type=int, default=PAPER_D)
    p.add_argument("--classes", type=int, default=PAPER_CLASSES)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--robots", type=int, default=4, help="concurrent posting clients")
    p.add_argument("--chunk", type=int, default=256, help="vectors drawn at a time")
    p.add_argument("--store", choices=("sqlite", "postgres"), default="sqlite")
    p.add_argument(
        "--learner",
        choices=("active", "exemplar"),
        default="active",
        help="the stream's learner (OSCL_LEARNER of the server; default: the default learner)",
    )
    p.add_argument(
        "--budget",
        type=float,
        help="the default learner's share of objects to ask about (OSCL_BUDGET; default: "
        "the server's): match exemplar's queries to compare the two at equal answers",
    )
    p.add_argument("--data-dir", type=Path, help="keep the store here (default: a temp dir)")
    p.add_argument("--json", type=Path, help="write the figures here")
    args = p.parse_args(argv)

    with contextlib.ExitStack() as stack:
        if args.data_dir is None:
            args.data_dir = Path(
                stack.enter_context(tempfile.TemporaryDirectory(prefix="oscl-long-"))
            )
        args.data_dir.mkdir(parents=True, exist_ok=True)
        env = {k: v for k, v in os.environ.items() if not k.startswith("OSCL_")}
        env.update(
            {"OSCL_LOG_FORMAT": "text", "OSCL_LOG_LEVEL": "WARNING", "OSCL_LEARNER": args.learner}
        )
        if args.budget is not None:
            env["OSCL_BUDGET"] = str(args.budget)
        pg_db = None
        if args.store == "postgres":
            pg_db = stack.enter_context(postgres_database())
            env["OSCL_DATABASE_URL"] = f"postgresql+psycopg://postgres@127.0.0.1:5432/{pg_db}"
        key = _oscl("keys", "add", "long-robot", data_dir=args.data_dir, env=env).strip()
        _oscl(
            "users",
            "add",
            "sup",
            "--role",
            "supervisor",
            "--password-stdin",
            data_dir=args.data_dir,
            env=env,
            stdin=PASSWORD + "\n",
        )
        server = Server(args.data_dir, env, free_port())
        startup_s = server.start(120)
        token = httpx.post(
            f"{server.url}/api/v1/auth/token", data={"username": "sup", "password": PASSWORD}
        ).json()["access_token"]
        assert server.proc is not None
        raw = args.n * args.d * 4
        print(
            f"{args.n} × {args.d} float32 ({raw / 2**30:.2f} GiB raw) → {server.url} "
            f"({args.store}), {args.robots} robots, 1 supervisor",
            flush=True,
        )
        cpu: dict[str, Any] = {}
        with MemoryMeter(server.proc.pid) as mem, cpu_meter(server.proc.pid, cpu):
            run = asyncio.run(drive(server, key, token, args))
            drained = time.perf_counter()
            peak = mem.peak_hwm()
        with httpx.Client(base_url=server.url, headers={"X-API-Key": key}, timeout=300) as c:
            t0 = time.perf_counter()
            stats = c.get("/api/v1/stats").json()
            stats_ms = (time.perf_counter() - t0) * 1000
            objects = all_objects(c)
        size = db_bytes(server, pg_db)
        stop_s = server.stop()

        restart_s = server.start(1800)
        assert server.proc is not None
        restart_peak = _status_kb(server.proc.pid, "VmHWM") * 1024
        restart_rss = _tree_rss(server.proc.pid)
        with httpx.Client(base_url=server.url, headers={"X-API-Key": key}, timeout=300) as c:
            again = c.get("/api/v1/stats").json()
        server.stop()

    # ---------------------------------------------------------------- figures
    for s in (stats, again):
        for k in ("writer_backlog", "websocket_clients"):
            s.pop(k, None)
    by_ref = {o["source_ref"]: o for o in objects}
    missing = [r for r in run.acked if r not in by_ref]
    right = sum(o["label"] == o["ground_truth"] for o in objects)
    post_s = run.last_ack - run.first_post
    out = {
        "n": args.n,
        "d": args.d,
        "store": args.store,
        "robots": args.robots,
        "acknowledged": len(run.acked),
        "post_s": post_s,
        "until_queue_empty_s": drained - run.first_post,
        "objects_per_s": len(run.acked) / post_s if post_s else float("nan"),
        "ack_ms": {"p50": pct(run.acks, 50), "p99": pct(run.acks, 99), "max": pct(run.acks, 100)},
        "answers": len(run.answers),
        "answers_refused_409": len(run.refused),
        "answer_ms": {"p50": pct(run.answers, 50), "p99": pct(run.answers, 99)},
        "server_cpu_s": cpu["server_cpu_s"],  # the server process, every thread
        "client_cpu_s": cpu["client_cpu_s"],
        "startup_s": startup_s,
        "raw_feature_bytes": raw,
        "peak_rss_bytes": peak,
        "peak_over_raw": peak / raw,
        "rss_timeline": mem.samples[:: max(len(mem.samples) // 20, 1)],
        "db_bytes": size,
        "stats_ms": stats_ms,
        "clusters": stats["clusters"],
        "queries": stats["queries"],
        "labels": stats["labels"],
        "accuracy": right / len(objects) if objects else float("nan"),
        "stop_s": stop_s,
        "restart_s": restart_s,
        "restart_peak_rss_bytes": restart_peak,
        "restart_rss_bytes": restart_rss,
        "stats_equal_after_restart": stats == again,
        "missing": len(missing),
        "failures": run.failures[:20],
    }
    gib = 2**30
    print(
        f"posted {out['acknowledged']} in {post_s:.0f} s ({out['objects_per_s']:.1f} objects/s); "
        f"queue empty after {out['until_queue_empty_s']:.0f} s"
    )
    print(
        f"ack latency ms: p50 {out['ack_ms']['p50']:.1f}  p99 {out['ack_ms']['p99']:.1f}  "
        f"max {out['ack_ms']['max']:.1f}"
    )
    if out["server_cpu_s"] is not None:
        print(
            f"server CPU {out['server_cpu_s']:.0f} s "
            f"({1000 * out['server_cpu_s'] / max(len(run.acked), 1):.2f} ms per object, "
            f"answers included); client CPU {out['client_cpu_s']:.0f} s"
        )
    print(
        f"answers {out['answers']}: p50 {out['answer_ms']['p50']:.1f} ms, "
        f"p99 {out['answer_ms']['p99']:.1f} ms; {len(run.refused)} refused with 409 "
        "(the center dissolved between lease and answer)"
    )
    print(
        f"memory: peak {peak / gib:.2f} GiB = {out['peak_over_raw']:.2f}× the raw features "
        f"({raw / gib:.2f} GiB); database {size / gib:.2f} GiB"
    )
    print(
        "  rss over time: " + ", ".join(f"{t:.0f}s {b / gib:.1f}G" for t, b in out["rss_timeline"])
    )
    print(
        f"result: {stats['clusters']} clusters, queries {stats['queries']}, "
        f"labels {stats['labels']}, "
        f"accuracy {out['accuracy']:.4f}; /stats took {stats_ms:.0f} ms"
    )
    print(
        f"restart: stop {stop_s:.1f} s, healthy after {restart_s:.1f} s, "
        f"peak {restart_peak / gib:.2f} GiB, resident {restart_rss / gib:.2f} GiB, "
        f"stats equal: {out['stats_equal_after_restart']}"
    )
    ok = not missing and not run.failures and out["stats_equal_after_restart"]
    print("PASS" if ok else f"FAIL: {len(missing)} missing, failures {run.failures[:3]}")
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())

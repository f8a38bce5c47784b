"""How long a label import holds the writer: a robot's posts while known labels go in.

    python benchmarks/import_hold.py                        # n = 3,000, d = 2,000
    python benchmarks/import_hold.py --n 5000 --slices 0.05,0.2,100000

For each value of ``--slices`` (``OSCL_IMPORT_SLICE_S``: how long one writer command
of an import applies rows before the writer serves what was queued meanwhile;
100,000 s, with ``OSCL_IMPORT_CHUNK_ROWS`` as large, puts a whole file in one
command, as the import did before) an
``oscl serve`` on SQLite with the default learner gets ``--n`` objects of the
synthetic stream of ``insertion.py`` (batches of 64, nobody answering), then one
supervisor imports every object's ground truth as a known label (CSV by object id, one request)
while a robot posts single objects of the same stream in a closed loop. Under the
default learner each known label is an answer, one pass over the stream, so the
import takes a while either way; what the slices change is whether the robot is
served meanwhile.

Prints per setting: the import's wall time and its rows per second, the robot's
posts during the import and their acknowledgement latency (p50, p99, max). Exits 1
if a request fails or the import applies fewer rows than it was given.
"""

from __future__ import annotations

import argparse
import asyncio
import io
import json
import sys
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _live import (  # noqa: E402
    API,
    BenchError,
    Counts,
    bearer_token,
    encode,
    feature_stream,
    latency_stats,
    object_doc,
    post_objects,
    start_server,
)

STREAM = "default"
BATCH = 64


async def _fill(server: Any, X: np.ndarray, y: np.ndarray) -> list[int]:
    """Post the stream in batches; the ids in stream order."""
    ids: list[int] = []
    counts = Counts()
    async with server.robot(timeout=300.0) as client:
        for start in range(0, len(X), BATCH):
            docs = [
                object_doc(x, STREAM, f"c{label}")
                for x, label in zip(X[start : start + BATCH], y[start : start + BATCH], strict=True)
            ]
            body = encode({"objects": docs})
            acks = await post_objects(client, body, len(docs), counts, batched=True)
            ids += [int(a["id"]) for a in acks]
    return ids


async def _robot(server: Any, X: np.ndarray, stop: asyncio.Event, out: list[float]) -> None:
    """Single posts in a closed loop until ``stop``; their latencies into ``out``."""
    counts = Counts()
    async with server.robot(timeout=600.0) as client:
        i = 0
        while not stop.is_set():
            body = encode(object_doc(X[i % len(X)], STREAM))
            t0 = time.perf_counter()
            await post_objects(client, body, 1, counts, batched=False)
            out.append(time.perf_counter() - t0)
            i += 1


async def _run(server: Any, args: argparse.Namespace) -> dict[str, Any]:
    X, y = feature_stream(args.n, args.d, classes=args.classes, seed=args.seed)
    ids = await _fill(server, X, y)
    rows = io.StringIO()
    rows.write("object_id,label,kind\n")
    for oid, label in zip(ids, y, strict=True):
        rows.write(f"{oid},c{label},human\n")
    body = rows.getvalue().encode()
    async with httpx.AsyncClient(base_url=server.url, timeout=3600.0) as sup:
        token = await bearer_token(sup, server.username, server.password)
        stop = asyncio.Event()
        lat: list[float] = []
        robot = asyncio.create_task(_robot(server, X[::-1].copy(), stop, lat))
        await asyncio.sleep(1.0)  # the robot's loop is running
        before = len(lat)
        t0 = time.perf_counter()
        r = await sup.post(
            f"{API}/streams/{STREAM}/labels:import",
            content=body,
            headers={"Authorization": f"Bearer {token}", "Content-Type": "text/csv"},
        )
        wall = time.perf_counter() - t0
        stop.set()
        await robot  # its post in flight, which waited for the import, counts
        during = lat[before:]
    if r.status_code != 200:
        raise BenchError(f"import: {r.status_code} {r.text[:300]}")
    done = r.json()
    if done["human"] + done["unchanged"] != len(ids):
        raise BenchError(f"import applied {done['human']} + {done['unchanged']} of {len(ids)}")
    return {
        "import_s": wall,
        "rows_per_s": len(ids) / wall,
        "posts_during": len(during),
        "ack_ms": latency_stats(during) if during else None,
        "changed": done["changed"],
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--n", type=int, default=3000)
    p.add_argument("--d", type=int, default=2000)
    p.add_argument("--classes", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--slices", default="0.2,100000", help="OSCL_IMPORT_SLICE_S values")
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)
    results: dict[str, Any] = {}
    for slice_s in (float(c) for c in args.slices.split(",")):
        env = {
            "OSCL_IMPORT_SLICE_S": str(slice_s),
            "OSCL_IMPORT_CHUNK_ROWS": str(max(args.n, 1024)),
            "OSCL_LOG_LEVEL": "WARNING",
        }
        with start_server(env=env) as server:
            res = asyncio.run(_run(server, args))
        results[str(slice_s)] = res
        ack = res["ack_ms"]
        acks = (
            "no post was answered during it"
            if ack is None
            else f"p50 {ack['p50_ms']:.0f}, p99 {ack['p99_ms']:.0f}, max {ack['max_ms']:.0f} ms"
        )
        print(
            f"slices of {slice_s:g} s: {args.n} known labels in {res['import_s']:.1f} s "
            f"({res['rows_per_s']:.0f} rows/s); the robot's posts meanwhile: "
            f"{res['posts_during']}, {acks}",
            flush=True,
        )
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except BenchError as exc:
        print(f"FAIL: {exc}", file=sys.stderr)
        sys.exit(1)

"""What numbering events inside the commit costs, with several writers on one PostgreSQL.

    python benchmarks/event_order.py --url postgresql+psycopg://postgres@127.0.0.1:5432/postgres

Creates a fresh database on that server (dropped after) and runs ``--writers``
processes at once, each committing ``--commits`` group commits of ``--events`` event
rows (and as many small object-sized rows, the rest of a commit) through
:meth:`app.db.repository.Repository.write`, without the one-row writer fence (which
serializes whole commits today; per-stream fences will not), in three variants:

- ``ahead``: event ids drawn ahead from the sequence in blocks, no lock, no NOTIFY
  (the old scheme: ids do NOT increase in commit order across writers);
- ``notify``: as ``ahead`` plus the commit's NOTIFY (PostgreSQL serializes the commit
  of notifying transactions itself);
- ``ordered``: what the service does: the advisory lock, ``nextval`` in the commit,
  the NOTIFY.

Prints commits/s (all writers together) and per-commit latency p50 / p99 for each,
the medians of ``--repeat`` interleaved runs.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import secrets
import statistics
import sys
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

VARIANTS = ("ahead", "notify", "ordered")


def _writer(
    url: str, variant: str, commits: int, events: int, seed: int, out: Any, go: Any
) -> None:
    from app.db import repository as r
    from app.db.engine import make_engine

    class Unfenced(r.Repository):
        def _fence(self, conn: Any, values: dict[str, Any]) -> None:
            pass

    from sqlalchemy import insert, text

    from app.db.tables import events_t

    def drawn_ahead(conn: Any, ws: r.WriteSet) -> None:
        conn.execute(insert(events_t), ws.events)
        if variant == "notify":
            payload = json.dumps({"last": ws.events[-1]["id"], "streams": []})
            conn.execute(text("SELECT pg_notify(:c, :p)"), {"c": r.EVENTS_CHANNEL, "p": payload})

    if variant != "ordered":
        r._insert_events_ordered = drawn_ahead
    engine = make_engine(url)
    repo = Unfenced(engine)
    held: list[int] = []
    lat: list[float] = []
    now = datetime.now(UTC)
    held.extend(repo.reserve_ids("events", 256))
    out.put("ready")
    go.wait()
    start = time.perf_counter()
    for c in range(commits):
        ws = r.WriteSet()
        for k in range(events):
            if not held:
                held.extend(repo.reserve_ids("events", 256))
            eid = held.pop(0)
            data = {"writer": seed, "commit": c, "k": k}
            ws.events.append(
                {
                    "id": eid,
                    "stream_id": None,
                    "type": "bench",
                    "data": json.dumps(data),
                    "created_at": now,
                }
            )
            ws.pushed.append({"id": eid, "type": "bench", "stream": None, "data": data})
        t0 = time.perf_counter()
        repo.write(ws)
        lat.append(time.perf_counter() - t0)
    end = time.perf_counter()
    engine.dispose()
    out.put((start, end, lat))


def _run(url: str, variant: str, writers: int, commits: int, events: int) -> dict[str, float]:
    ctx = multiprocessing.get_context("spawn")
    q = ctx.Queue()
    go = ctx.Event()
    procs = [
        ctx.Process(target=_writer, args=(url, variant, commits, events, i, q, go))
        for i in range(writers)
    ]
    for p in procs:
        p.start()
    for _ in procs:
        assert q.get(timeout=600) == "ready"
    go.set()  # (perf_counter is one clock for every process of the machine)
    lats: list[float] = []
    starts, ends = [], []
    for _ in procs:
        start, end, lat = q.get(timeout=600)
        starts.append(start)
        ends.append(end)
        lats += lat
    for p in procs:
        p.join()
    wall = max(ends) - min(starts)
    lats.sort()
    return {
        "commits_per_s": round(len(lats) / wall, 1),
        "p50_ms": round(1000 * lats[len(lats) // 2], 2),
        "p99_ms": round(1000 * lats[min(len(lats) - 1, int(len(lats) * 0.99))], 2),
        "wall_s": round(wall, 2),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--url", default="postgresql+psycopg://postgres@127.0.0.1:5432/postgres")
    ap.add_argument("--writers", type=int, default=2)
    ap.add_argument("--commits", type=int, default=300)
    ap.add_argument("--events", type=int, default=4, help="events per commit")
    ap.add_argument("--repeat", type=int, default=3, help="runs of each variant (medians)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()

    import psycopg
    from sqlalchemy.engine import make_url

    from app.db.engine import make_engine, migrate

    base = make_url(args.url)
    admin = base.set(drivername="postgresql").render_as_string(hide_password=False)
    name = f"oscl_bench_{secrets.token_hex(4)}"
    with psycopg.connect(admin, autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    try:
        url = base.set(database=name).render_as_string(hide_password=False)
        engine = make_engine(url)
        migrate(engine)
        engine.dispose()
        runs: dict[str, list[dict[str, float]]] = {v: [] for v in VARIANTS}
        for _ in range(args.repeat):  # interleaved, so that the machine's load drifts alike
            for variant in VARIANTS:
                runs[variant].append(_run(url, variant, args.writers, args.commits, args.events))
        results: dict[str, Any] = {}
        for variant, got in runs.items():
            results[variant] = {k: statistics.median(r[k] for r in got) for k in got[0]} | {
                "repeats": len(got)
            }
            print(variant, results[variant], flush=True)
    finally:
        with psycopg.connect(admin, autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()

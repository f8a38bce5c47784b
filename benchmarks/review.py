"""The review queue's next item (issue 16): before and after the queue index (migration 0011).

    python benchmarks/review.py                          # n = 5,000 and 50,000, both stores
    python benchmarks/review.py --n 50000 --stores sqlite --repeat 50
    python benchmarks/review.py --explain                # PostgreSQL's plans, after

For each store (a fresh SQLite file; a fresh PostgreSQL database ``oscl_review_<random>``
on ``--postgres``, dropped at the end), each ``n`` and each labelling kind, rows are
written straight into ``objects`` (no writer): one stream of ``n`` objects and a second
of ``n / 10`` beside it (so the stream filter has something to leave out), clusters of
1 to 60 objects (sizes drawn from a geometric law, mean 12), 70 % of them with a human
center and machine labels on the satellites, the rest pending. Kinds:

- ``paper``: the paper's method, ``propagated`` labels without a confidence: every
  label ties on the confidence and the cluster's mass decides (the worst case for an
  index on confidence);
- ``active``: the default learner, ``predicted`` labels with a vote share of 5 nearest
  answers as confidence (0.2 … 1.0, most of them 1.0).

The reviewer has skipped 30 labels near the queue's head and given 200 verdicts; other
reviewers 300 more. Then, on the schema before migration 0011 with the code before it
(a copy of the old ``next_item``, kept here: the whole queue sorted, an OFFSET for the
sampled pick) and on the schema after it with :class:`app.db.reads.review.ReviewReads`,
``--repeat`` calls each of an uncertain and a sampled pick (each call with a new
verdict count, so the sampled draws differ) are timed: the median and p90 wall time of
a call, the CPU milliseconds per call of this process (``cpu ms``: SQLite runs in it)
and of the database's PostgreSQL backends (``db cpu``, from ``/proc``; clock ticks of
10 ms, so read it over the 20 calls). Before and after must give the same uncertain pick
(the rule is the same; the sampled pick is a different uniform draw), else exit 1.
PostgreSQL tables are ``VACUUM ANALYZE``d after loading, as autovacuum would do to a
table of that size. Use ``NUMBA_NUM_THREADS=1`` and a quiet machine; the load average is
printed with each store.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import random
import statistics
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from alembic import command  # noqa: E402
from alembic.config import Config  # noqa: E402
from sqlalchemy import Engine, exists, func, insert, select, text  # noqa: E402

from app.db.engine import MIGRATIONS, make_engine  # noqa: E402
from app.db.reads.review import MACHINE, SAMPLE_EVERY, ReviewReads, reviews_t  # noqa: E402
from app.db.tables import objects_t, streams_t, users_t  # noqa: E402

PG_ADMIN = "postgresql://postgres@127.0.0.1:5432/postgres"
NOW = datetime(2026, 12, 18, 12, 0, tzinfo=UTC)
REVIEWER = 1


# --------------------------------------------------------------------------- the old code


def legacy_next_item(
    engine: Engine, stream_id: int, user_id: int, pick: str | None, done: int
) -> tuple[int, str, int, int] | None:
    """``ReviewReads.next_item`` as it was before migration 0011 (commit c5d17df), with the
    verdict count given: the whole queue, a mass per cluster of the stream, sorted."""
    o, r = objects_t, reviews_t
    mass = (
        select(o.c.center_id, func.count().label("mass"))
        .where(o.c.stream_id == stream_id)
        .group_by(o.c.center_id)
        .subquery()
    )
    skipped = exists().where(
        r.c.object_id == o.c.id,
        r.c.user_id == user_id,
        r.c.verdict == "skip",
        r.c.shown_label == o.c.label,
    )
    queue = (
        select(o.c.id, mass.c.mass)
        .join(mass, mass.c.center_id == o.c.center_id)
        .where(
            o.c.stream_id == stream_id,
            o.c.label_source.in_(MACHINE),
            o.c.label.is_not(None),
            ~skipped,
        )
        .order_by(func.coalesce(o.c.label_confidence, -1.0), mass.c.mass.desc(), o.c.id)
    )
    reason = pick or ("sampled" if done % SAMPLE_EVERY == SAMPLE_EVERY - 1 else "uncertain")
    with engine.connect() as conn:
        n = int(conn.execute(select(func.count()).select_from(queue.subquery())).scalar_one())
        if n == 0:
            return None
        if reason == "sampled" and n > 1:
            at = random.Random(f"{user_id}:{stream_id}:{done}").randrange(1, n)
        else:
            at, reason = 0, "uncertain"
        row = conn.execute(queue.offset(at).limit(1)).one()
    return int(row[0]), reason, int(row[1]), n


# --------------------------------------------------------------------------- the rows


def _migrate(engine: Engine, to: str) -> None:
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    with engine.begin() as conn:
        cfg.attributes["connection"] = conn
        command.upgrade(cfg, to)


def load(engine: Engine, n: int, kind: str, seed: int = 0) -> dict[str, int]:
    """The two streams' objects, the users and the reviews; what was written."""
    rng = random.Random(seed)
    objects: list[dict[str, Any]] = []
    oid = 0
    for stream_id, size in ((1, n), (2, max(1, n // 10))):
        vertex = 0
        while vertex < size:
            members = min(size - vertex, min(60, 1 + int(rng.expovariate(1 / 11))))
            labelled = rng.random() < 0.7
            center = oid + 1
            for k in range(members):
                oid += 1
                if k == 0:
                    src, conf = ("human", 1.0) if labelled else ("pending", None)
                elif not labelled:
                    src, conf = "pending", None
                elif kind == "paper":
                    src, conf = "propagated", None
                else:
                    share = rng.choices([1.0, 0.8, 0.6, 0.4, 0.2], [70, 15, 8, 5, 2])[0]
                    src, conf = "predicted", share
                objects.append(
                    {
                        "id": oid,
                        "stream_id": stream_id,
                        "vertex": vertex,
                        "kind": "features",
                        "role": 1 if k == 0 else 2,
                        "center_id": center,
                        "stored_delta": None if k == 0 else 0.5,
                        "queried": k == 0 and labelled,
                        "label": None if src == "pending" else f"c{center % 40}",
                        "label_source": src,
                        "label_confidence": conf,
                        "created_at": NOW,
                    }
                )
                vertex += 1
    with engine.begin() as conn:
        for sid in (1, 2):
            conn.execute(
                insert(streams_t).values(id=sid, name=f"s{sid}", params="{}", created_at=NOW)
            )
        for uid in (1, 2, 3):
            conn.execute(
                insert(users_t).values(
                    id=uid,
                    name=f"u{uid}",
                    password_hash="x",
                    role="supervisor",
                    created_at=NOW,
                    disabled=False,
                )
            )
        for i in range(0, len(objects), 5000):
            conn.execute(insert(objects_t), objects[i : i + 5000])
    machine = [x for x in objects if x["stream_id"] == 1 and x["label_source"] in MACHINE]
    # The reviewer skipped 30 of the least sure (the queue's head region), and gave
    # 200 verdicts on others; the other two reviewers 300 between them.
    low = sorted(machine, key=lambda x: (x["label_confidence"] or -1.0, x["id"]))
    reviews: list[dict[str, Any]] = []

    def review(x: dict[str, Any], user: int, verdict: str) -> None:
        reviews.append(
            {
                "stream_id": 1,
                "object_id": x["id"],
                "user_id": user,
                "verdict": verdict,
                "reason": "uncertain",
                "shown_label": x["label"],
                "shown_source": x["label_source"],
                "shown_confidence": x["label_confidence"],
                "label": None,
                "created_at": NOW,
            }
        )

    for x in low[:30]:
        review(x, REVIEWER, "skip")
    for x in rng.sample(machine, min(len(machine), 500)):
        review(x, REVIEWER if len(reviews) < 230 else rng.choice((2, 3)), "agree")
    with engine.begin() as conn:
        conn.execute(insert(reviews_t), reviews)
    return {"objects": len(objects), "queue": len(machine), "reviews": len(reviews)}


# --------------------------------------------------------------------------- timing


def _backend_cpu(engine: Engine) -> float:
    """CPU seconds so far of this database's PostgreSQL backends (``/proc``: the server
    runs on this machine); 0 on SQLite, which runs in this process."""
    if engine.dialect.name != "postgresql":
        return 0.0
    with engine.connect() as conn:
        pids = conn.execute(
            text("SELECT pid FROM pg_stat_activity WHERE datname = current_database()")
        ).scalars()
        total = 0
        for pid in pids:
            try:
                fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            total += int(fields[11]) + int(fields[12])  # utime, stime (ticks)
    return total / os.sysconf("SC_CLK_TCK")


def _time(engine: Engine, call: Any, repeat: int) -> tuple[list[float], float, float, list[Any]]:
    """Wall seconds of each call, this process's and the database backends' CPU seconds
    per call, the answers."""
    walls, out = [], []
    cpu0, db0 = time.process_time(), _backend_cpu(engine)
    for i in range(repeat):
        t0 = time.perf_counter()
        out.append(call(i))
        walls.append(time.perf_counter() - t0)
    cpu, db = time.process_time() - cpu0, _backend_cpu(engine) - db0
    return walls, cpu / repeat, db / repeat, out


def _ms(walls: Sequence[float]) -> str:
    s = sorted(walls)
    p90 = s[min(len(s) - 1, round(0.9 * (len(s) - 1)))]
    return f"{1000 * statistics.median(s):8.2f} {1000 * p90:8.2f}"


def _analyze(engine: Engine) -> None:
    if engine.dialect.name == "postgresql":
        with engine.connect() as conn:
            conn.execution_options(isolation_level="AUTOCOMMIT").execute(text("VACUUM ANALYZE"))


def measure(engine: Engine, n: int, kind: str, repeat: int) -> tuple[list[str], bool]:
    """Rows of the table for one store, size and kind; whether before == after."""
    _migrate(engine, "0010")
    counts = load(engine, n, kind)
    _analyze(engine)
    store = engine.dialect.name
    rows, same = [], True
    results: dict[str, list[Any]] = {}
    reads = ReviewReads(engine)
    for phase in ("before", "after"):
        if phase == "after":
            _migrate(engine, "head")
            _analyze(engine)
        for pick in ("uncertain", "sampled"):
            if phase == "before":

                def call(i: int, pick: str = pick) -> Any:
                    # The count of verdicts moves the seed, as each verdict does.
                    return legacy_next_item(engine, 1, REVIEWER, pick, 200 + i)

            else:

                def call(i: int, pick: str = pick) -> Any:
                    return reads.next_item(1, REVIEWER, pick)

            call(0)  # warm: connection, plan caches
            walls, cpu, db, out = _time(engine, call, repeat)
            results[f"{phase}:{pick}"] = out
            rows.append(
                f"{store:10} {kind:6} {n:7d} {counts['queue']:6d} {phase:6} {pick:9} "
                f"{_ms(walls)} {1000 * cpu:8.2f} {1000 * db:8.2f}"
            )
    before, after = results["before:uncertain"][0], results["after:uncertain"][0]
    if before[:2] != after[:2] or before[3] != after[3] or before[2] != after[2]:
        same = False
        rows.append(f"MISMATCH: before {before}, after {after}")
    return rows, same


@contextlib.contextmanager
def open_store(store: str, admin: str) -> Iterator[Engine]:
    if store == "sqlite":
        with tempfile.TemporaryDirectory(prefix="oscl-review-") as d:
            engine = make_engine(f"sqlite:///{Path(d) / 'review.db'}")
            try:
                yield engine
            finally:
                engine.dispose()
        return
    from _live import fresh_database

    with fresh_database(admin, "oscl_review") as (url, _dsn):
        engine = make_engine(url)
        try:
            yield engine
        finally:
            engine.dispose()


def explain(admin: str, n: int) -> None:
    """PostgreSQL's plans for the queries of one uncertain and one sampled pick."""
    with open_store("postgresql", admin) as engine:
        _migrate(engine, "head")
        load(engine, n, "paper")
        _analyze(engine)
        seen: list[tuple[str, Any]] = []

        from sqlalchemy import event

        @event.listens_for(engine, "before_cursor_execute")
        def keep(conn: Any, cursor: Any, statement: str, params: Any, *_: Any) -> None:
            if statement.lstrip().upper().startswith("SELECT"):
                seen.append((statement, params))

        reads = ReviewReads(engine)
        reads.next_item(1, REVIEWER, "uncertain")
        reads.next_item(1, REVIEWER, "sampled")
        event.remove(engine, "before_cursor_execute", keep)
        with engine.connect() as conn:
            for sql, params in seen:
                print("--", " ".join(sql.split())[:300])
                plan = conn.exec_driver_sql(f"EXPLAIN ANALYZE {sql}", params).all()
                print("\n".join("   " + r[0] for r in plan))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--n", default="5000,50000", help="stream sizes, comma-separated")
    p.add_argument("--stores", default="sqlite,postgresql")
    p.add_argument("--kinds", default="paper,active")
    p.add_argument("--repeat", type=int, default=20, help="calls timed per pick")
    p.add_argument("--postgres", default=PG_ADMIN, help=f"where databases are made ({PG_ADMIN})")
    p.add_argument("--explain", action="store_true", help="print PostgreSQL's plans and stop")
    args = p.parse_args(argv)
    if args.explain:
        explain(args.postgres, int(args.n.split(",")[-1]))
        return 0
    print(f"NUMBA_NUM_THREADS={os.environ.get('NUMBA_NUM_THREADS', '-')}")
    print(
        f"{'store':10} {'kind':6} {'n':>7} {'queue':>6} {'code':6} {'pick':9} "
        f"{'p50 ms':>8} {'p90 ms':>8} {'cpu ms':>8} {'db cpu':>8}"
    )
    ok = True
    for store in args.stores.split(","):
        print(f"# {store}: load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
        for n in (int(x) for x in args.n.split(",")):
            for kind in args.kinds.split(","):
                with open_store(store, args.postgres) as engine:
                    rows, same = measure(engine, n, kind, args.repeat)
                print("\n".join(rows), flush=True)
                ok = ok and same
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())

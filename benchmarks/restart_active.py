"""The default learner's restart: stored neighbour lists against recomputing them (issue 12).

    python benchmarks/restart_active.py --n 5000 --d 2000     # a few minutes on 2 cores
    python benchmarks/restart_active.py --late                # answers only after the stream

A writer (no HTTP: the service's own writer thread, sessions and SQLite store) gets the
synthetic stream of ``long_stream.py`` (51 Gaussian classes, unit float32 vectors) in
commits of ``--batch`` objects, under the service's default learning settings; after
each commit a supervisor answers every open question with the ground truth, one answer
per commit (``--late``: only once the whole stream is in, the worst case for the
neighbour rows: the first answers enter nearly every object's list).

It prints, per commit, how many ``object_neighbours`` rows the answers wrote (the first
ones, and the mean and maximum of the later ones) against the object rows whose labels
the same commits updated, and the totals; then it loads the store twice in this
process: as stored (the lists are read) and with ``object_neighbours`` emptied, as a
store from before migration 0007 is (every list recomputed from every answer, what
every restart did before). Both loads must give the same session — graph, labels, and
every list bit for bit — or it exits 1. Times are wall and CPU seconds of
``Writer.load`` (CPU: every thread of the process), with the load average.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sqlalchemy import text  # noqa: E402

from app.db.accounts import Accounts  # noqa: E402
from app.db.engine import make_engine, migrate  # noqa: E402
from app.db.repository import Repository, WriteSet  # noqa: E402
from app.services.writer import NewObject, Writer  # noqa: E402
from app.settings import Settings  # noqa: E402
from oscl_core.evaluation.synthetic import stream_chunks  # noqa: E402

STREAM = "restart"
WAIT_S = 600.0


class CountingRepository(Repository):
    """Counts, per group commit, the neighbour rows and the object rows it writes."""

    def __init__(self, *args: Any, **kw: Any) -> None:
        super().__init__(*args, **kw)
        self.commits: list[tuple[str, int, int]] = []  # (kind, neighbour rows, object updates)
        self.kind = "insert"

    def write(self, ws: WriteSet) -> None:
        super().write(ws)
        self.commits.append((self.kind, len(ws.neighbours), len(ws.object_updates)))


def _answer_open(w: Writer, repo: CountingRepository, user: int, truth: dict[int, str]) -> int:
    repo.kind = "answer"
    done = 0
    while True:
        pending = list(w.snapshot(STREAM)["open"].items())  # (object id, query id)
        if not pending:
            break
        for oid, qid in pending:
            w.answer(qid, truth[oid], user).result(WAIT_S)
            done += 1
    repo.kind = "insert"
    return done


def _snap(w: Writer) -> dict[str, Any]:
    """The in-memory graph with the stored δ as bit patterns (a center's NaN compares)."""
    snap = w.snapshot(STREAM)
    return {**snap, "stored": [float(d).hex() for d in snap["stored"]]}


def _lists(w: Writer) -> tuple[bytes, bytes]:
    st = w.sessions.by_name[STREAM]
    assert st.active is not None
    idx, dist = st.active.neighbour_lists(range(len(st.ids)))
    return idx.tobytes(), dist.tobytes()


def _timed_load(repo: Repository, settings: Settings) -> tuple[Writer, float, float]:
    w = Writer(repo, settings)
    t0, c0 = time.perf_counter(), time.process_time()
    w.load()
    return w, time.perf_counter() - t0, time.process_time() - c0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--n", type=int, default=5000)
    p.add_argument("--d", type=int, default=2000)
    p.add_argument("--classes", type=int, default=51)
    p.add_argument("--batch", type=int, default=25, help="objects per insert commit")
    p.add_argument("--late", action="store_true", help="answer only after the whole stream")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)

    with tempfile.TemporaryDirectory(prefix="oscl-restart-") as tmp:
        env_free = {k: os.environ.pop(k) for k in [k for k in os.environ if k.startswith("OSCL_")]}
        settings = Settings(data_dir=Path(tmp), learner="active", dev=False, log_level="WARNING")
        os.environ.update(env_free)
        engine = make_engine(settings.url, sqlite_synchronous="NORMAL")
        migrate(engine)
        repo = CountingRepository(engine)
        user = Accounts(engine).add_user("sup", "supervisor", "not-a-real-hash")
        w = Writer(repo, settings)
        w.load()
        w.start()
        truth: dict[int, str] = {}
        answers = 0
        t0 = time.perf_counter()
        chunks = stream_chunks(args.n, args.d, n_classes=args.classes, seed=args.seed)
        for X, y in chunks:
            for i in range(0, len(X), args.batch):
                objs = [NewObject(stream=STREAM, vector=x) for x in X[i : i + args.batch]]
                recs = w.insert(objs).result(WAIT_S)
                truth.update(
                    (int(r["id"]), f"c{c}")
                    for r, c in zip(recs, y[i : i + args.batch].tolist(), strict=True)
                )
                if not args.late:
                    answers += _answer_open(w, repo, user, truth)
        answers += _answer_open(w, repo, user, truth)
        build_s = time.perf_counter() - t0
        w.stop()
        snap, lists = _snap(w), _lists(w)

        ans = [(nb, ob) for kind, nb, ob in repo.commits if kind == "answer"]
        ins = [(nb, ob) for kind, nb, ob in repo.commits if kind == "insert"]
        nb_rows = np.array([a[0] for a in ans])
        ob_rows = np.array([a[1] for a in ans])
        when = "after the stream" if args.late else "all along"
        print(f"{args.n} × {args.d}, {answers} answers ({when}), built in {build_s:.0f} s")
        first = ", ".join(f"{a}/{b}" for a, b in ans[:10])
        print(f"neighbour rows / label rows written by the first 10 answers: {first}")
        if len(ans) > 10:
            print(
                f"later answers: neighbour rows mean {nb_rows[10:].mean():.1f} "
                f"max {nb_rows[10:].max()}, label rows mean {ob_rows[10:].mean():.1f}"
            )
        print(
            f"totals: answers wrote {nb_rows.sum()} neighbour rows "
            f"({nb_rows.sum() / max(args.n, 1):.1f} per object) and updated {ob_rows.sum()} "
            f"object rows; inserts wrote {sum(a[0] for a in ins)} neighbour rows "
            f"(one per object)"
        )

        with engine.connect() as conn:
            stored = conn.execute(text("SELECT count(*) FROM object_neighbours")).scalar_one()
        print(f"object_neighbours: {stored} rows")

        load_a = os.getloadavg()[0]
        stored_w, wall_a, cpu_a = _timed_load(repo, settings)
        ok_a = _snap(stored_w) == snap and _lists(stored_w) == lists
        with engine.begin() as conn:
            conn.execute(text("DELETE FROM object_neighbours"))
        load_b = os.getloadavg()[0]
        old_w, wall_b, cpu_b = _timed_load(repo, settings)
        ok_b = _snap(old_w) == snap and _lists(old_w) == lists
        print(
            f"load with stored lists:    {wall_a:6.2f} s wall, {cpu_a:6.2f} s CPU "
            f"(load average {load_a:.1f}); equal: {ok_a}"
        )
        print(
            f"load recomputing them:     {wall_b:6.2f} s wall, {cpu_b:6.2f} s CPU "
            f"(load average {load_b:.1f}); equal: {ok_b}"
        )
        engine.dispose()
    return 0 if ok_a and ok_b else 1


if __name__ == "__main__":
    raise SystemExit(main())

"""Accuracy per human answer: the default learner against the paper's methods and two baselines.

    python benchmarks/label_efficiency.py                      # KITTI drive 0001 + synthetic
    python benchmarks/label_efficiency.py runs/kitti.npz --shuffles 5 --json out.json

For every stream (an ``.npz`` of ``X``, ``y``; or ``kitti`` / ``d100`` / ``synthetic``)
and every order (file order, then ``--shuffles`` seeded shuffles), at the **same
number of human answers**:

* ``exemplar`` — the paper's method at its defaults; its number of answers N_ex sets
  the budget of the others (``--budget`` overrides it with a fixed share);
* ``active`` — the default learner (:class:`oscl_core.ActiveLearner`) with
  ``budget = N_ex / n``; it makes N answers, and every row below uses N;
* ``osc-lp`` — the paper's baseline, ϑ bisected until it asks about N objects
  (or as close as ϑ gets);
* ``random`` — one query at a random position in each of N equal blocks, each
  object predicted by its nearest human-labelled object (L1); the mean of 5 seeds;
* ``novelty`` — ask whenever the nearest labelled object is farther than a fixed
  θ, θ bisected *afterwards* so that exactly N are asked (hindsight: optimistic).

Columns: ``final`` (every object's label at the end; exemplar: the paper's accuracy,
centers counted correct), ``posting`` (the label the robot got back when it posted
the object, an object asked about counting wrong, for every method alike), ``V``
(V-measure of the final labels), ``answers``. The ``anytime`` curve answers the
other question of a supervisor who falls behind: nobody answers during the stream,
then the queue is answered in the order the service would show it (exemplar:
largest cluster first; active: :meth:`ActiveLearner.value`; baselines: stream
order), and the final accuracy is taken after 10, 25, 50 and 100 % of it.
Everything is seeded: the same command prints the same table.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from oscl_core.cluster.kernels import InverseCityBlock  # noqa: E402
from oscl_core.evaluation.datasets import Dataset, load_dataset  # noqa: E402
from oscl_core.evaluation.experiment import ExperimentConfig, run_experiment  # noqa: E402
from oscl_core.evaluation.metrics import cluster_quality  # noqa: E402
from oscl_core.evaluation.synthetic import make_stream  # noqa: E402
from oscl_core.labelling.active import ActiveLearner  # noqa: E402
from oscl_core.labelling.learner import Learner  # noqa: E402

SHARED = ROOT.parent / "shared"
KITTI = SHARED / "data" / "kitti_raw_2011_09_26_drive_0001"
L1 = InverseCityBlock(xi=0.0)
FRACTIONS = (0.1, 0.25, 0.5, 1.0)


# ----------------------------------------------------------------- streams
def stream(name: str, cache: Path) -> Dataset:
    if name == "d100":
        return load_dataset(SHARED / "conformance" / "stream_d100.npz")
    if name == "synthetic":  # overlapping classes: harder than the conformance stream
        X, y = make_stream(3000, 100, n_classes=15, rank=8, noise=1.2, seed=7)
        return Dataset(X, np.array([f"c{k}" for k in y]), "synthetic")
    if name == "kitti":
        out = cache / "kitti_generic_0.2.npz"
        if not out.exists():
            if not KITTI.is_dir():
                raise SystemExit(f"{KITTI} is absent: pass a features .npz instead")
            from app.cli import main as oscl

            cache.mkdir(parents=True, exist_ok=True)
            if oscl(["features", "--data", str(KITTI), "--out", str(out), "--quiet"]) != 0:
                raise SystemExit("oscl features failed")
        return load_dataset(out)
    return load_dataset(name)


# --------------------------------------------------------------- baselines
def nearest_label_run(
    X: NDArray[Any], y: NDArray[np.str_], ask: Callable[[int, float], bool]
) -> dict[str, Any]:
    """Stream X; ``ask(t, distance to the nearest labelled)`` decides; 1-NN labels."""
    labelled: list[int] = []
    posting = np.zeros(len(y), dtype=bool)
    for t in range(len(y)):
        d = L1.l1(X[t], X, np.asarray(labelled, dtype=np.int64)) if labelled else None
        near = float(d.min()) if d is not None else np.inf
        if ask(t, near):
            labelled.append(t)
        elif d is not None:
            posting[t] = y[labelled[int(d.argmin())]] == y[t]
    return {"labelled": labelled, "posting": posting}


def final_1nn(X: NDArray[Any], y: NDArray[np.str_], labelled: list[int]) -> NDArray[np.str_]:
    rows = np.asarray(labelled, dtype=np.int64)
    return np.array([y[rows[int(np.argmin(L1.l1(X[t], X, rows)))]] for t in range(len(y))])


def summarise(pred: NDArray[Any], y: NDArray[Any], posting: NDArray[np.bool_], n_ans: int):
    codes = {lab: i for i, lab in enumerate(sorted(set(map(str, pred))))}
    part = np.array([codes[str(p)] for p in pred], dtype=np.int64)
    return {
        "final": float(np.mean(pred == y)),
        "posting": float(posting.mean()),
        "V": cluster_quality(part, y)["v_measure"],
        "answers": n_ans,
    }


def random_baseline(X: NDArray[Any], y: NDArray[np.str_], n_ans: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    edges = np.linspace(0, len(y), n_ans + 1).astype(int)
    picks = {int(rng.integers(a, max(a + 1, b))) for a, b in itertools.pairwise(edges)}
    run = nearest_label_run(X, y, lambda t, near: t in picks)
    out = summarise(final_1nn(X, y, run["labelled"]), y, run["posting"], len(run["labelled"]))
    out["anytime"] = anytime_1nn(X, y, run["labelled"])
    return out


def novelty_hindsight(X: NDArray[Any], y: NDArray[np.str_], n_ans: int) -> dict:
    lo, hi = 0.0, float(L1.l1(X[0], X).max()) * 2
    best: dict[str, Any] | None = None
    for _ in range(20):
        theta = (lo + hi) / 2
        run = nearest_label_run(X, y, lambda t, near, th=theta: near > th)
        got = len(run["labelled"])
        if best is None or abs(got - n_ans) < abs(len(best["labelled"]) - n_ans):
            best = run
        if got == n_ans:
            break
        lo, hi = (theta, hi) if got > n_ans else (lo, theta)
    assert best is not None
    out = summarise(final_1nn(X, y, best["labelled"]), y, best["posting"], len(best["labelled"]))
    out["anytime"] = anytime_1nn(X, y, best["labelled"])
    return out


def anytime_1nn(X: NDArray[Any], y: NDArray[np.str_], queue: list[int]) -> list[float]:
    out = []
    for f in FRACTIONS:
        k = max(1, round(f * len(queue)))
        out.append(float(np.mean(final_1nn(X, y, queue[:k]) == y)))
    return out


# ------------------------------------------------------------ the learners
def learner_run(data: Dataset, method: str, **kw: Any) -> dict[str, Any]:
    result = run_experiment(data, ExperimentConfig(method=method, **kw))
    y = result.truth
    at = np.array([str(v) for v in result.at_insertion], dtype=object)
    posting = (at == y) & ~result.queried
    pred = np.array([str(p) for p in result.predicted], dtype=object)
    out = summarise(pred, y, posting, int(result.summary["queries"]))
    out["final"] = float(result.summary["accuracy"])  # exemplar: the paper's definition
    return out


def anytime_learner(data: Dataset, method: str, **kw: Any) -> list[float]:
    """Nobody answers during the stream; then the queue, in the service's order."""
    config = ExperimentConfig(method=method, **kw)
    lr = config.build(len(data))
    y = data.y
    for x in data.X:
        lr.insert(x)
    queue = lr.unanswered()
    total = len(queue)
    marks = {max(1, round(f * total)) for f in FRACTIONS}
    curve: dict[int, float] = {}
    for k in range(1, total + 1):
        if isinstance(lr, ActiveLearner):
            v = max(queue, key=lambda u: (lr.value(u), -u))
        else:
            v = max(queue, key=lambda u: (unlabelled_mass(lr, u), -u))
        queue.remove(v)
        lr.answer(v, str(y[v]))
        if k in marks:
            labels = np.array([lab.value for lab in lr.labels()], dtype=object)
            curve[k] = float(np.mean(labels == y))
    return [curve[max(1, round(f * total))] for f in FRACTIONS]


def unlabelled_mass(lr: Learner, center: int) -> int:
    human = lr.human_labels()
    members = (
        [center, *lr.clusterer.satellites(center)]
        if lr.clusterer.center_of(center) == center
        else [center]
    )
    return sum(1 for u in members if u not in human)


def match_osc_lp(data: Dataset, n_ans: int) -> dict[str, Any]:
    """OSC+LP with ϑ bisected to ask about ``n_ans`` objects (a higher ϑ keeps fewer edges
    and asks more), between the ICB similarities of the 90th and 1st percentile of
    the stream's L1 distances (a sample)."""
    X = data.X
    rows = np.random.default_rng(0).choice(len(X), size=min(len(X), 200), replace=False)
    d = np.concatenate([L1.l1(X[i], X, rows.astype(np.int64)) for i in rows[:50]])
    d = d[d > 0]
    lo, hi = 1.0 / float(np.quantile(d, 0.9)), 1.0 / float(np.quantile(d, 0.01))
    best: dict[str, Any] | None = None
    for _ in range(8):
        theta = float(np.sqrt(lo * hi))
        r = learner_run(data, "osc-lp", theta=theta)
        if best is None or abs(r["answers"] - n_ans) < abs(best["answers"] - n_ans):
            best = r
        if r["answers"] == n_ans:
            break
        lo, hi = (lo, theta) if r["answers"] > n_ans else (theta, hi)
    assert best is not None
    return best


# ---------------------------------------------------------------- the table
def one_order(data: Dataset, budget: float | None, osc: bool) -> dict[str, dict[str, Any]]:
    X, y = data.X, data.y
    rows: dict[str, dict[str, Any]] = {}
    rows["exemplar"] = learner_run(data, "exemplar")
    rows["exemplar"]["anytime"] = anytime_learner(data, "exemplar")
    b = budget if budget is not None else rows["exemplar"]["answers"] / len(y)
    rows["active"] = learner_run(data, "active", budget=b)
    rows["active"]["anytime"] = anytime_learner(data, "active", budget=b)
    n_ans = rows["active"]["answers"]
    if osc:
        rows["osc-lp"] = match_osc_lp(data, n_ans)
    seeds = [random_baseline(X, y, n_ans, s) for s in range(5)]
    rows["random"] = {
        k: (
            np.mean([s[k] for s in seeds], axis=0).tolist()
            if k == "anytime"
            else float(np.mean([s[k] for s in seeds]))
        )
        for k in seeds[0]
    }
    rows["novelty"] = novelty_hindsight(X, y, n_ans)
    return rows


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("streams", nargs="*", default=["kitti", "synthetic", "d100"])
    p.add_argument("--shuffles", type=int, default=5)
    p.add_argument("--budget", type=float, help="a fixed share instead of exemplar's")
    p.add_argument("--no-osc-lp", action="store_true", help="skip the ϑ bisection (slow)")
    p.add_argument("--cache", type=Path, default=Path("/tmp/oscl-bench-kitti"))
    p.add_argument("--json", type=Path)
    args = p.parse_args()
    report: dict[str, Any] = {}
    for name in args.streams:
        data = stream(name, args.cache)
        orders = [("file", None)] + [(f"shuffle {s}", s) for s in range(args.shuffles)]
        per: dict[str, dict[str, dict[str, Any]]] = {}
        for label, seed in orders:
            d = data
            if seed is not None:
                d = data.take(np.random.default_rng(seed).permutation(len(data)).astype(np.int64))
            per[label] = one_order(d, args.budget, not args.no_osc_lp)
            print_rows(f"{Path(name).stem} ({len(data)}), {label}", per[label])
        if args.shuffles:
            mean = {
                m: {
                    k: float(np.mean([per[o][m][k] for o, _ in orders[1:]]))
                    for k in ("final", "posting", "V", "answers")
                }
                for m in per["file"]
            }
            print_rows(f"{Path(name).stem}, mean of {args.shuffles} shuffles", mean)
        report[name] = per
    if args.json:
        args.json.write_text(json.dumps(report, indent=1))


def print_rows(title: str, rows: dict[str, dict[str, Any]]) -> None:
    print(f"\n{title}")
    head = f"  {'method':9s} {'final':>6s} {'posting':>8s} {'V':>6s} {'answers':>8s}"
    print(f"{head}   anytime @10/25/50/100 %")
    for m, r in rows.items():
        any_ = " ".join(f"{a:.3f}" for a in r.get("anytime", []))
        cells = f"{r['final']:6.3f} {r['posting']:8.3f} {r['V']:6.3f} {r['answers']:8.0f}"
        print(f"  {m:9s} {cells}   {any_}")
    sys.stdout.flush()


if __name__ == "__main__":
    main()

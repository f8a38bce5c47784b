"""The real LiDAR stream: KITTI drive 0001's 572 crops → HMP features → exemplar clustering.

    python benchmarks/kitti_stream.py --json kitti.json     # about 4 minutes on 2 cores

Reproduces the README's table with the commands a researcher would type
(``oscl learn-dictionaries``, ``oscl features``, then ``oscl experiment``'s runner
in-process), for range images at 0.2° (the paper's) and 0.1° per pixel and for
two dictionary sets: learned by K-SVD from these crops (unsupervised) and the
generic set learned from synthetic scenes. Each setting runs on the stream in
file order (the way the robot saw it) and on ``--shuffles`` seeded shuffles.

Settings, and where their parameters come from:

* ``paper``: the paper's defaults, ω 25, q 0.9, τ 2e-4 (tuned for 41,876 RGB-D crops);
* ``rule``: the authors' own KITTI ω of 15 (REFERENCE §1.5) and the paper's τ
  rescaled to the stream's length, τ = 2e-4 · 41,876 / n, so that ω_t and q_t
  ramp up over the same share of the stream as in the paper — derived by a rule,
  not a sweep (though its ω is also the one the earlier sweep picked);
* ``tuned``: ω 15, τ 2e-3, chosen on this very stream in an earlier sweep (shown
  for reference: tuned on the test stream, so optimistic);
* ``osc-lp``: the paper's baseline, Online Star Clustering with label propagation,
  ϑ 0.016 (also chosen on this stream; the paper gives no KITTI ϑ).

The issue's line is accuracy ≥ 0.90 with ≤ 10 % of the crops queried (15
physical objects pass the sensor: a perfect learner asks about 15). Accuracy is
transductive: every object gets the answered label of its final cluster's center.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.cli import main as oscl  # noqa: E402
from oscl_core.evaluation.datasets import load_dataset  # noqa: E402
from oscl_core.evaluation.experiment import ExperimentConfig, run_experiment  # noqa: E402

KITTI = ROOT.parent / "shared" / "data" / "kitti_raw_2011_09_26_drive_0001"
PAPER_STREAM = 41_876  # the paper's RGB-D stream, for which τ = 2e-4 was chosen


@dataclass(frozen=True)
class Setting:
    name: str
    origin: str
    method: str = "exemplar"
    omega: int = ExperimentConfig.omega  # the paper's defaults, as the learners have them
    tau: float = ExperimentConfig.tau_omega
    theta: float = ExperimentConfig.theta


def settings(n: int) -> list[Setting]:
    return [
        Setting("paper", "paper defaults"),
        Setting(
            "rule",
            "authors' KITTI ω, τ scaled to n",
            omega=15,
            tau=ExperimentConfig.tau_omega * PAPER_STREAM / n,
        ),
        Setting("tuned", "tuned on this stream", omega=15, tau=2e-3),
        Setting("osc-lp", "ϑ tuned on this stream", method="osc-lp", theta=0.016),
    ]


def _run(cmd: list[str]) -> None:
    t0 = time.perf_counter()
    rc = oscl([*cmd, "--quiet"])
    if rc != 0:
        raise SystemExit(f"oscl {' '.join(cmd)} failed ({rc})")
    print(f"  oscl {' '.join(cmd)}  ({time.perf_counter() - t0:.0f} s)", file=sys.stderr)


def features(cache: Path, dictionaries: str, resolution: float, workers: int) -> Path:
    """The feature file of one (dictionaries, resolution), computed once into ``cache``."""
    out = cache / f"kitti_{dictionaries}_{resolution:g}.npz"
    if out.exists():
        return out
    cmd = ["features", "--data", str(KITTI), "--out", str(out), "--resolution", str(resolution)]
    cmd += ["--workers", str(workers)]
    if dictionaries == "kitti":
        learned = cache / "kitti_dictionaries.npz"
        if not learned.exists():  # at the paper's 0.2°, as `oscl learn-dictionaries` defaults
            _run(["learn-dictionaries", "--data", str(KITTI), "--out", str(learned)])
        cmd += ["--dictionaries", str(learned)]
    _run(cmd)
    return out


def evaluate(data: Any, s: Setting, shuffle: bool, seed: int) -> dict[str, float]:
    config = ExperimentConfig(
        method=s.method,
        omega=s.omega,
        tau_omega=s.tau,
        tau_q=s.tau,
        theta=s.theta,
        shuffle=shuffle,
        seed=seed,
    )
    summary = run_experiment(data, config).summary
    return {k: float(summary[k]) for k in ("accuracy", "v_measure", "queries", "query_fraction")}


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--resolutions", type=float, nargs="+", default=[0.2, 0.1])
    p.add_argument(
        "--dictionaries", nargs="+", choices=("kitti", "generic"), default=["kitti", "generic"]
    )
    p.add_argument("--shuffles", type=int, default=5, help="seeded shuffles per setting")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--cache", type=Path, default=Path("/tmp/oscl-bench-kitti"))
    p.add_argument("--json", type=Path)
    args = p.parse_args()
    if not (KITTI / "derived_object_crops" / "index.csv").exists():
        raise SystemExit(f"{KITTI} is absent: this benchmark needs ../shared/data")
    args.cache.mkdir(parents=True, exist_ok=True)

    rows = []
    for dictionaries in args.dictionaries:
        for resolution in args.resolutions:
            data = load_dataset(features(args.cache, dictionaries, resolution, args.workers))
            for s in settings(len(data)):
                ordered = evaluate(data, s, shuffle=False, seed=0)
                shuffled = [evaluate(data, s, True, seed) for seed in range(1, args.shuffles + 1)]
                rows.append(
                    {
                        "dictionaries": dictionaries,
                        "resolution": resolution,
                        "setting": s.name,
                        "method": s.method,
                        "omega": s.omega,
                        "tau": s.tau,
                        "theta": s.theta,
                        "origin": s.origin,
                        "file_order": ordered,
                        "shuffled": shuffled,
                    }
                )

    print(
        "\ndictionaries  res   setting  param     | file order: acc    V     queries"
        "        | shuffled: acc (min–max)  queries % (min–max)  meets"
    )
    for r in rows:
        o, sh = r["file_order"], r["shuffled"]
        param = (
            f"ϑ {r['theta']:<6g}"
            if r["method"] != "exemplar"
            else f"ω{r['omega']} τ{r['tau']:<5.2g}"
        )
        line = (
            f"{r['dictionaries']:<12}  {r['resolution']:<4g}  {r['setting']:<7}  "
            f"{param:<9} | {o['accuracy']:.3f}  {o['v_measure']:.3f}  "
            f"{o['queries']:4.0f} ({100 * o['query_fraction']:4.1f} %) "
            f"{_meets(o):<4} |"
        )
        if sh:
            acc = np.array([x["accuracy"] for x in sh])
            frac = 100 * np.array([x["query_fraction"] for x in sh])
            met = sum(_meets(x) == "yes" for x in sh)
            line += (
                f" {acc.mean():.3f} ({acc.min():.3f}–{acc.max():.3f})  "
                f"{frac.mean():4.1f} ({frac.min():.1f}–{frac.max():.1f})  {met}/{len(sh)}"
            )
        print(line)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))


def _meets(result: dict[str, float]) -> str:
    ok = result["accuracy"] >= 0.90 and result["query_fraction"] <= 0.10
    return "yes" if ok else "no"


if __name__ == "__main__":
    main()

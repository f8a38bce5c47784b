"""Writing an experiment to disk: ``summary.json``, ``assignments.csv``, ``curves.csv``, plots.

The plots follow the paper's figures: ``fig5_quality.png`` (V-measure, accuracy
and clusters per vertex against insertions, Fig. 5), ``fig6_queries.png``
(cumulative label queries, Fig. 6 left) and ``fig7_insertion_time.png``
(per-insertion time, Fig. 7 — true per-insertion means, not the C++'s scaled
block sums, REFERENCE.md §6.5).
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from .experiment import ExperimentResult

__all__ = ["write_experiment"]


def _jsonable(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, np.generic):
        return _jsonable(value.item())
    return value


def write_experiment(result: ExperimentResult, out: str | Path, plots: bool = True) -> list[Path]:
    """Write every output file of a run into ``out`` (created) and return their paths."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = [out / "summary.json", out / "assignments.csv", out / "curves.csv"]
    written[0].write_text(json.dumps(_jsonable(result.summary), indent=2, sort_keys=True) + "\n")
    with written[1].open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(
            [
                "index",
                "role",
                "center",
                "label",
                "queried",
                "truth",
                "source_row",
                "label_at_insertion",
            ]
        )
        for i in range(len(result.predicted)):
            w.writerow(
                [
                    i,
                    "center" if result.roles[i] else "satellite",
                    int(result.centers[i]),
                    result.predicted[i] if result.predicted[i] is not None else "",
                    int(result.queried[i]),
                    result.truth[i],
                    int(result.order[i]),
                    result.at_insertion[i] if result.at_insertion[i] is not None else "",
                ]
            )
    with written[2].open("w", newline="") as fh:
        fields = list(result.curves[0]) if result.curves else ["n"]
        w2 = csv.DictWriter(fh, fieldnames=fields)
        w2.writeheader()
        for row in result.curves:
            w2.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
    if plots and result.curves:
        written += _plots(result, out)
    return written


def _plots(result: ExperimentResult, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = np.array([c["n"] for c in result.curves])
    title = f"{result.summary['method']} on {Path(str(result.summary['data'])).name}"
    paths = []

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    ax.plot(n, [c["v_measure"] for c in result.curves], color="#7b3fa0", label="V-measure")
    ax.plot(n, [c["accuracy"] for c in result.curves], color="#1f5fbf", label="accuracy")
    ax.plot(
        n,
        [c["clusters_per_vertex"] for c in result.curves],
        color="#2e9e44",
        label="clusters per vertex",
    )
    ax.set(xlabel="inserted objects", ylim=(0, 1.02), title=title)
    ax.grid(alpha=0.3)
    ax.legend(loc="best")
    paths.append(_save(fig, out / "fig5_quality.png"))

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    ax.plot(n, [c["queries"] for c in result.curves], color="#c0392b")
    ax.set(xlabel="inserted objects", ylabel="cumulative label queries", title=title)
    ax.grid(alpha=0.3)
    paths.append(_save(fig, out / "fig6_queries.png"))

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    ms = result.insert_seconds * 1e3
    ax.plot(np.arange(1, ms.size + 1), ms, ",", color="#999999", label="each insertion")
    ax.plot(n, [c["block_mean_ms"] for c in result.curves], color="#d35400", label="mean per block")
    ax.set(xlabel="inserted objects", ylabel="insertion time (ms)", title=title)
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend(loc="best")
    paths.append(_save(fig, out / "fig7_insertion_time.png"))
    return paths


def _save(fig: Any, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path

"""The experiment runner: stream a labelled dataset through a method, as the paper did.

A scripted supervisor (an oracle that answers with the ground truth) answers
every label query ``answer_delay`` insertions after it was raised (0: at once,
as in the paper). Every ``every`` insertions, and at the end, the runner records
the paper's curves: accuracy, homogeneity, completeness, V-measure, clusters
per vertex (Fig. 5), cumulative label queries (Fig. 6, left) and insertion time
(Fig. 7). Same data, same parameters and same seed give the same results.

Methods
-------
``active``    the default learner (:class:`~oscl_core.labelling.active.ActiveLearner`): asks by
              novelty under the label ``budget``, labels every object from its
              nearest human answers; its clusters are the paper's exemplar clustering;
``exemplar``  the paper's online exemplar clustering with center-label copy;
``osc``       Online Star Clustering with center-label copy (what the authors'
              archived "OSC+LP" numbers actually used, REFERENCE.md §2.4);
``osc-lp``    Online Star Clustering + label propagation (Eqs. 5–6) over G_ϑ.

``accuracy`` is the paper's definition for ``exemplar`` and ``osc`` (center-label
copy over the current partition, centers correct, REFERENCE.md §1.7), the
label-propagation prediction for ``osc-lp`` and the learner's own labels for
``active``. ``learner_accuracy`` is what the learner reports (human labels kept,
pending counted wrong); ``prequential_accuracy`` is the label a robot got back at the
moment it posted the object.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from .._validation import Options, Param, validate_params
from ..cluster._graph import StreamGraph
from ..cluster.exemplar import ExemplarClusterer
from ..cluster.star import OnlineStarClustering
from ..labelling.active import ActiveLearner
from ..labelling.learner import CenterCopy, GraphPropagation, Learner, Propagation
from .datasets import Dataset
from .metrics import (
    accuracy,
    cluster_quality,
    clusters_per_vertex,
    timing_summary,
    transductive_accuracy,
)

__all__ = ["ExperimentConfig", "ExperimentResult", "run_experiment"]

METHODS = ("active", "exemplar", "osc", "osc-lp")
AnyLearner = Learner | ActiveLearner

# The defaults are the learners' own (their __init__ signatures: the one place the
# paper's values are written); the command line and the service read them from here.
_ACTIVE = ActiveLearner.default_params()
_EXEMPLAR = ExemplarClusterer.default_params()
_OSC = OnlineStarClustering.default_params()
_LP = GraphPropagation.default_params()


@dataclass(frozen=True)
class ExperimentConfig:
    """Every knob of a run, with the paper's defaults (DESIGN.md names)."""

    method: str = "active"
    budget: float = _ACTIVE["budget"]  # active: share of the stream asked about
    k: int = _ACTIVE["k"]  # active: answered neighbours voting on a label
    uncertainty: float = _ACTIVE["uncertainty"]  # active: share of the budget between two labels
    kernel: str = _EXEMPLAR["kernel"]
    xi: float = _EXEMPLAR["xi"]
    sigma: float = _EXEMPLAR["sigma"]
    omega: int = _EXEMPLAR["omega"]
    q: float = _EXEMPLAR["q"]
    tau_omega: float = _EXEMPLAR["tau_omega"]
    tau_q: float = _EXEMPLAR["tau_q"]
    selection: str = _EXEMPLAR["selection"]
    theta: float = _OSC["theta"]
    alpha: float = _LP["alpha"]
    epsilon: float = _LP["epsilon"]
    lp_graph: str = _LP["graph"]
    dtype: str = _EXEMPLAR["dtype"]
    shuffle: bool = False
    seed: int = 0
    every: int = 0  # 0: 50 for streams up to 5,000, else 200 (the paper's RGB-D logging)
    answer_delay: int = 0
    limit: int = 0  # 0: the whole stream

    _table: ClassVar[dict[str, Param | Options]] = {
        "method": Options(METHODS),
        **{name: ActiveLearner._parameter_table[name] for name in ("budget", "k", "uncertainty")},
        "every": Param(int, 0),
        "answer_delay": Param(int, 0),
        "limit": Param(int, 0),
        "seed": Param(int, 0),
    }

    def __post_init__(self) -> None:
        validate_params(self._table, {k: getattr(self, k) for k in self._table})

    def checkpoint_every(self, n: int) -> int:
        return self.every if self.every > 0 else (50 if n <= 5000 else 200)

    def build(self, n: int) -> AnyLearner:
        """The learner this configuration describes, sized for ``n`` vectors."""
        common: dict[str, Any] = {
            "kernel": self.kernel,
            "xi": self.xi,
            "sigma": self.sigma,
            "dtype": self.dtype,
            "capacity": n,
        }
        clusterer: StreamGraph
        propagation: Propagation = CenterCopy()
        if self.method in ("exemplar", "active"):
            clusterer = ExemplarClusterer(
                self.omega, self.q, self.tau_omega, self.tau_q, selection=self.selection, **common
            )
            if self.method == "active":
                return ActiveLearner(
                    clusterer, budget=self.budget, k=self.k, uncertainty=self.uncertainty
                )
        else:
            clusterer = OnlineStarClustering(self.theta, **common)
        if self.method == "osc-lp":
            propagation = GraphPropagation(
                self.alpha,
                self.epsilon,
                graph=self.lp_graph,
                refresh_every=self.checkpoint_every(n),
            )
        return Learner(clusterer, propagation)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class ExperimentResult:
    """Everything the runner measured; :mod:`oscl_core.evaluation.report` writes it to disk."""

    config: ExperimentConfig
    summary: dict[str, Any]
    curves: list[dict[str, float]]
    order: NDArray[np.int64]  # stream index → row of the dataset
    roles: NDArray[np.int8]
    centers: NDArray[np.int64]
    predicted: list[str | None]
    truth: NDArray[np.str_]
    queried: NDArray[np.bool_]
    insert_seconds: NDArray[np.float64]
    at_insertion: list[str | None] = field(default_factory=list)


def _accuracy_now(learner: AnyLearner, method: str, truth: NDArray[np.str_]) -> float:
    if method in ("osc-lp", "active"):
        return accuracy(np.array([lab.value for lab in learner.labels()], dtype=object), truth)
    return transductive_accuracy(learner.clusterer.partition(), truth)


def run_experiment(
    data: Dataset,
    config: ExperimentConfig,
    progress: Callable[[int], None] | None = None,
) -> ExperimentResult:
    """Stream ``data`` through ``config.method`` and measure it."""
    n_all = len(data)
    order = np.arange(n_all, dtype=np.int64)
    if config.shuffle:
        order = np.random.default_rng(config.seed).permutation(n_all).astype(np.int64)
    if config.limit:
        order = order[: config.limit]
    stream = data.take(order)
    n = len(stream)
    every = config.checkpoint_every(n)
    learner = config.build(n)
    truth = stream.y

    seconds = np.zeros(n)
    at_insertion: list[str | None] = []
    waiting: deque[tuple[int, int]] = deque()  # (due step, vertex)
    curves: list[dict[str, float]] = []
    block_start = 0
    for step in range(n):
        t0 = time.perf_counter()
        ins = learner.insert(stream.X[step])
        seconds[step] = time.perf_counter() - t0
        at_insertion.append(ins.label.value)
        for v in ins.queries:
            waiting.append((step + config.answer_delay, v))
        while waiting and waiting[0][0] <= step:
            _, v = waiting.popleft()
            learner.answer(v, str(truth[v]))
        if progress is not None:
            progress(step + 1)
        if (step + 1) % every == 0 or step + 1 == n:
            curves.append(
                _checkpoint(
                    learner,
                    config.method,
                    truth,
                    step + 1,
                    seconds[block_start : step + 1],
                    at_insertion,
                )
            )
            block_start = step + 1
    while waiting:  # the supervisor catches up at the end of the stream
        _, v = waiting.popleft()
        learner.answer(v, str(truth[v]))

    learner.refresh()
    part = learner.clusterer.partition()
    labels = learner.labels()
    final = _checkpoint(learner, config.method, truth, n, seconds[block_start:], at_insertion)
    times = timing_summary(seconds)
    n_classes = len(np.unique(truth))
    summary: dict[str, Any] = {
        "method": config.method,
        "n": n,
        "d": int(stream.X.shape[1]),
        "n_classes": n_classes,
        "queries": learner.n_queries,
        "query_fraction": learner.n_queries / n,
        "clusters": len(learner.clusterer.centers()),
        "accuracy": final["accuracy"],
        "learner_accuracy": final["learner_accuracy"],
        "prequential_accuracy": final["prequential_accuracy"],
        "homogeneity": final["homogeneity"],
        "completeness": final["completeness"],
        "v_measure": final["v_measure"],
        "clusters_per_vertex": final["clusters_per_vertex"],
        "insert_ms_mean": times["mean_ms"],
        "insert_ms_p50": times["p50_ms"],
        "insert_ms_p99": times["p99_ms"],
        "insert_ms_max": times["max_ms"],
        "total_s": times["total_s"],
        "data": stream.source,
        "params": config.as_dict(),
    }
    return ExperimentResult(
        config=config,
        summary=summary,
        curves=curves,
        order=order,
        roles=(part == np.arange(n)).astype(np.int8),
        centers=part,
        predicted=[lab.value for lab in labels],
        truth=truth,
        queried=learner.queried(),
        insert_seconds=seconds,
        at_insertion=at_insertion,
    )


def _checkpoint(
    learner: AnyLearner,
    method: str,
    truth: NDArray[np.str_],
    n: int,
    block: NDArray[np.float64],
    at_insertion: list[str | None],
) -> dict[str, float]:
    y = truth[:n]
    learner.refresh()
    part = learner.clusterer.partition()
    quality = cluster_quality(part, y)
    learned = np.array([lab.value for lab in learner.labels()], dtype=object)
    return {
        "n": n,
        "accuracy": _accuracy_now(learner, method, y),
        "learner_accuracy": accuracy(learned, y),
        "prequential_accuracy": accuracy(np.array(at_insertion[:n], dtype=object), y),
        **quality,
        "clusters": float(len(learner.clusterer.centers())),
        "clusters_per_vertex": clusters_per_vertex(part),
        "queries": float(learner.n_queries),
        "block_mean_ms": float(block.mean() * 1e3) if block.size else 0.0,
        "block_max_ms": float(block.max() * 1e3) if block.size else 0.0,
    }

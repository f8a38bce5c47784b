"""``oscl experiment`` and ``oscl similarity``: a stream through a method, the kernels."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from .common import (
    add_dictionaries_argument,
    add_resolution_argument,
    open_dataset_folder,
    progress_bar,
    resolve_dictionaries,
)

__all__ = ["add_commands"]


def _add_method_params(p: argparse.ArgumentParser) -> None:
    from oscl_core.evaluation.experiment import ExperimentConfig as paper  # the learners' defaults

    g = p.add_argument_group("method parameters (paper's names and defaults)")
    g.add_argument("--kernel", choices=("icb", "cosine", "gaussian"), default="icb")
    g.add_argument("--xi", type=float, default=paper.xi, help="ICB constant ξ of Eq. 4 (C++: 0)")
    g.add_argument("--sigma", type=float, default=paper.sigma, help="Gaussian σ of Eq. 3")
    g.add_argument(
        "--omega", type=int, default=paper.omega, help="ω_min, minimal average cluster size"
    )
    g.add_argument("--q", type=float, default=paper.q, help="nearest-center ratio q (Eq. 10)")
    g.add_argument(
        "--tau",
        type=float,
        default=None,
        help="damping τ for both schedules (sets --tau-omega and --tau-q)",
    )
    g.add_argument("--tau-omega", type=float, default=paper.tau_omega, help="τ of Eq. 9")
    g.add_argument("--tau-q", type=float, default=paper.tau_q, help="τ of Eq. 10")
    g.add_argument(
        "--selection",
        choices=("ratio", "fraction"),
        default="ratio",
        help="reading of q: the code's similarity ratio or the paper's fraction",
    )
    g.add_argument("--theta", type=float, default=paper.theta, help="OSC similarity threshold ϑ")
    g.add_argument("--alpha", type=float, default=paper.alpha, help="label propagation α")
    g.add_argument("--epsilon", type=float, default=paper.epsilon, help="label propagation ε")
    g.add_argument(
        "--lp-graph",
        choices=("threshold", "star"),
        default="threshold",
        help="osc-lp affinity: all edges of G_ϑ or only center–satellite edges",
    )


def _features_path(args: argparse.Namespace, out: Path) -> str:
    """``--data`` itself, or, for a dataset folder, its features computed into ``out``."""
    if not Path(args.data).is_dir():
        return str(args.data)
    from oscl_core.features.extraction import compute_features

    folder = open_dataset_folder(args.data)
    out.mkdir(parents=True, exist_ok=True)
    target = out / "features.npz"
    dictionaries = resolve_dictionaries(args)
    bar, update = progress_bar(len(folder), not args.quiet, f"features ({folder.kind})")
    with bar:
        compute_features(
            folder, dictionaries, target, resolution_deg=args.resolution, progress=update
        )
    return str(target)


def _cmd_experiment(args: argparse.Namespace) -> int:
    from oscl_core.evaluation.datasets import load_dataset
    from oscl_core.evaluation.experiment import ExperimentConfig, run_experiment
    from oscl_core.evaluation.report import write_experiment

    tau_omega = args.tau if args.tau is not None else args.tau_omega
    tau_q = args.tau if args.tau is not None else args.tau_q
    config = ExperimentConfig(
        method=args.method,
        budget=args.budget,
        k=args.k,
        uncertainty=args.uncertainty,
        kernel=args.kernel,
        xi=args.xi,
        sigma=args.sigma,
        omega=args.omega,
        q=args.q,
        tau_omega=tau_omega,
        tau_q=tau_q,
        selection=args.selection,
        theta=args.theta,
        alpha=args.alpha,
        epsilon=args.epsilon,
        lp_graph=args.lp_graph,
        dtype=args.dtype,
        shuffle=args.shuffle,
        seed=args.seed,
        every=args.every,
        answer_delay=args.answer_delay,
        limit=args.limit,
    )
    data = load_dataset(_features_path(args, Path(args.out)), dtype=args.dtype)
    total = min(len(data), args.limit) if args.limit else len(data)
    bar, update = progress_bar(total, not args.quiet, args.method)
    with bar:
        result = run_experiment(data, config, progress=update)
    write_experiment(result, args.out, plots=not args.no_plots)
    s = result.summary
    print(
        f"{s['method']}: n={s['n']} classes={s['n_classes']} clusters={s['clusters']} "
        f"queries={s['queries']} ({s['query_fraction']:.1%}) accuracy={s['accuracy']:.4f} "
        f"V={s['v_measure']:.4f} (h={s['homogeneity']:.4f} c={s['completeness']:.4f}) "
        f"insert mean={s['insert_ms_mean']:.3f} ms p99={s['insert_ms_p99']:.3f} ms "
        f"→ {args.out}"
    )
    return 0


def _cmd_similarity(args: argparse.Namespace) -> int:
    from oscl_core.cluster.kernels import Cosine, Gaussian, InverseCityBlock, Kernel
    from oscl_core.evaluation.datasets import load_dataset
    from oscl_core.evaluation.similarity_analysis import similarity_analysis, write_similarity

    data = load_dataset(_features_path(args, Path(args.out)), dtype="float64")
    kernels: dict[str, Kernel] = {
        "icb": InverseCityBlock(xi=args.xi),
        "gaussian": Gaussian(sigma=args.sigma),
        "cosine": Cosine(),
    }
    reports = similarity_analysis(data, kernels, sample=args.sample, seed=args.seed)
    meta = {
        "data": str(args.data),
        "sample": min(args.sample, len(data)),
        "seed": args.seed,
        "xi": args.xi,
        "sigma": args.sigma,
    }
    write_similarity(reports, args.out, meta)
    print(f"{'kernel':<10} {'within-class best':>18} {'mean within':>12}")
    for r in reports:
        print(f"{r.kernel:<10} {r.fraction_self_best:>18.2%} {float(r.within.mean()):>12.6g}")
    print(f"→ {args.out}")
    return 0


def add_commands(sub: Any) -> None:
    """Add ``experiment`` and ``similarity`` to the ``oscl`` subcommands."""
    from oscl_core.evaluation.experiment import ExperimentConfig  # the learners' defaults

    p = sub.add_parser(
        "experiment",
        help="stream a labelled dataset through a method",
        description="Stream a dataset through a method and write summary.json, "
        "assignments.csv, curves.csv and the paper's plots into --out.",
    )
    p.add_argument(
        "--data",
        required=True,
        help=".npz with X (n × d) and y (n labels), or a dataset folder (its "
        "features are computed first, into OUT/features.npz)",
    )
    add_dictionaries_argument(p)
    add_resolution_argument(p)
    p.add_argument(
        "--method",
        choices=("active", "exemplar", "osc", "osc-lp"),  # oscl_core.evaluation.experiment.METHODS
        default="active",
        help="active (the default learner), or the paper's exemplar, osc, osc-lp",
    )
    p.add_argument(
        "--budget",
        type=float,
        default=ExperimentConfig.budget,
        help="active: the share of the stream to ask about (0 < b <= 1)",
    )
    p.add_argument(
        "--k",
        type=int,
        default=ExperimentConfig.k,
        help="active: answers whose vote is the confidence",
    )
    p.add_argument(
        "--uncertainty",
        type=float,
        default=0.0,
        help="active: share of the budget for objects between two labels (default 0)",
    )
    p.add_argument("--out", required=True, help="output folder (created)")
    p.add_argument("--seed", type=int, default=0, help="seed of --shuffle")
    p.add_argument("--shuffle", action="store_true", help="shuffle the stream (seeded)")
    p.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    p.add_argument(
        "--every",
        type=int,
        default=0,
        help="checkpoint interval for curves.csv (0: 50 up to 5,000 objects, else 200)",
    )
    p.add_argument(
        "--answer-delay",
        type=int,
        default=0,
        help="the scripted supervisor answers a query this many insertions later",
    )
    p.add_argument("--limit", type=int, default=0, help="use only the first N objects")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_method_params(p)
    p.set_defaults(func=_cmd_experiment)

    p = sub.add_parser(
        "similarity",
        help="the paper's kernel analysis (Fig. 4)",
        description="Average within- vs between-class similarity per class for "
        "the ICB, Gaussian and cosine kernels on a seeded sample.",
    )
    p.add_argument(
        "--data",
        required=True,
        help=".npz with X (n × d) and y (n labels), or a dataset folder (its "
        "features are computed first, into OUT/features.npz)",
    )
    add_dictionaries_argument(p)
    add_resolution_argument(p)
    p.add_argument("--out", required=True, help="output folder (created)")
    p.add_argument("--sample", type=int, default=2000, help="number of sampled objects")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--xi", type=float, default=1e-6)
    p.add_argument("--sigma", type=float, default=1.0)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_similarity)

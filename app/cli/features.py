"""``oscl features`` and ``oscl learn-dictionaries``: HMP features of a dataset folder, K-SVD."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from .common import (
    add_dictionaries_argument,
    add_resolution_argument,
    open_dataset_folder,
    progress_bar,
    resolve_dictionaries,
)

__all__ = ["add_commands"]


def _cmd_features(args: argparse.Namespace) -> int:
    from oscl_core.features.extraction import compute_features

    folder = open_dataset_folder(args.data)
    dictionaries = resolve_dictionaries(args)
    bar, update = progress_bar(len(folder), not args.quiet, f"features ({folder.kind})")
    with bar:
        compute_features(
            folder,
            dictionaries,
            args.out,
            workers=args.workers,
            resolution_deg=args.resolution,
            progress=update,
        )
    print(f"{len(folder)} {folder.kind} objects → {args.out}")
    return 0


def _cmd_learn_dictionaries(args: argparse.Namespace) -> int:
    from oscl_core.features.dictionaries import (
        DEFAULT_SIZES,
        default_dictionaries,
        learn_hmp_dictionaries,
    )
    from oscl_core.features.pipeline import prepare_lidar, prepare_rgbd

    say = None if args.quiet else lambda m: print(m, file=sys.stderr)
    if args.default_set:
        # How app/data/hmp-default.npz was made (with --compact): the seeded synthetic
        # scenes and the K-SVD settings of default_dictionaries, nothing else.
        if args.data or args.atoms:
            print("oscl: error: --default-set takes neither --data nor --atoms", file=sys.stderr)
            return 2
        d = default_dictionaries(seed=args.seed, progress=say)
        d.save(args.out, compact=args.compact)
        print(f"the default set (synthetic scenes, seed {args.seed}) → {args.out}")
        return 0
    if not args.data:
        print("oscl: error: give --data FOLDER (or --default-set)", file=sys.stderr)
        return 2
    folder = open_dataset_folder(args.data)
    limit = args.max_objects or len(folder)

    def passes() -> Any:
        for k, obj in enumerate(folder.images()):
            if k >= limit:
                return
            if folder.kind == "rgbd":
                yield prepare_rgbd(obj.rgb, obj.depth, obj.loc)
            else:
                yield prepare_lidar(obj.points, resolution_deg=args.resolution)

    channels = ("gray", "rgb", "depth", "normal") if folder.kind == "rgbd" else ("depth", "normal")
    sizes = dict(DEFAULT_SIZES)
    if args.atoms:  # the 3-channel dictionaries get twice the atoms, as in the paper
        k1, k2 = args.atoms
        sizes = {c: (k1, k2) if c in ("gray", "depth") else (2 * k1, 2 * k2) for c in sizes}
    sizes = {c: sizes[c] for c in channels}
    d = learn_hmp_dictionaries(
        passes,
        sizes,
        patches_per_image=args.patches_per_image,
        layer2_per_image=args.layer2_per_image,
        n_iter=args.iterations,
        seed=args.seed,
        progress=say,
    )
    d.save(args.out, compact=args.compact)
    print(
        f"dictionaries for {', '.join(d.channels)} from {min(limit, len(folder))} "
        f"{folder.kind} objects → {args.out}"
    )
    return 0


def add_commands(sub: Any) -> None:
    """Add ``features`` and ``learn-dictionaries`` to the ``oscl`` subcommands."""
    p = sub.add_parser(
        "features",
        help="HMP features of a dataset folder",
        description="Compute HMP features for a Washington RGB-D Object tree "
        "or a KITTI crop folder (index.csv) and write X, y, source to an .npz.",
    )
    p.add_argument("--data", required=True, help="dataset folder")
    p.add_argument("--out", required=True, help="output .npz")
    add_dictionaries_argument(p)
    p.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    add_resolution_argument(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_features)

    p = sub.add_parser(
        "learn-dictionaries",
        help="learn HMP dictionaries (K-SVD)",
        description="Learn layer-1 and layer-2 HMP dictionaries with K-SVD from "
        "a dataset folder (RGB-D: gray, RGB, depth, normals; KITTI: depth, normals), "
        "or the generic default set from seeded synthetic scenes (--default-set).",
    )
    p.add_argument("--data", help="dataset folder")
    p.add_argument(
        "--default-set",
        action="store_true",
        help="learn the default set the package ships (synthetic scenes; the 4 K-SVD "
        "iterations and sample sizes of oscl_core.features.dictionaries.default_dictionaries, "
        "--seed is its seed); with --compact this is app/data/hmp-default.npz",
    )
    p.add_argument("--out", required=True, help="output .npz")
    p.add_argument(
        "--compact",
        action="store_true",
        help="store the layer-2 atoms in 8 bits with a scale per atom (3.5 MiB instead of "
        "21.5 for the paper's sizes; features change by a cosine of about 0.99)",
    )
    p.add_argument("--iterations", type=int, default=10, help="K-SVD iterations per layer")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--patches-per-image", type=int, default=200, help="layer-1 patches sampled per object"
    )
    p.add_argument(
        "--layer2-per-image", type=int, default=50, help="layer-2 patches sampled per object"
    )
    p.add_argument("--max-objects", type=int, default=0, help="use at most N objects (0: all)")
    add_resolution_argument(p)
    p.add_argument(
        "--atoms",
        type=int,
        nargs=2,
        metavar=("K1", "K2"),
        help="layer-1 and layer-2 atoms of the 1-channel dictionaries (the 3-channel "
        "ones get twice as many); default 75 500 (the paper's)",
    )
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_cmd_learn_dictionaries)

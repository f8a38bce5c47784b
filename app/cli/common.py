"""What several ``oscl`` commands share: a progress bar, a folder, dictionaries, settings."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from pathlib import Path
from typing import Any

__all__ = [
    "add_data_dir_argument",
    "add_dictionaries_argument",
    "add_resolution_argument",
    "open_dataset_folder",
    "progress_bar",
    "resolve_dictionaries",
    "service_settings",
]


def progress_bar(
    total: int, enabled: bool, desc: str
) -> tuple[AbstractContextManager[Any], Callable[[int], None] | None]:
    """A tqdm bar on a terminal (stderr), nothing otherwise."""
    if not enabled or not sys.stderr.isatty():
        return nullcontext(), None
    from tqdm import tqdm

    bar = tqdm(total=total, desc=desc, unit="obj", dynamic_ncols=True, file=sys.stderr)
    state = {"done": 0}

    def update(done: int) -> None:
        bar.update(done - state["done"])
        state["done"] = done

    return bar, update


def open_dataset_folder(path: str) -> Any:
    """The dataset folder, each file it leaves out said on stderr (an RGB crop without depth)."""
    from oscl_core.features.extraction import open_folder

    folder = open_folder(path)
    for file, why in folder.skipped:
        print(f"oscl: skipped {file}: {why}", file=sys.stderr)
    return folder


def resolve_dictionaries(args: argparse.Namespace) -> Any:
    """``--dictionaries``, or the default set cached in the settings' ``cache_dir``."""
    from app.services.dictionaries import load_dictionaries
    from app.settings import Settings

    def say(message: str) -> None:
        print(message, file=sys.stderr)

    return load_dictionaries(
        args.dictionaries, Settings().cache_dir, progress=None if args.quiet else say
    )


def add_dictionaries_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--dictionaries",
        help="HMP dictionaries (.npz from learn-dictionaries) for a dataset folder; "
        "default: the generic set shipped with oscl",
    )


def add_resolution_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--resolution",
        type=float,
        default=0.2,
        help="LiDAR range-image resolution in degrees (default: the paper's 0.2)",
    )


def add_data_dir_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--data-dir",
        help="folder of the SQLite store (default ./oscl-data, or $OSCL_DATA_DIR; "
        "$OSCL_DATABASE_URL selects another database)",
    )


def service_settings(args: argparse.Namespace, **extra: Any) -> Any:
    """Settings from the environment (``OSCL_*``), with the command line's --data-dir on top."""
    from app.settings import Settings

    overrides = dict(extra)
    if getattr(args, "data_dir", None):
        overrides["data_dir"] = Path(args.data_dir)
    return Settings(**overrides)

"""``oscl push``'s command line: its arguments and the run that prints a summary or one error."""

from __future__ import annotations

import argparse
import os
import sys

from oscl_core.exceptions import OsclError

from .client import MAX_BATCH, format_summary, push_dataset
from .transport import PushError

__all__ = ["API_KEY_ENV", "add_push_arguments", "run_push"]

API_KEY_ENV = "OSCL_API_KEY"


def add_push_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``oscl push``'s arguments to ``parser`` (its ``run_push`` reads them)."""
    parser.add_argument("path", metavar="PATH", help=".npz (X, y), RGB-D tree or KITTI crops")
    parser.add_argument(
        "--url", required=True, help="the server's base address, e.g. http://127.0.0.1:8000"
    )
    parser.add_argument(
        "--api-key",
        default=None,
        help=f"robot API key (oscl keys add); default: ${API_KEY_ENV}",
    )
    parser.add_argument("--stream", default="default", help="stream name (default: default)")
    parser.add_argument(
        "--batch",
        type=int,
        default=32,
        help=f"objects per request, 1–{MAX_BATCH} (default 32; 1 posts one object at a time)",
    )
    parser.add_argument("--limit", type=int, default=None, help="push only the first N objects")
    parser.add_argument(
        "--timeout", type=float, default=60.0, help="seconds to wait for each answer (default 60)"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run_push(args: argparse.Namespace) -> int:
    """Run ``oscl push`` from parsed arguments; print the summary or a one-line error.

    Returns
    -------
    int
        0 when every object was acknowledged, 1 when the server could not be
        reached or refused something, 2 for a bad argument or dataset, 130 on
        Ctrl-C.
    """
    api_key = args.api_key or os.environ.get(API_KEY_ENV, "")
    if not api_key:
        print(
            f"oscl push: error: no API key (pass --api-key or set ${API_KEY_ENV}; "
            "create one with `oscl keys add NAME`)",
            file=sys.stderr,
        )
        return 2
    try:
        summary = push_dataset(
            args.url,
            api_key,
            args.path,
            stream=args.stream,
            batch=args.batch,
            limit=args.limit,
            timeout=args.timeout,
            progress=not args.quiet,
            notice=lambda line: print(f"oscl push: {line}", file=sys.stderr),
        )
    except PushError as exc:
        print(f"oscl push: error: {exc}", file=sys.stderr)
        return 1
    except OsclError as exc:
        print(f"oscl push: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("oscl push: interrupted", file=sys.stderr)
        return 130
    print(format_summary(summary))
    return 0

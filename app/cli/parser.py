"""The ``oscl`` parser, built from one module per command group, and its entry point."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from oscl_core.exceptions import OsclError

from . import accounts, clients, features, research, serve, worker

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="oscl",
        description="Semi-supervised online labelling of 3D object streams (online exemplar "
        "clustering, Tao/Triebel/Cremers IROS 2015).",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    # The order of `oscl --help`: research first, then the service and its clients.
    for group in (research, features, serve, worker, clients, accounts):
        group.add_commands(sub)
    return parser


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("oscl")
    except PackageNotFoundError:  # a source tree that was never installed
        return "unknown (not installed)"


def _own_parsers(parser: argparse.ArgumentParser) -> None:
    """Each command's parser records itself, so that its own usage reports what it refuses."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                sub.set_defaults(_parser=sub)
                _own_parsers(sub)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    parser.add_argument("--version", action="version", version=f"oscl {_version()}")
    _own_parsers(parser)
    # argparse reports an unknown option of a command with the top-level usage
    # ("oscl serve --prot" → "usage: oscl [-h] COMMAND ..."); the command's is the useful one.
    args, unknown = parser.parse_known_args(argv)
    if unknown:
        getattr(args, "_parser", parser).error(f"unrecognized arguments: {' '.join(unknown)}")
    try:
        return int(args.func(args))
    except OsclError as exc:
        print(f"oscl: error: {exc}", file=sys.stderr)
        return 2

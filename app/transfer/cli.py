"""``oscl export`` and ``oscl import``'s command line: the arguments, the credentials
(a flag, the environment or a password on stdin) and the run that prints one line."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ..push import API_KEY_ENV
from .client import LISTED_ROWS, TransferError, export_labels, import_labels, sign_in

__all__ = ["TOKEN_ENV", "add_transfer_commands", "run_export", "run_import"]

TOKEN_ENV = "OSCL_TOKEN"


def _add_common(p: argparse.ArgumentParser, robot: bool) -> None:
    p.add_argument("--url", required=True, help="the server, e.g. http://127.0.0.1:8000")
    p.add_argument("--stream", required=True, help="the stream's name")
    p.add_argument("--token", default=None, help=f"a supervisor's bearer token (${TOKEN_ENV})")
    p.add_argument("--user", default=None, help="sign in as this account instead of --token")
    p.add_argument(
        "--password-stdin", action="store_true", help="with --user: read the password from stdin"
    )
    if robot:
        p.add_argument("--api-key", default=None, help=f"or a robot key (${API_KEY_ENV})")
    p.add_argument("--timeout", type=float, default=300.0, help="seconds (default 300)")


def add_transfer_commands(sub: Any) -> None:
    """Add ``export`` and ``import`` to the ``oscl`` subcommands."""
    p = sub.add_parser(
        "export",
        help="a stream's labels from a running server (CSV, JSON Lines, KITTI)",
        description="Write every object of a stream with its label, source, confidence, "
        "who labelled it and when, its cluster and source_ref. kitti: the labelled LiDAR "
        "objects as KITTI tracking label lines; with --out naming a folder, one label_2 "
        "file per frame (<frame>.txt) instead.",
    )
    _add_common(p, robot=True)
    p.add_argument("--format", choices=("csv", "jsonl", "kitti"), default="csv")
    p.add_argument("--out", default=None, help="file (or, for kitti, folder); default stdout")
    p.set_defaults(func=run_export)
    p = sub.add_parser(
        "import",
        help="known labels or pre-annotations into a running server",
        description="Apply a CSV (with a header) or JSON Lines file of {object_id | "
        "source_ref, label, kind: human | suggestion}. An export imports as it is (its "
        "human rows). A file with a bad row changes nothing unless --partial.",
    )
    p.add_argument("file", metavar="FILE", help="CSV or JSON Lines (.jsonl, .ndjson)")
    _add_common(p, robot=False)
    p.add_argument(
        "--kind",
        choices=("human", "suggestion"),
        default="human",
        help="for rows without a kind (default human)",
    )
    p.add_argument("--partial", action="store_true", help="apply the good rows despite bad ones")
    p.set_defaults(func=run_import)


def _headers(args: argparse.Namespace, url: str, robot: bool) -> dict[str, str]:
    """The credentials the arguments name: ``--user`` signs in (password on stdin), else
    a token, else (export only) a robot key; ``ValueError`` when there are none."""
    if args.user:
        if not args.password_stdin:
            raise ValueError("--user needs --password-stdin (the password is read from stdin)")
        password = sys.stdin.readline().rstrip("\n")
        return sign_in(url, args.user, password, timeout=args.timeout)
    token = args.token or os.environ.get(TOKEN_ENV, "")
    if token:
        return {"Authorization": f"Bearer {token}"}
    key = (getattr(args, "api_key", None) or os.environ.get(API_KEY_ENV, "")) if robot else ""
    if key:
        return {"X-API-Key": key}
    who = f"--token (${TOKEN_ENV}), --user or --api-key (${API_KEY_ENV})"
    raise ValueError(f"no credentials: pass {who if robot else who.split(' or --api')[0]}")


def _export(args: argparse.Namespace) -> str:
    url = args.url.rstrip("/")
    headers = _headers(args, url, robot=True)
    out = Path(args.out) if args.out else None
    to_folder = args.format == "kitti" and out is not None and (out.is_dir() or args.out[-1] == "/")
    done = export_labels(
        url,
        args.stream,
        headers,
        format=args.format,
        out=out,
        to_folder=to_folder,
        timeout=args.timeout,
    )
    if done.files is not None:
        skipped = f"; {done.without_frame} without a frame left out" if done.without_frame else ""
        return f"{done.files} label_2 files in {out}{skipped}"
    return f"{done.bytes} bytes to {out}" if out is not None else ""


def _import(args: argparse.Namespace) -> str:
    path = Path(args.file)
    body = path.read_bytes()
    url = args.url.rstrip("/")
    s = import_labels(
        url,
        args.stream,
        _headers(args, url, robot=False),
        body,
        jsonl=path.suffix.lower() in (".jsonl", ".ndjson", ".json"),
        kind=args.kind,
        partial=args.partial,
        timeout=args.timeout,
    )
    line = (
        f"{s['human']} labels applied ({s['changed']} objects changed), "
        f"{s['suggestions']} suggestions, {s['unchanged']} unchanged, {s['skipped']} skipped"
    )
    if s["refused"]:
        line += f", {s['refused']} refused:" + "".join(
            f"\n  row {e['row']}: {e['problem']}" for e in s["errors"][:LISTED_ROWS]
        )
    return line


def _run(name: str, fn: Callable[[argparse.Namespace], str], args: argparse.Namespace) -> int:
    try:
        said = fn(args)
    except ValueError as exc:
        print(f"oscl {name}: error: {exc}", file=sys.stderr)
        return 2
    except TransferError as exc:
        print(f"oscl {name}: error: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:
        print(f"oscl {name}: error: {exc}", file=sys.stderr)
        return 2
    if said:
        print(said, file=sys.stderr if name == "export" else sys.stdout)
    return 0


def run_export(args: argparse.Namespace) -> int:
    """``oscl export``: 0 written, 1 refused or unreachable, 2 a bad argument."""
    return _run("export", _export, args)


def run_import(args: argparse.Namespace) -> int:
    """``oscl import``: 0 applied, 1 refused or unreachable, 2 a bad argument or file."""
    return _run("import", _import, args)

"""``oscl export`` and ``oscl import``: a stream's labels out of and into a running server.

Both talk HTTP to the server (``GET /api/v1/streams/{s}/export``, ``POST
/api/v1/streams/{s}/labels:import``), as ``oscl push`` does, rather than reading the
store: the store has one owner, the running server (``app.db.ownership``), and an
imported label must go through its writer to propagate, to be pushed live to every
open page and to be answered in a supervisor's name. An export streams to the file
as it arrives (constant memory on both sides).

Credentials: a supervisor's bearer token (``--token`` or ``$OSCL_TOKEN``), or
``--user NAME`` with the password on stdin (``--password-stdin``), which signs in for
one; ``oscl export`` also takes a robot key (``--api-key`` or ``$OSCL_API_KEY``).
"""

from __future__ import annotations

import argparse
import os
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import httpx

from .push import API_KEY_ENV

__all__ = ["TOKEN_ENV", "add_transfer_commands", "run_export", "run_import"]

TOKEN_ENV = "OSCL_TOKEN"


class _Refused(Exception):
    """The server said no, or could not be reached (exit status 1)."""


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
    if args.user:
        if not args.password_stdin:
            raise ValueError("--user needs --password-stdin (the password is read from stdin)")
        password = sys.stdin.readline().rstrip("\n")
        try:
            r = httpx.post(
                f"{url}/api/v1/auth/token",
                data={"username": args.user, "password": password},
                timeout=args.timeout,
            )
        except httpx.TransportError as exc:
            raise _Refused(f"cannot reach {url}: {exc}") from exc
        if r.status_code != 200:
            raise _Refused(f"sign-in refused ({r.status_code}): {_detail(r)}")
        return {"Authorization": f"Bearer {r.json()['access_token']}"}
    token = args.token or os.environ.get(TOKEN_ENV, "")
    if token:
        return {"Authorization": f"Bearer {token}"}
    key = (getattr(args, "api_key", None) or os.environ.get(API_KEY_ENV, "")) if robot else ""
    if key:
        return {"X-API-Key": key}
    who = f"--token (${TOKEN_ENV}), --user or --api-key (${API_KEY_ENV})"
    raise ValueError(f"no credentials: pass {who if robot else who.split(' or --api')[0]}")


def _detail(r: httpx.Response) -> str:
    try:
        body = r.json()
    except ValueError:
        return r.text[:300]
    detail = body.get("detail", body) if isinstance(body, dict) else body
    return detail if isinstance(detail, str) else str(detail)[:300]


def _write_frames(lines: Any, folder: Path) -> tuple[int, int]:
    """KITTI tracking lines → one label_2 file per frame; (files, lines without a frame)."""
    folder.mkdir(parents=True, exist_ok=True)
    frames: dict[int, list[str]] = defaultdict(list)
    unknown = 0
    for line in lines:
        if not line.strip():
            continue
        frame, _, rest = line.partition(" ")
        _, _, label_2 = rest.partition(" ")  # drop the track id
        if int(frame) < 0:
            unknown += 1
            continue
        frames[int(frame)].append(label_2)
    for frame, rows in sorted(frames.items()):
        (folder / f"{frame:06d}.txt").write_text("".join(r + "\n" for r in rows))
    return len(frames), unknown


def _export(args: argparse.Namespace) -> str:
    url = args.url.rstrip("/")
    headers = _headers(args, url, robot=True)
    route = f"{url}/api/v1/streams/{args.stream}/export"
    out = Path(args.out) if args.out else None
    to_folder = args.format == "kitti" and out is not None and (out.is_dir() or args.out[-1] == "/")
    try:
        with httpx.stream(
            "GET", route, params={"format": args.format}, headers=headers, timeout=args.timeout
        ) as r:
            if r.status_code != 200:
                r.read()
                raise _Refused(f"{r.status_code}: {_detail(r)}")
            if to_folder:
                assert out is not None
                files, unknown = _write_frames(r.iter_lines(), out)
                skipped = f"; {unknown} without a frame left out" if unknown else ""
                return f"{files} label_2 files in {out}{skipped}"
            n = 0
            sink = out.open("wb") if out is not None else sys.stdout.buffer
            try:
                for chunk in r.iter_bytes():
                    sink.write(chunk)
                    n += len(chunk)
            finally:
                if out is not None:
                    sink.close()
                else:
                    sink.flush()
            return f"{n} bytes to {out}" if out is not None else ""
    except httpx.TransportError as exc:
        raise _Refused(f"cannot reach {url}: {exc}") from exc


def _run(name: str, fn: Any, args: argparse.Namespace) -> int:
    try:
        said = fn(args)
    except ValueError as exc:
        print(f"oscl {name}: error: {exc}", file=sys.stderr)
        return 2
    except _Refused as exc:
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


def _import(args: argparse.Namespace) -> str:
    path = Path(args.file)
    body = path.read_bytes()
    jsonl = path.suffix.lower() in (".jsonl", ".ndjson", ".json")
    url = args.url.rstrip("/")
    headers = {
        **_headers(args, url, robot=False),
        "Content-Type": "application/x-ndjson" if jsonl else "text/csv",
    }
    params = {"kind": args.kind, "partial": "true" if args.partial else "false"}
    try:
        r = httpx.post(
            f"{url}/api/v1/streams/{args.stream}/labels:import",
            content=body,
            params=params,
            headers=headers,
            timeout=args.timeout,
        )
    except httpx.TransportError as exc:
        raise _Refused(f"cannot reach {url}: {exc}") from exc
    if r.status_code != 200:
        problems = ""
        if r.status_code == 422 and isinstance(r.json().get("errors"), list):
            errors = r.json()["errors"]
            problems = "".join(f"\n  row {e['row']}: {e['problem']}" for e in errors[:20])
            if len(errors) > 20:
                problems += f"\n  … {len(errors) - 20} more"
        raise _Refused(f"{r.status_code}: {_detail(r)}{problems}")
    s = r.json()
    line = (
        f"{s['human']} labels applied ({s['changed']} objects changed), "
        f"{s['suggestions']} suggestions, {s['unchanged']} unchanged, {s['skipped']} skipped"
    )
    if s["refused"]:
        line += f", {s['refused']} refused:" + "".join(
            f"\n  row {e['row']}: {e['problem']}" for e in s["errors"][:20]
        )
    return line


def run_import(args: argparse.Namespace) -> int:
    """``oscl import``: 0 applied, 1 refused or unreachable, 2 a bad argument or file."""
    return _run("import", _import, args)

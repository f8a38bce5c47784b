"""The HTTP client of ``oscl export`` and ``oscl import``: sign-in, a stream's labels
streamed out to a file or a folder, a file of labels posted in.

Errors the server or the network gives are a :class:`TransferError` naming the status
and the server's ``detail`` (an import's refused rows listed); nothing here reads the
environment, stdin or the command line (that is :mod:`app.transfer.cli`).
"""

from __future__ import annotations

import sys
from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import httpx

__all__ = [
    "ExportSummary",
    "TransferError",
    "export_labels",
    "import_labels",
    "sign_in",
]

#: Refused rows an error message lists before it says how many more there are.
LISTED_ROWS = 20


class TransferError(Exception):
    """The server said no, or could not be reached (``oscl``'s exit status 1)."""


@dataclass(frozen=True)
class ExportSummary:
    """What an export wrote: bytes to a file or stdout, or KITTI label_2 files to a folder
    (``files``; ``without_frame``: the lines of objects without a frame left out)."""

    bytes: int = 0
    files: int | None = None
    without_frame: int = 0


def _client(timeout: float, transport: httpx.BaseTransport | None) -> httpx.Client:
    return httpx.Client(timeout=timeout, transport=transport)


def detail(r: httpx.Response) -> str:
    """The server's reason for a refusal (its JSON ``detail``), at most 300 characters."""
    try:
        body = r.json()
    except ValueError:
        return r.text[:300]
    said = body.get("detail", body) if isinstance(body, dict) else body
    return said if isinstance(said, str) else str(said)[:300]


def sign_in(
    url: str,
    user: str,
    password: str,
    *,
    timeout: float = 300.0,
    transport: httpx.BaseTransport | None = None,
) -> dict[str, str]:
    """The ``Authorization`` header of a bearer token for ``user`` (``POST /auth/token``)."""
    try:
        with _client(timeout, transport) as c:
            r = c.post(f"{url}/api/v1/auth/token", data={"username": user, "password": password})
    except httpx.TransportError as exc:
        raise TransferError(f"cannot reach {url}: {exc}") from exc
    if r.status_code != 200:
        raise TransferError(f"sign-in refused ({r.status_code}): {detail(r)}")
    return {"Authorization": f"Bearer {r.json()['access_token']}"}


def write_frames(lines: Iterable[str], folder: Path) -> tuple[int, int]:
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
    for number, rows in sorted(frames.items()):
        (folder / f"{number:06d}.txt").write_text("".join(r + "\n" for r in rows))
    return len(frames), unknown


def export_labels(
    url: str,
    stream: str,
    headers: dict[str, str],
    *,
    format: Literal["csv", "jsonl", "kitti"] = "csv",
    out: Path | None = None,
    to_folder: bool = False,
    timeout: float = 300.0,
    transport: httpx.BaseTransport | None = None,
) -> ExportSummary:
    """Stream ``GET /streams/{stream}/export`` to ``out`` (stdout when None) as it arrives.

    ``to_folder`` (KITTI only): ``out`` is a folder that gets one label_2 file per frame.
    """
    route = f"{url}/api/v1/streams/{stream}/export"
    try:
        with (
            _client(timeout, transport) as c,
            c.stream("GET", route, params={"format": format}, headers=headers) as r,
        ):
            if r.status_code != 200:
                r.read()
                raise TransferError(f"{r.status_code}: {detail(r)}")
            if to_folder:
                assert out is not None
                files, unknown = write_frames(r.iter_lines(), out)
                return ExportSummary(files=files, without_frame=unknown)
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
            return ExportSummary(bytes=n)
    except httpx.TransportError as exc:
        raise TransferError(f"cannot reach {url}: {exc}") from exc


def _rows(errors: list[dict[str, Any]]) -> str:
    said = "".join(f"\n  row {e['row']}: {e['problem']}" for e in errors[:LISTED_ROWS])
    if len(errors) > LISTED_ROWS:
        said += f"\n  … {len(errors) - LISTED_ROWS} more"
    return said


def import_labels(
    url: str,
    stream: str,
    headers: dict[str, str],
    body: bytes,
    *,
    jsonl: bool,
    kind: Literal["human", "suggestion"] = "human",
    partial: bool = False,
    timeout: float = 300.0,
    transport: httpx.BaseTransport | None = None,
) -> dict[str, Any]:
    """``POST /streams/{stream}/labels:import`` of a CSV or JSON Lines ``body``; the
    server's summary (``human``, ``changed``, ``suggestions``, ``unchanged``, ``skipped``,
    ``refused`` and ``errors``)."""
    sent = {**headers, "Content-Type": "application/x-ndjson" if jsonl else "text/csv"}
    params = {"kind": kind, "partial": "true" if partial else "false"}
    try:
        with _client(timeout, transport) as c:
            r = c.post(
                f"{url}/api/v1/streams/{stream}/labels:import",
                content=body,
                params=params,
                headers=sent,
            )
    except httpx.TransportError as exc:
        raise TransferError(f"cannot reach {url}: {exc}") from exc
    if r.status_code != 200:
        problems = ""
        if r.status_code == 422 and isinstance(r.json().get("errors"), list):
            problems = _rows(r.json()["errors"])
        raise TransferError(f"{r.status_code}: {detail(r)}{problems}")
    summary: dict[str, Any] = r.json()
    return summary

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

The package: :mod:`~app.transfer.client` (the HTTP client: :func:`sign_in`,
:func:`export_labels`, :func:`import_labels`) and :mod:`~app.transfer.cli` (the
command line).
"""

from __future__ import annotations

from .cli import TOKEN_ENV, add_transfer_commands, run_export, run_import
from .client import ExportSummary, TransferError, export_labels, import_labels, sign_in

__all__ = [
    "TOKEN_ENV",
    "ExportSummary",
    "TransferError",
    "add_transfer_commands",
    "export_labels",
    "import_labels",
    "run_export",
    "run_import",
    "sign_in",
]

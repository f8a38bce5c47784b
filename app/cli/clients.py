"""``oscl push``, ``oscl export`` and ``oscl import``: the commands that talk HTTP to a server.

They are clients of a running ``oscl serve``, never of its store (which has one
owner); their code is :mod:`app.push` and :mod:`app.transfer`.
"""

from __future__ import annotations

from typing import Any

__all__ = ["add_commands"]


def add_commands(sub: Any) -> None:
    """Add ``push``, ``export`` and ``import`` to the ``oscl`` subcommands."""
    from app.push import add_push_arguments, run_push
    from app.transfer import add_transfer_commands

    p = sub.add_parser("push", help="stream a dataset folder to a running server")
    add_push_arguments(p)
    p.set_defaults(func=run_push)
    add_transfer_commands(sub)

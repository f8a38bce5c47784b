"""``oscl worker``: a process of the distributed feature-extraction pool (RabbitMQ)."""

from __future__ import annotations

from typing import Any

__all__ = ["add_commands"]


def add_commands(sub: Any) -> None:
    """Add ``worker`` to the ``oscl`` subcommands (the command itself is :mod:`app.worker`)."""
    from app.worker import add_worker_arguments, run_worker

    p = sub.add_parser(
        "worker",
        help="compute HMP features for servers with OSCL_BROKER_URL (RabbitMQ)",
        description="Take feature-extraction jobs from the broker's durable queue, one at "
        "a time, and answer each job's server (see the README's worker pool).",
    )
    add_worker_arguments(p)
    p.set_defaults(func=run_worker)

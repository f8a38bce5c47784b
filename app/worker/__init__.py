"""The distributed feature-extraction pool: ``oscl worker`` and its wire protocol.

``run`` is the worker (RabbitMQ consumer), ``extract`` its extraction process,
``protocol`` what the service (:mod:`app.services.remote`) and workers exchange.
"""

from __future__ import annotations

from .run import add_worker_arguments, run_worker, work

__all__ = ["add_worker_arguments", "run_worker", "work"]

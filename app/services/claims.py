"""The queue's leases for an API replica: :class:`StoreLeases`, done in the store.

An API process (``oscl serve --role api``) has no writer of its own, and a claim
across streams has no single owner to forward it to: it claims, leases and releases
in the store itself (:class:`~app.db.claims.QueryClaims`), with the signatures of the
writer's :class:`~app.services.commands.Commands` (each returns a future), so that
the query routes serve ``POST /api/v1/queries/next`` and the lease routes from it as
from the writer. The writers check these stored leases when they answer
(:mod:`app.services.apply`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

from sqlalchemy import Engine

from ..clock import utcnow
from ..db.claims import QueryClaims
from ..errors import ServiceError, Unavailable

__all__ = ["StoreLeases"]


class StoreLeases:
    """``claim`` / ``lease`` / ``release`` as futures, on a few threads of their own."""

    def __init__(self, engine: Engine, lease_s: float, workers: int = 4) -> None:
        self.claims = QueryClaims(engine, lease_s)
        self._pool = ThreadPoolExecutor(workers, thread_name_prefix="oscl-leases")

    def _run(self, op: Callable[[], Any]) -> Future[Any]:
        def call() -> Any:
            try:
                return op()
            except ServiceError:
                raise
            except Exception as exc:
                text = " ".join(str(getattr(exc, "orig", exc)).split())[:200]
                raise Unavailable(f"the store's leases cannot be reached: {text}") from exc

        return self._pool.submit(call)

    def claim(self, stream: str | None, user_id: int, skip: Sequence[int] = ()) -> Future[Any]:
        """Lease the most valuable free query to ``user_id`` (None: none is free)."""
        return self._run(lambda: self.claims.claim(user_id, stream, frozenset(skip), utcnow()))

    def lease(self, query_id: int, user_id: int) -> Future[Any]:
        """Lease one given query to ``user_id`` (404, or 409 if another holds it)."""
        return self._run(lambda: self.claims.lease(query_id, user_id, utcnow()))

    def release(self, query_id: int, user_id: int) -> Future[Any]:
        """Give back the lease ``user_id`` holds on a query."""
        return self._run(lambda: self.claims.release(query_id, user_id))

    def close(self) -> None:
        self._pool.shutdown(wait=True)

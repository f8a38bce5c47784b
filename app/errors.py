"""Errors of the service; ``app.api.errors`` maps them (and the core's) to HTTP status codes."""

from __future__ import annotations

__all__ = [
    "AuthError",
    "Conflict",
    "Forbidden",
    "Misconfigured",
    "NotFound",
    "NotOwner",
    "OutcomeUnknown",
    "PayloadTooLarge",
    "ServiceError",
    "Unavailable",
]


class ServiceError(Exception):
    """Base of the service's errors; the message is shown to the client."""


class NotFound(ServiceError):
    """An id that does not exist."""


class Conflict(ServiceError):
    """The request is valid but the state forbids it (answered, withdrawn, leased)."""


class OutcomeUnknown(ServiceError):
    """A write whose outcome could not be learnt in time: it may or may not be stored."""


class AuthError(ServiceError):
    """Missing or wrong credentials."""


class Forbidden(ServiceError):
    """Valid credentials whose role may not use this route."""


class PayloadTooLarge(ServiceError):
    """A body, image or point cloud beyond the configured limits."""


class Unavailable(ServiceError):
    """The store cannot take writes now (disk full, read-only, locked); retry later.

    ``retry_after``: the seconds a client should wait (the ``Retry-After`` header).
    """

    def __init__(self, message: str, retry_after: int = 1) -> None:
        super().__init__(message)
        self.retry_after = retry_after


class Misconfigured(ServiceError):
    """This server and a service it relies on disagree (a feature worker without the
    server's dictionaries): the request fails the same way until an operator acts, so a
    client should not retry it."""


class NotOwner(Unavailable):
    """Another process owns the store (``app.db.ownership``): this one may not write it.

    Raised when a second ``oscl serve`` starts on a store already served, and when a
    group commit finds that another writer took the store over (a newer epoch).
    """

    def __init__(self, message: str, retry_after: int = 5) -> None:
        super().__init__(message, retry_after)

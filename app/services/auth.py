"""Accounts, robot keys, tokens and sessions: who is calling, and may they.

Roles: ``admin`` (everything, and accounts), ``supervisor`` (the queue, answers,
labels), ``robot`` (posting objects, reading labels and events). Only hashes are
stored (``app.security``).

Signing in is bounded three ways: an attempt is counted against its account name and
its client address *before* the password is checked (429 past the limits); at most
``OSCL_SIGN_IN_CONCURRENCY`` checks run at once (each Argon2id check takes 64 MiB; one
more is a fast 503 with ``Retry-After``); and a refused sign-in takes as long as a
checked password, so that a throttled or unknown name does not answer sooner.
"""

from __future__ import annotations

import asyncio
import functools
import re
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Literal

from starlette.concurrency import run_in_threadpool

from oscl_core.exceptions import InvalidInputError

from ..clock import aware, utcnow
from ..db.accounts import Accounts
from ..errors import AuthError, Conflict, Unavailable
from ..security import (
    Principal,
    digest,
    hash_password,
    needs_rehash,
    new_api_key,
    new_token,
    password_problem,
    verify_password,
)
from ..settings import Settings

__all__ = ["DEV_KEY", "DEV_PASSWORD", "DEV_USER", "AuthService", "TooManyAttempts"]

DEV_USER, DEV_PASSWORD, DEV_KEY = "dev", "dev", "oscl-dev-key"
USER_ROLES = ("admin", "supervisor")
# A stream's name, as the API takes it (app.api.schemas.STREAM_PATTERN).
_STREAM_NAME = re.compile(r"[A-Za-z0-9_.:-]{1,100}")
_pause = asyncio.sleep  # how a refused sign-in waits (tests record it)


@functools.cache
def _dummy_hash() -> str:
    return hash_password("not the password of anyone")


class TooManyAttempts(AuthError):
    """Too many failed logins for one account, or from one address, in a short time."""

    def __init__(self, message: str, retry_after: int) -> None:
        super().__init__(message)
        self.retry_after = retry_after


class _Throttle:
    """At most ``limit`` attempts per key within ``window`` seconds that did not succeed.

    An attempt is reserved *before* its password is checked (:meth:`reserve`) and stays
    counted unless it succeeds or is never checked: concurrent attempts cannot all pass
    the check while the first ones are still hashing.
    """

    def __init__(self, limit: int = 10, window: float = 300.0, what: str = "account") -> None:
        self.limit, self.window, self.what = limit, window, what
        self._fails: dict[str, deque[float]] = {}
        self._lock = threading.Lock()

    def reserve(self, key: str) -> float:
        """Count one attempt for ``key`` now (raises when over the limit); its stamp."""
        now = time.monotonic()
        with self._lock:
            if len(self._fails) > 10_000:  # forget keys whose attempts have all aged out
                for k in [k for k, q in self._fails.items() if not q or now - q[-1] > self.window]:
                    del self._fails[k]
            q = self._fails.setdefault(key, deque())
            while q and now - q[0] > self.window:
                q.popleft()
            if len(q) >= self.limit:
                wait = int(self.window - (now - q[0])) + 1
                shown = key if len(key) <= 40 else key[:40] + "…"
                raise TooManyAttempts(
                    f"too many failed logins for this {self.what} ({shown!r}); retry in {wait} s",
                    retry_after=wait,
                )
            q.append(now)
            return now

    def release(self, key: str, stamp: float) -> None:
        """Forget one reserved attempt (it was not checked, or it succeeded)."""
        with self._lock:
            q = self._fails.get(key)
            if q is not None and stamp in q:
                q.remove(stamp)

    def clear(self, key: str) -> None:
        with self._lock:
            self._fails.pop(key, None)


@dataclass(frozen=True, slots=True)
class _Attempt:
    """A sign-in admitted by the throttles (their stamps) and holding a check slot."""

    name: str
    address: str | None
    stamp: float
    address_stamp: float


class AuthService:
    # Robots present their key on every post: a verified key is trusted for this long
    # without a database round trip. A revocation in this process clears the cache at
    # once; one made by another process (``oscl keys revoke``) takes effect within it.
    KEY_CACHE_S = 5.0

    def __init__(self, accounts: Accounts, settings: Settings) -> None:
        self.accounts = accounts
        self.settings = settings
        self.throttle = _Throttle(settings.sign_in_failures, settings.sign_in_window_s)
        self.address_throttle = _Throttle(
            settings.sign_in_failures_per_address, settings.sign_in_window_s, "address"
        )
        self._checks = threading.BoundedSemaphore(settings.sign_in_concurrency)
        self.check_s = 0.0  # a moving average of how long one password check takes
        self._keys: dict[str, tuple[float, Principal]] = {}
        self._generation = accounts.revocations

    # --------------------------------------------------------- accounts
    def add_user(self, name: str, role: str, password: str) -> int:
        """Create an account; the password policy (:func:`~app.security.password_problem`)
        is held here, for the API, the command line and every other caller alike."""
        if role not in USER_ROLES:
            raise Conflict(f"role must be one of {', '.join(USER_ROLES)}, not {role!r}")
        problem = password_problem(password, name)
        if problem is not None:
            raise InvalidInputError(problem)
        return self.accounts.add_user(name, role, hash_password(password))

    def add_key(
        self, name: str, key: str | None = None, streams: Sequence[str] | None = None
    ) -> tuple[int, str]:
        """Create a robot key; returns (id, key). The key is not stored, only its hash.

        ``streams``: the only streams the key may post to and read (None: every
        stream); a name need not be a stream yet (the key's first post creates it).
        """
        if streams is not None:
            if not streams:
                raise InvalidInputError("a scoped key needs at least one stream")
            bad = [s for s in streams if not _STREAM_NAME.fullmatch(s)]
            if bad:
                raise InvalidInputError(
                    f"not a stream name: {bad[0]!r} (1–100 of A–Z a–z 0–9 _ . : -)"
                )
        key = key or new_api_key()
        return self.accounts.add_key(name, digest(key), key[:10], streams), key

    def ensure_dev(self) -> None:
        """Dev mode only: the account dev/dev (admin) and the robot key 'oscl-dev-key'."""
        if self.accounts.user_by_name(DEV_USER) is None:
            # The one account outside the password policy: documented, and --dev only.
            self.accounts.add_user(DEV_USER, "admin", hash_password(DEV_PASSWORD))
        if self.accounts.key_by_hash(digest(DEV_KEY)) is None:
            self.add_key("dev", DEV_KEY)

    # ------------------------------------------------------------ login
    def login(
        self,
        name: str,
        password: str,
        kind: Literal["bearer", "session"],
        address: str | None = None,
    ) -> tuple[str, datetime, str | None]:
        """Check a password; returns (token, expiry, CSRF token for a session or None).

        Raises :class:`TooManyAttempts` (throttled), :class:`Unavailable` (every check
        slot busy) or :class:`AuthError` (wrong name or password, disabled account).
        """
        return self._check(self._admit(name, address), password, kind)

    def _admit(self, name: str, address: str | None) -> _Attempt:
        """Count the attempt and take a check slot, or refuse it; never waits."""
        stamp = self.throttle.reserve(name)
        try:
            at = self.address_throttle.reserve(address) if address is not None else 0.0
        except TooManyAttempts:
            self.throttle.release(name, stamp)
            raise
        attempt = _Attempt(name, address, stamp, at)
        if not self._checks.acquire(blocking=False):
            self._forget(attempt)
            raise Unavailable("too many sign-ins at once; retry in a second", retry_after=1)
        return attempt

    def _forget(self, attempt: _Attempt) -> None:
        self.throttle.release(attempt.name, attempt.stamp)
        if attempt.address is not None:
            self.address_throttle.release(attempt.address, attempt.address_stamp)

    def _check(
        self, attempt: _Attempt, password: str, kind: Literal["bearer", "session"]
    ) -> tuple[str, datetime, str | None]:
        """The password check of an admitted attempt (gives its slot back)."""
        try:
            user = self.accounts.user_by_name(attempt.name)
            # An unknown name costs a hash check too, so timing does not tell which names exist.
            stored = _dummy_hash() if user is None else user["password_hash"]
            t0 = time.perf_counter()
            good = verify_password(stored, password)
            took = time.perf_counter() - t0
            self.check_s = took if not self.check_s else 0.8 * self.check_s + 0.2 * took
            if good and user is not None and needs_rehash(stored):
                # Still within the check's slot: the new hash costs as much memory.
                self.accounts.set_password_hash(user["id"], hash_password(password))
        finally:
            self._checks.release()
        if not good or user is None or user["disabled"]:
            raise AuthError("wrong user name or password")
        self.throttle.clear(attempt.name)
        self._forget(attempt)
        token = new_token()
        csrf = new_token() if kind == "session" else None
        expires = utcnow() + timedelta(seconds=self.settings.token_ttl_s)
        self.accounts.add_token(
            user["id"], digest(token), kind, expires, None if csrf is None else digest(csrf)
        )
        return token, expires, csrf

    async def sign_in(
        self,
        name: str,
        password: str,
        kind: Literal["bearer", "session"],
        address: str | None = None,
    ) -> tuple[str, datetime, str | None]:
        """:meth:`login` in a worker thread; a refusal is answered no sooner than a check.

        Throttled, unknown and wrong names all take about one password check (the
        moving average), waited on the event loop (no thread, no memory held).
        """
        t0 = time.perf_counter()
        try:
            # Admission on the loop: a throttled or busy sign-in takes no worker thread.
            attempt = self._admit(name, address)
            return await run_in_threadpool(self._check, attempt, password, kind)
        except AuthError:
            rest = self.check_s - (time.perf_counter() - t0)
            if rest > 0:
                await _pause(rest)
            raise

    def logout(self, token: str) -> None:
        self.accounts.revoke_token(digest(token))

    # ---------------------------------------------------- who is calling
    def robot(self, key: str) -> Principal:
        h = digest(key)
        now = time.monotonic()
        if self._generation != self.accounts.revocations:
            self._keys.clear()
            self._generation = self.accounts.revocations
        hit = self._keys.get(h)
        if hit is not None and now - hit[0] < self.KEY_CACHE_S:
            return hit[1]
        row = self.accounts.key_by_hash(h)
        if row is None or row["revoked_at"] is not None:
            self._keys.pop(h, None)
            raise AuthError("unknown or revoked API key")
        principal = Principal(
            "robot", int(row["id"]), str(row["name"]), "robot", "key", row["streams"]
        )
        if len(self._keys) > 10_000:
            self._keys.clear()
        self._keys[h] = (now, principal)
        return principal

    def user(self, token: str, kind: Literal["bearer", "session"]) -> tuple[Principal, str | None]:
        """The user of a bearer token or session, and the session's CSRF hash."""
        row = self.accounts.token_user(digest(token))
        what = "bearer token" if kind == "bearer" else "session"
        if row is None or row["kind"] != kind:
            raise AuthError(f"unknown {what}")
        if row["revoked_at"] is not None:
            raise AuthError(f"this {what} was revoked (signed out)")
        expires = aware(row["expires_at"])
        if expires is not None and expires <= utcnow():
            raise AuthError(f"this {what} expired; sign in again")
        if row["disabled"]:
            raise AuthError("this account is disabled")
        via: Literal["bearer", "cookie"] = "bearer" if kind == "bearer" else "cookie"
        principal = Principal("user", int(row["user_id"]), str(row["name"]), row["role"], via)
        return principal, row["csrf_hash"]

"""Accounts, robot keys, tokens and sessions: who is calling, and may they.

Roles: ``admin`` (everything, and accounts), ``supervisor`` (the queue, answers,
labels), ``robot`` (posting objects, reading labels and events). Only hashes are
stored (``app.security``). Failed logins are throttled per account name.
"""

from __future__ import annotations

import functools
import threading
import time
from collections import deque
from datetime import datetime, timedelta
from typing import Literal

from ..db.repository import Repository, aware, utcnow
from ..errors import AuthError, Conflict
from ..security import (
    Principal,
    digest,
    hash_password,
    new_api_key,
    new_token,
    verify_password,
)
from ..settings import Settings

__all__ = ["DEV_KEY", "DEV_PASSWORD", "DEV_USER", "AuthService", "TooManyAttempts"]

DEV_USER, DEV_PASSWORD, DEV_KEY = "dev", "dev", "oscl-dev-key"
USER_ROLES = ("admin", "supervisor")


@functools.cache
def _dummy_hash() -> str:
    return hash_password("not the password of anyone")


class TooManyAttempts(AuthError):
    """Too many failed logins for one account in a short time."""

    def __init__(self, message: str, retry_after: int) -> None:
        super().__init__(message)
        self.retry_after = retry_after


class _Throttle:
    """At most ``limit`` failures per name within ``window`` seconds."""

    def __init__(self, limit: int = 10, window: float = 300.0) -> None:
        self.limit, self.window = limit, window
        self._fails: dict[str, deque[float]] = {}
        self._lock = threading.Lock()

    def check(self, name: str) -> None:
        now = time.monotonic()
        with self._lock:
            q = self._fails.get(name)
            while q and now - q[0] > self.window:
                q.popleft()
            if q and len(q) >= self.limit:
                wait = int(self.window - (now - q[0])) + 1
                raise TooManyAttempts(
                    f"too many failed logins for {name!r}; retry in {wait} s", retry_after=wait
                )

    def fail(self, name: str) -> None:
        now = time.monotonic()
        with self._lock:
            if len(self._fails) > 10_000:  # forget names whose failures have all aged out
                for k in [k for k, q in self._fails.items() if not q or now - q[-1] > self.window]:
                    del self._fails[k]
            self._fails.setdefault(name, deque()).append(now)

    def clear(self, name: str) -> None:
        with self._lock:
            self._fails.pop(name, None)


class AuthService:
    # Robots present their key on every post: a verified key is trusted for this long
    # without a database round trip. A revocation in this process clears the cache at
    # once; one made by another process (``oscl keys revoke``) takes effect within it.
    KEY_CACHE_S = 5.0

    def __init__(self, repo: Repository, settings: Settings) -> None:
        self.repo = repo
        self.settings = settings
        self.throttle = _Throttle()
        self._keys: dict[str, tuple[float, Principal]] = {}
        self._generation = repo.revocations

    # --------------------------------------------------------- accounts
    def add_user(self, name: str, role: str, password: str) -> int:
        if role not in USER_ROLES:
            raise Conflict(f"role must be one of {', '.join(USER_ROLES)}, not {role!r}")
        if not password:
            raise AuthError("the password is empty")
        return self.repo.add_user(name, role, hash_password(password))

    def add_key(self, name: str, key: str | None = None) -> tuple[int, str]:
        """Create a robot key; returns (id, key). The key is not stored, only its hash."""
        key = key or new_api_key()
        return self.repo.add_key(name, digest(key), key[:10]), key

    def ensure_dev(self) -> None:
        """Dev mode only: the account dev/dev (admin) and the robot key 'oscl-dev-key'."""
        if self.repo.user_by_name(DEV_USER) is None:
            self.add_user(DEV_USER, "admin", DEV_PASSWORD)
        if self.repo.key_by_hash(digest(DEV_KEY)) is None:
            self.add_key("dev", DEV_KEY)

    # ------------------------------------------------------------ login
    def login(
        self, name: str, password: str, kind: Literal["bearer", "session"]
    ) -> tuple[str, datetime, str | None]:
        """Check a password; returns (token, expiry, CSRF token for a session or None)."""
        self.throttle.check(name)
        user = self.repo.user_by_name(name)
        # An unknown name costs a hash check too, so timing does not tell which names exist.
        stored = _dummy_hash() if user is None else user["password_hash"]
        if not verify_password(stored, password) or user is None or user["disabled"]:
            self.throttle.fail(name)
            raise AuthError("wrong user name or password")
        self.throttle.clear(name)
        token = new_token()
        csrf = new_token() if kind == "session" else None
        expires = utcnow() + timedelta(seconds=self.settings.token_ttl_s)
        self.repo.add_token(
            user["id"], digest(token), kind, expires, None if csrf is None else digest(csrf)
        )
        return token, expires, csrf

    def logout(self, token: str) -> None:
        self.repo.revoke_token(digest(token))

    # ---------------------------------------------------- who is calling
    def robot(self, key: str) -> Principal:
        h = digest(key)
        now = time.monotonic()
        if self._generation != self.repo.revocations:
            self._keys.clear()
            self._generation = self.repo.revocations
        hit = self._keys.get(h)
        if hit is not None and now - hit[0] < self.KEY_CACHE_S:
            return hit[1]
        row = self.repo.key_by_hash(h)
        if row is None or row["revoked_at"] is not None:
            self._keys.pop(h, None)
            raise AuthError("unknown or revoked API key")
        principal = Principal("robot", int(row["id"]), str(row["name"]), "robot", "key")
        if len(self._keys) > 10_000:
            self._keys.clear()
        self._keys[h] = (now, principal)
        return principal

    def user(self, token: str, kind: Literal["bearer", "session"]) -> tuple[Principal, str | None]:
        """The user of a bearer token or session, and the session's CSRF hash."""
        row = self.repo.token_user(digest(token))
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

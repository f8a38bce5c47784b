"""Secrets: password hashing (Argon2id), random keys and tokens, and their digests.

Passwords are low-entropy, so they get a slow salted hash (argon2-cffi). API keys,
bearer tokens and session ids are 256-bit random strings: a plain SHA-256 of them
cannot be brute-forced, and it lets the store look a presented secret up by index.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
from dataclasses import dataclass
from typing import Literal

from argon2 import PasswordHasher
from argon2.exceptions import InvalidHashError, VerificationError

__all__ = [
    "Principal",
    "digest",
    "hash_password",
    "needs_rehash",
    "new_api_key",
    "new_token",
    "password_problem",
    "same_digest",
    "verify_password",
]

Role = Literal["admin", "supervisor", "robot"]
API_KEY_PREFIX = "oscl_"
# Argon2id with argon2-cffi's memory and passes (64 MiB, t = 3) in one lane: a check
# then keeps to one core, and a sign-in never takes every core from the event loop (the
# default four lanes made the fast refusals around one check wait for it). A hash made
# with other parameters is verified as it is and replaced at its next sign-in.
_hasher = PasswordHasher(parallelism=1)
MIN_PASSWORD = 12
MAX_PASSWORD = 1000


@dataclass(frozen=True, slots=True)
class Principal:
    """Who is calling: a user (admin or supervisor) or a robot key."""

    kind: Literal["user", "robot"]
    id: int
    name: str
    role: Role
    via: Literal["key", "bearer", "cookie"]
    # A robot key's streams (it posts to and reads only those); None: every stream.
    streams: tuple[str, ...] | None = None


def hash_password(password: str) -> str:
    return _hasher.hash(password)


def needs_rehash(password_hash: str) -> bool:
    """Whether ``password_hash`` was made with other parameters than today's."""
    try:
        return _hasher.check_needs_rehash(password_hash)
    except InvalidHashError:
        return False


def verify_password(password_hash: str, password: str) -> bool:
    try:
        return _hasher.verify(password_hash, password)
    except (VerificationError, InvalidHashError):
        return False


def password_problem(password: str, name: str | None = None) -> str | None:
    """Why ``password`` may not be set for a new account (``name``), or None.

    At least 12 characters, not only whitespace, not one character repeated, not the
    account's name, and no control characters.

    >>> password_problem("        "), password_problem("correct horse battery")
    ('a password needs at least 12 characters', None)
    """
    if len(password) < MIN_PASSWORD:
        return f"a password needs at least {MIN_PASSWORD} characters"
    if len(password) > MAX_PASSWORD:
        return f"a password has at most {MAX_PASSWORD} characters"
    if not password.strip():
        return "a password cannot be only whitespace"
    if len(set(password)) == 1:
        return "a password cannot be one character repeated"
    if name is not None and password.casefold() == name.casefold():
        return "a password cannot be the account's name"
    if any(ord(c) < 32 or 127 <= ord(c) < 160 for c in password):
        return "a password cannot hold control characters"
    return None


def new_api_key() -> str:
    """A robot key: ``oscl_`` + 43 URL-safe characters (256 random bits)."""
    return API_KEY_PREFIX + secrets.token_urlsafe(32)


def new_token() -> str:
    return secrets.token_urlsafe(32)


def digest(secret: str) -> str:
    """SHA-256 hex digest of a high-entropy secret (never of a password)."""
    return hashlib.sha256(secret.encode()).hexdigest()


def same_digest(secret: str, expected: str) -> bool:
    """Constant-time comparison of ``digest(secret)`` with a stored digest."""
    return hmac.compare_digest(digest(secret), expected)

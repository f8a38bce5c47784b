"""Accounts: supervisors and admins, robots' API keys, and the tokens of signed-in users.

Only hashes are stored (``app.security``); :class:`~app.services.auth.AuthService`
makes and checks the secrets.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from datetime import datetime
from typing import Any

from sqlalchemy import Engine, RowMapping, func, insert, select, update
from sqlalchemy.exc import IntegrityError

from ..clock import utcnow
from ..errors import Conflict
from .tables import keys_t, tokens_t, users_t

__all__ = ["Accounts"]


def _key(row: RowMapping) -> dict[str, Any]:
    out = dict(row)
    scope = out.get("streams")
    out["streams"] = None if scope is None else tuple(json.loads(scope))
    return out


class Accounts:
    """The accounts' SQL over one engine.

    ``revocations`` is bumped on every key revocation, so that caches of credentials
    (``AuthService``) know to drop their entries: one instance per process, shared.
    """

    def __init__(self, engine: Engine) -> None:
        self.engine = engine
        self.revocations = 0

    def add_user(self, name: str, role: str, password_hash: str) -> int:
        try:
            with self.engine.begin() as conn:
                return int(
                    conn.execute(
                        insert(users_t)
                        .values(
                            name=name,
                            role=role,
                            password_hash=password_hash,
                            disabled=False,
                            created_at=utcnow(),
                        )
                        .returning(users_t.c.id)
                    ).scalar_one()
                )
        except IntegrityError as exc:
            raise Conflict(f"a user named {name!r} already exists") from exc

    def user_by_name(self, name: str) -> dict[str, Any] | None:
        with self.engine.connect() as conn:
            row = conn.execute(select(users_t).where(users_t.c.name == name)).mappings().first()
        return None if row is None else dict(row)

    def set_password_hash(self, user_id: int, password_hash: str) -> None:
        """Replace an account's hash (the same password, hashed with today's parameters)."""
        with self.engine.begin() as conn:
            conn.execute(
                update(users_t).where(users_t.c.id == user_id).values(password_hash=password_hash)
            )

    def list_users(self) -> list[dict[str, Any]]:
        u = users_t
        with self.engine.connect() as conn:
            rows = conn.execute(
                select(u.c.id, u.c.name, u.c.role, u.c.disabled, u.c.created_at).order_by(u.c.id)
            ).mappings()
            return [dict(r) for r in rows]

    def set_user_disabled(self, user_id: int, disabled: bool) -> bool:
        """Disable (signing out every token) or enable an account; False if there is none.

        Disabling the last enabled admin raises :class:`Conflict`: the check and the
        update are one statement (SQLite) under a lock on the admins' rows (PostgreSQL),
        so two admins disabling each other at once cannot both succeed.
        """
        u = users_t
        with self.engine.begin() as conn:
            stmt = update(u).where(u.c.id == user_id).values(disabled=disabled)
            if disabled:
                admins = select(u.c.id).where(u.c.role == "admin", u.c.disabled.is_(False))
                if conn.dialect.name == "postgresql":
                    conn.execute(admins.with_for_update())
                others = (
                    select(func.count())
                    .select_from(u)
                    .where(u.c.role == "admin", u.c.disabled.is_(False), u.c.id != user_id)
                    .scalar_subquery()
                )
                stmt = stmt.where((u.c.role != "admin") | (others > 0))
            res = conn.execute(stmt)
            exists = select(u.c.id).where(u.c.id == user_id)
            if disabled and not res.rowcount and conn.execute(exists).first() is not None:
                raise Conflict("the last enabled admin cannot be disabled")
            if disabled:
                conn.execute(
                    update(tokens_t)
                    .where(tokens_t.c.user_id == user_id, tokens_t.c.revoked_at.is_(None))
                    .values(revoked_at=utcnow())
                )
        return bool(res.rowcount)

    def add_key(
        self, name: str, key_hash: str, prefix: str, streams: Sequence[str] | None = None
    ) -> int:
        """A new key; ``streams`` are the only streams it may post to and read (None: all)."""
        scope = None if streams is None else json.dumps(sorted(set(streams)))
        with self.engine.begin() as conn:
            return int(
                conn.execute(
                    insert(keys_t)
                    .values(
                        name=name,
                        key_hash=key_hash,
                        prefix=prefix,
                        created_at=utcnow(),
                        streams=scope,
                    )
                    .returning(keys_t.c.id)
                ).scalar_one()
            )

    def key_by_hash(self, key_hash: str) -> dict[str, Any] | None:
        """The key's row, ``streams`` as a tuple of names (None: every stream)."""
        with self.engine.connect() as conn:
            row = (
                conn.execute(select(keys_t).where(keys_t.c.key_hash == key_hash)).mappings().first()
            )
        return None if row is None else _key(row)

    def list_keys(self) -> list[dict[str, Any]]:
        k = keys_t
        with self.engine.connect() as conn:
            rows = conn.execute(
                select(
                    k.c.id, k.c.name, k.c.prefix, k.c.created_at, k.c.revoked_at, k.c.streams
                ).order_by(k.c.id)
            ).mappings()
            return [_key(r) for r in rows]

    def revoke_key(self, key_id: int) -> bool:
        with self.engine.begin() as conn:
            res = conn.execute(
                update(keys_t)
                .where(keys_t.c.id == key_id, keys_t.c.revoked_at.is_(None))
                .values(revoked_at=utcnow())
            )
        self.revocations += 1
        return bool(res.rowcount)

    def add_token(
        self, user_id: int, token_hash: str, kind: str, expires_at: datetime, csrf_hash: str | None
    ) -> None:
        with self.engine.begin() as conn:
            conn.execute(
                insert(tokens_t).values(
                    user_id=user_id,
                    token_hash=token_hash,
                    kind=kind,
                    csrf_hash=csrf_hash,
                    created_at=utcnow(),
                    expires_at=expires_at,
                )
            )

    def token_user(self, token_hash: str) -> dict[str, Any] | None:
        """The token row joined with its user (``None`` if unknown)."""
        t, u = tokens_t, users_t
        with self.engine.connect() as conn:
            row = (
                conn.execute(
                    select(
                        t.c.kind,
                        t.c.expires_at,
                        t.c.revoked_at,
                        t.c.csrf_hash,
                        u.c.id.label("user_id"),
                        u.c.name,
                        u.c.role,
                        u.c.disabled,
                    )
                    .join(u, u.c.id == t.c.user_id)
                    .where(t.c.token_hash == token_hash)
                )
                .mappings()
                .first()
            )
        return None if row is None else dict(row)

    def revoke_token(self, token_hash: str) -> None:
        with self.engine.begin() as conn:
            conn.execute(
                update(tokens_t)
                .where(tokens_t.c.token_hash == token_hash, tokens_t.c.revoked_at.is_(None))
                .values(revoked_at=utcnow())
            )

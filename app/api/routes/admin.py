"""Accounts and robot keys (admin only); the CLI's ``oscl users`` / ``oscl keys`` do the same."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends, Response
from starlette.concurrency import run_in_threadpool

from ...db.repository import aware
from ...errors import Conflict, NotFound
from ..bodies import json_body, request_body
from ..deps import Admin, PathId, Services, ServiceState
from ..schemas import KeyCreate, KeyCreated, KeyPublic, UserCreate, UserPublic

__all__ = ["router"]

router = APIRouter(prefix="/api/v1", tags=["admin"])


def _iso(t: Any) -> str | None:
    return None if t is None else aware(t).isoformat()  # type: ignore[union-attr]


@router.get("/users")
def list_users(svc: Services, who: Admin) -> dict[str, Any]:
    users = [
        UserPublic(**{**u, "created_at": _iso(u["created_at"])}) for u in svc.repo.list_users()
    ]
    return {"data": users, "count": len(users)}


@router.post("/users", status_code=201, openapi_extra=request_body(UserCreate))
async def add_user(
    svc: Services, who: Admin, body: Annotated[UserCreate, Depends(json_body(UserCreate))]
) -> UserPublic:
    return await run_in_threadpool(_add_user, svc, body)


def _add_user(svc: ServiceState, body: UserCreate) -> UserPublic:
    svc.auth.add_user(body.name, body.role, body.password)
    u = svc.repo.user_by_name(body.name)
    assert u is not None
    return UserPublic(
        id=u["id"],
        name=u["name"],
        role=u["role"],
        disabled=u["disabled"],
        created_at=_iso(u["created_at"]) or "",
    )


@router.post("/users/{user_id}/disable", status_code=204)
def disable_user(user_id: PathId, svc: Services, who: Admin) -> Response:
    """Disable an account and sign out all its tokens, sessions and open WebSockets.

    An admin cannot disable their own account, nor the last enabled admin (409).
    """
    if who.kind == "user" and user_id == who.id:
        raise Conflict("you cannot disable your own account")
    if not svc.repo.set_user_disabled(user_id, True):
        raise NotFound(f"no user {user_id}")
    svc.hub.end("the account was disabled", holder=("user", user_id))
    return Response(status_code=204)


@router.post("/users/{user_id}/enable", status_code=204)
def enable_user(user_id: PathId, svc: Services, who: Admin) -> Response:
    """Enable a disabled account again (its old tokens stay signed out)."""
    if not svc.repo.set_user_disabled(user_id, False):
        raise NotFound(f"no user {user_id}")
    return Response(status_code=204)


@router.get("/keys")
def list_keys(svc: Services, who: Admin) -> dict[str, Any]:
    keys = [
        KeyPublic(**{**k, "created_at": _iso(k["created_at"]), "revoked_at": _iso(k["revoked_at"])})
        for k in svc.repo.list_keys()
    ]
    return {"data": keys, "count": len(keys)}


@router.post("/keys", status_code=201, openapi_extra=request_body(KeyCreate))
async def add_key(
    svc: Services, who: Admin, body: Annotated[KeyCreate, Depends(json_body(KeyCreate))]
) -> KeyCreated:
    return await run_in_threadpool(_add_key, svc, body)


def _add_key(svc: ServiceState, body: KeyCreate) -> KeyCreated:
    """Create a robot key. The response is the only time the key is shown."""
    key_id, key = svc.auth.add_key(body.name)
    row = next(k for k in svc.repo.list_keys() if k["id"] == key_id)
    return KeyCreated(
        id=key_id,
        name=body.name,
        prefix=row["prefix"],
        key=key,
        created_at=_iso(row["created_at"]) or "",
        revoked_at=None,
    )


@router.delete("/keys/{key_id}", status_code=204)
def revoke_key(key_id: PathId, svc: Services, who: Admin) -> Response:
    """Revoke a robot key; its open WebSockets are closed."""
    if not svc.repo.revoke_key(key_id):
        raise NotFound(f"no active key {key_id}")
    svc.hub.end("the API key was revoked", holder=("robot", key_id))
    return Response(status_code=204)

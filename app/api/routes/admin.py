"""Accounts and robot keys (admin only); the CLI's ``oscl users`` / ``oscl keys`` do the same."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends, Response
from starlette.concurrency import run_in_threadpool

from ...errors import Conflict, NotFound
from ..bodies import json_body, request_body
from ..deps import AccountsDB, Admin, PathId, Services, ServiceState
from ..public import key_public, user_public
from ..schemas import KeyCreate, KeyCreated, UserCreate, UserPublic

__all__ = ["router"]

router = APIRouter(prefix="/api/v1", tags=["admin"])


@router.get("/users")
def list_users(accounts: AccountsDB, who: Admin) -> dict[str, Any]:
    users = [user_public(u) for u in accounts.list_users()]
    return {"data": users, "count": len(users)}


@router.post("/users", status_code=201, openapi_extra=request_body(UserCreate))
async def add_user(
    svc: Services, who: Admin, body: Annotated[UserCreate, Depends(json_body(UserCreate))]
) -> UserPublic:
    return await run_in_threadpool(_add_user, svc, body)


def _add_user(svc: ServiceState, body: UserCreate) -> UserPublic:
    svc.auth.add_user(body.name, body.role, body.password)
    u = svc.accounts.user_by_name(body.name)
    assert u is not None
    return user_public(u)


@router.post("/users/{user_id}/disable", status_code=204)
def disable_user(user_id: PathId, svc: Services, who: Admin) -> Response:
    """Disable an account and sign out all its tokens, sessions and open WebSockets.

    An admin cannot disable their own account, nor the last enabled admin (409).
    """
    if who.kind == "user" and user_id == who.id:
        raise Conflict("you cannot disable your own account")
    if not svc.accounts.set_user_disabled(user_id, True):
        raise NotFound(f"no user {user_id}")
    svc.hub.end("the account was disabled", holder=("user", user_id))
    return Response(status_code=204)


@router.post("/users/{user_id}/enable", status_code=204)
def enable_user(user_id: PathId, accounts: AccountsDB, who: Admin) -> Response:
    """Enable a disabled account again (its old tokens stay signed out)."""
    if not accounts.set_user_disabled(user_id, False):
        raise NotFound(f"no user {user_id}")
    return Response(status_code=204)


@router.get("/keys")
def list_keys(accounts: AccountsDB, who: Admin) -> dict[str, Any]:
    keys = [key_public(k) for k in accounts.list_keys()]
    return {"data": keys, "count": len(keys)}


@router.post("/keys", status_code=201, openapi_extra=request_body(KeyCreate))
async def add_key(
    svc: Services, who: Admin, body: Annotated[KeyCreate, Depends(json_body(KeyCreate))]
) -> KeyCreated:
    return await run_in_threadpool(_add_key, svc, body)


def _add_key(svc: ServiceState, body: KeyCreate) -> KeyCreated:
    """Create a robot key. The response is the only time the key is shown."""
    key_id, key = svc.auth.add_key(body.name, streams=body.streams)
    row = next(k for k in svc.accounts.list_keys() if k["id"] == key_id)
    return KeyCreated(**key_public(row).model_dump(), key=key)


@router.delete("/keys/{key_id}", status_code=204)
def revoke_key(key_id: PathId, svc: Services, who: Admin) -> Response:
    """Revoke a robot key; its open WebSockets are closed."""
    if not svc.accounts.revoke_key(key_id):
        raise NotFound(f"no active key {key_id}")
    svc.hub.end("the API key was revoked", holder=("robot", key_id))
    return Response(status_code=204)

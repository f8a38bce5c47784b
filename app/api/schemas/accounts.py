"""Accounts, robot keys and bearer tokens."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, Field, StringConstraints, ValidationInfo, field_validator

from ...security import MAX_PASSWORD, password_problem
from ._common import PRINTABLE_SCHEMA, AccountName, Printable, StreamName, Strict

__all__ = ["KeyCreate", "KeyCreated", "KeyPublic", "TokenPublic", "UserCreate", "UserPublic"]


class TokenPublic(BaseModel):
    access_token: str
    token_type: Literal["bearer"] = "bearer"
    expires_at: str


class UserCreate(Strict):
    name: AccountName
    role: Literal["admin", "supervisor"]
    password: Annotated[
        str,
        StringConstraints(min_length=12, max_length=MAX_PASSWORD),
        Printable,
        PRINTABLE_SCHEMA,
    ] = Field(
        description="at least 12 characters, not only whitespace, not one character "
        "repeated, not the account's name"
    )

    @field_validator("password")
    @classmethod
    def _policy(cls, password: str, info: ValidationInfo) -> str:
        problem = password_problem(password, info.data.get("name"))
        if problem is not None:
            raise ValueError(problem)
        return password


class UserPublic(BaseModel):
    id: int
    name: str
    role: str
    disabled: bool
    created_at: str


class KeyCreate(Strict):
    name: AccountName
    streams: list[StreamName] | None = Field(
        None,
        min_length=1,
        max_length=100,
        description="the only streams the key may post to and read; absent: every stream",
    )


class KeyPublic(BaseModel):
    id: int
    name: str
    prefix: str
    created_at: str
    revoked_at: str | None
    streams: list[str] | None = Field(None, description="its streams; null: every stream")


class KeyCreated(KeyPublic):
    key: str = Field(description="shown once; only its hash is stored")

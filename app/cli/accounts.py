"""``oscl users`` and ``oscl keys``: supervisor accounts and robot keys, straight in the store."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from .common import add_data_dir_argument, service_settings

__all__ = ["add_commands"]


def _auth_service(args: argparse.Namespace) -> Any:
    from app.db.accounts import Accounts
    from app.db.engine import make_engine, migrate
    from app.services.auth import AuthService

    settings = service_settings(args)
    engine = make_engine(settings.url, sqlite_synchronous=settings.sqlite_synchronous)
    migrate(engine)
    return AuthService(Accounts(engine), settings)


def _cmd_users_add(args: argparse.Namespace) -> int:
    from app.errors import ServiceError

    if not args.password_stdin:
        print(
            "oscl: error: give the password on standard input with --password-stdin",
            file=sys.stderr,
        )
        return 2
    import re

    from app.api.schemas import NAME_PATTERN
    from oscl_core.exceptions import InvalidInputError

    if not re.fullmatch(NAME_PATTERN, args.name):
        print("oscl: error: a user name has only letters, digits and . _ @ -", file=sys.stderr)
        return 2
    password = sys.stdin.readline().rstrip("\r\n")
    try:
        user_id = _auth_service(args).add_user(args.name, args.role, password)
    except InvalidInputError as exc:  # the password policy (AuthService.add_user)
        print(f"oscl: error: {exc}", file=sys.stderr)
        return 2
    except ServiceError as exc:
        print(f"oscl: error: {exc}", file=sys.stderr)
        return 1
    print(f"user {args.name} ({args.role}) created with id {user_id}")
    return 0


def _cmd_users_list(args: argparse.Namespace) -> int:
    for u in _auth_service(args).accounts.list_users():
        state = "disabled" if u["disabled"] else "active"
        print(f"{u['id']}\t{u['name']}\t{u['role']}\t{state}")
    return 0


def _cmd_users_set_disabled(args: argparse.Namespace) -> int:
    """``users disable NAME`` / ``users enable NAME`` (the last admin stays enabled)."""
    from app.errors import ServiceError

    disable = args.users_command == "disable"
    accounts = _auth_service(args).accounts
    user = accounts.user_by_name(args.name)
    if user is None:
        print(f"oscl: error: no user {args.name!r}", file=sys.stderr)
        return 1
    try:
        accounts.set_user_disabled(int(user["id"]), disable)
    except ServiceError as exc:
        print(f"oscl: error: {exc}", file=sys.stderr)
        return 1
    # A running server closes the account's open WebSockets at its next re-check.
    print(f"user {args.name} {'disabled (signed out everywhere)' if disable else 'enabled'}")
    return 0


def _cmd_keys_add(args: argparse.Namespace) -> int:
    from oscl_core.exceptions import InvalidInputError

    try:
        key_id, key = _auth_service(args).add_key(args.name, streams=args.streams)
    except InvalidInputError as exc:  # a stream name the API would refuse
        print(f"oscl: error: {exc}", file=sys.stderr)
        return 2
    scope = "every stream" if args.streams is None else "stream(s) " + ", ".join(args.streams)
    print(
        f"robot key {args.name} ({scope}) created with id {key_id}; it is shown only now:",
        file=sys.stderr,
    )
    print(key)
    return 0


def _cmd_keys_list(args: argparse.Namespace) -> int:
    for k in _auth_service(args).accounts.list_keys():
        state = "revoked" if k["revoked_at"] else "active"
        scope = "all streams" if k["streams"] is None else ",".join(k["streams"])
        print(f"{k['id']}\t{k['name']}\t{k['prefix']}…\t{state}\t{scope}")
    return 0


def _cmd_keys_revoke(args: argparse.Namespace) -> int:
    if not _auth_service(args).accounts.revoke_key(args.id):
        print(f"oscl: error: no active key {args.id}", file=sys.stderr)
        return 1
    print(f"key {args.id} revoked")
    return 0


def add_commands(sub: Any) -> None:
    """Add ``users`` and ``keys`` to the ``oscl`` subcommands."""
    users = sub.add_parser("users", help="supervisor accounts").add_subparsers(
        dest="users_command", required=True, metavar="ACTION"
    )
    p = users.add_parser("add", help="create an account")
    p.add_argument("name")
    p.add_argument("--role", choices=("admin", "supervisor"), default="supervisor")
    p.add_argument("--password-stdin", action="store_true", help="read the password from stdin")
    add_data_dir_argument(p)
    p.set_defaults(func=_cmd_users_add)
    p = users.add_parser("list", help="list accounts")
    add_data_dir_argument(p)
    p.set_defaults(func=_cmd_users_list)
    for action, what in (
        ("disable", "disable an account and sign it out everywhere"),
        ("enable", "enable a disabled account again"),
    ):
        p = users.add_parser(action, help=what)
        p.add_argument("name")
        add_data_dir_argument(p)
        p.set_defaults(func=_cmd_users_set_disabled)

    keys = sub.add_parser("keys", help="robot API keys").add_subparsers(
        dest="keys_command", required=True, metavar="ACTION"
    )
    p = keys.add_parser("add", help="create a robot key (printed once)")
    p.add_argument("name")
    p.add_argument(
        "--stream",
        dest="streams",
        action="append",
        metavar="S",
        help="the key posts to and reads only this stream (repeat for more; default: all)",
    )
    add_data_dir_argument(p)
    p.set_defaults(func=_cmd_keys_add)
    p = keys.add_parser("list", help="list robot keys")
    add_data_dir_argument(p)
    p.set_defaults(func=_cmd_keys_list)
    p = keys.add_parser("revoke", help="revoke a robot key")
    p.add_argument("id", type=int)
    add_data_dir_argument(p)
    p.set_defaults(func=_cmd_keys_revoke)

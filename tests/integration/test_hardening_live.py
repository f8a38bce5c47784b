"""Issue 15's findings that need a real ``oscl serve``, on SQLite and on PostgreSQL.

- A command whose values the database refuses fails alone (422) while other robots'
  commands, committed in the same groups, are stored and acknowledged; the store is
  not reported failing, and a restart holds every acknowledged object.
- An open WebSocket is closed with code 1008 and the reason in words when its API
  key is revoked (by an admin, or by ``oscl keys revoke`` from another process), its
  user is disabled, or its token or session is signed out.
"""

from __future__ import annotations

import contextlib
import sqlite3
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING, Any

import httpx
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

from tests.support.api import (
    OBJECTS,
    all_objects,
    check_consistent,
    clustered,
    credentials,
    ok,
    with_refs,
)

from .conftest import PASSWORD

if TYPE_CHECKING:
    from .conftest import Live, LiveServer

pytestmark = pytest.mark.slow

CLOSE_S = 30.0  # how long a socket may take to close (a loaded machine)


# ------------------------------------------------------- refused content
@contextlib.contextmanager
def refusing_evil(server: LiveServer) -> Iterator[str]:
    """The store refuses an object whose ``source_ref`` is 'evil' (a constraint added
    from outside the server, as a stricter schema would); yields the refusal's words."""
    url = server.env.get("OSCL_DATABASE_URL")
    if url is None:
        db = sqlite3.connect(server.data_dir / "oscl.db", isolation_level=None)
        try:
            db.execute(
                "CREATE TRIGGER no_evil BEFORE INSERT ON objects WHEN NEW.source_ref = 'evil' "
                "BEGIN SELECT RAISE(ABORT, 'evil is not a source'); END"
            )
            yield "evil is not a source"
            db.execute("DROP TRIGGER no_evil")
        finally:
            db.close()
        return
    import psycopg

    with psycopg.connect(url.replace("+psycopg", ""), autocommit=True) as pg:
        pg.execute(
            "ALTER TABLE objects ADD CONSTRAINT no_evil CHECK (source_ref IS DISTINCT FROM 'evil')"
        )
        yield "constraint no_evil on objects"
        pg.execute("ALTER TABLE objects DROP CONSTRAINT no_evil")


def test_a_refused_object_fails_alone_and_the_rest_of_its_group_commit_is_stored(
    live: Live,
) -> None:
    server = live.server(omega="3")
    keys = [credentials(server), server.add_key("robot-2"), server.add_key("robot-3")]
    server.start()
    honest = with_refs(clustered(90, seed=11), "ok")
    evil = [{**p, "source_ref": "evil"} for p in clustered(12, seed=12)]
    # Three robots post at once (their objects share group commits); the third
    # robot's first 24 posts alternate between an honest object and a refused one.
    third = honest[2::3]
    mixed = [p for pair in zip(third, evil, strict=False) for p in pair] + third[len(evil) :]
    shares = [honest[0::3], honest[1::3], mixed]

    def post(key: str, items: list[dict[str, Any]]) -> list[httpx.Response]:
        with server.robot(key) as c:
            return [c.post(OBJECTS, json=p) for p in items]

    with refusing_evil(server) as words, ThreadPoolExecutor(3) as pool:
        answers = [r for rs in pool.map(post, keys, shares) for r in rs]
        sup = server.supervisor("sup")
        health = ok(sup.get("/healthz"))

    refused = [r for r in answers if r.status_code != 201]
    assert len(refused) == len(evil), [r.text for r in refused if r.status_code != 422]
    for r in refused:
        assert r.status_code == 422, r.text
        detail = r.json()["detail"]
        assert detail.startswith("the database refused the objects: "), detail
        assert words in detail
    stored = sorted(r.json()["source_ref"] for r in answers if r.status_code == 201)
    assert stored == sorted(p["source_ref"] for p in honest)
    assert health["store"] == {"status": "ok"}
    assert "Traceback" not in server.log_text()

    objs = check_consistent(sup)
    assert sorted(o["source_ref"] for o in objs) == stored
    server.restart()
    sup = server.supervisor("sup")
    assert [o["id"] for o in all_objects(sup)] == [o["id"] for o in objs]
    # Without the constraint, the same object is stored.
    assert ok(server.robot(keys[0]).post(OBJECTS, json=evil[0]), 201)["source_ref"] == "evil"


# -------------------------------------------------------------- sockets
@contextlib.contextmanager
def socket(server: LiveServer, headers: dict[str, str]) -> Iterator[ClientConnection]:
    """An events socket past its ``ready`` message."""
    with connect(server.ws_url(), additional_headers=headers, open_timeout=30) as ws:
        while True:
            msg = ws.recv(timeout=60)
            if '"ready"' in str(msg):
                break
        yield ws


def _closed(ws: ClientConnection) -> tuple[int | None, str | None]:
    """Read until the server closes ``ws``: its close code and reason."""
    with contextlib.suppress(ConnectionClosed):
        while True:
            ws.recv(timeout=CLOSE_S)
    return ws.close_code, ws.close_reason


def test_open_sockets_close_when_their_credential_ends(live: Live) -> None:
    server = live.server(ws_recheck_s="0.5")
    key = credentials(server)
    other_key = server.add_key("robot-2")
    third = server.add_key("robot-3")
    server.add_user("root", role="admin")
    server.start()
    poster = server.robot(third)
    admin = server.supervisor("root")
    ids = {k["name"]: k["id"] for k in ok(admin.get("/api/v1/keys"))["data"]}

    # An admin revokes the key: its socket closes at once; another key's stays open.
    with socket(server, {"X-API-Key": key}) as ws, socket(server, {"X-API-Key": other_key}) as ws2:
        ok(admin.delete(f"/api/v1/keys/{ids['robot-1']}"), 204)
        assert _closed(ws) == (1008, "the API key was revoked")
        ok(poster.post(OBJECTS, json=clustered(1, seed=1)[0]), 201)
        assert '"object.created"' in str(ws2.recv(timeout=60))

        # `oscl keys revoke` in another process: seen by the next recheck.
        server.cli("keys", "revoke", str(ids["robot-2"]))
        code, reason = _closed(ws2)
        assert code == 1008
        assert "revoked" in str(reason)

    # The user is disabled: every socket of theirs closes.
    users = {u["name"]: u["id"] for u in ok(admin.get("/api/v1/users"))["data"]}
    token = server.token("sup")
    with socket(server, {"Authorization": f"Bearer {token}"}) as ws:
        ok(admin.post(f"/api/v1/users/{users['sup']}/disable"), 204)
        assert _closed(ws) == (1008, "the account was disabled")
    ok(admin.post(f"/api/v1/users/{users['sup']}/enable"), 204)

    # Signing a bearer token out closes its sockets, not those of another sign-in.
    token, still = server.token("sup"), server.token("sup")
    with (
        socket(server, {"Authorization": f"Bearer {token}"}) as ws,
        socket(server, {"Authorization": f"Bearer {still}"}) as ws2,
    ):
        bearer = {"Authorization": f"Bearer {token}"}
        ok(httpx.delete(f"{server.url}/api/v1/auth/token", headers=bearer, timeout=60), 204)
        assert _closed(ws) == (1008, "signed out")
        ok(poster.post(OBJECTS, json=clustered(1, seed=2)[0]), 201)
        assert '"object.created"' in str(ws2.recv(timeout=60))

    # A browser session signed out (with its CSRF token) closes its socket.
    with httpx.Client(base_url=server.url, timeout=60) as browser:
        signed_in = ok(
            browser.post("/api/v1/auth/session", data={"username": "sup", "password": PASSWORD})
        )
        cookie = f"oscl_session={browser.cookies['oscl_session']}"
        with socket(server, {"Cookie": cookie}) as ws:
            out = browser.delete(
                "/api/v1/auth/session", headers={"X-CSRF-Token": signed_in["csrf_token"]}
            )
            ok(out, 204)
            assert _closed(ws) == (1008, "signed out")

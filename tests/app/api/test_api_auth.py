"""Who may call what: API keys, bearer tokens, session cookies with CSRF, roles, throttling."""

from __future__ import annotations

import re
import time
from typing import Any

import pytest
from starlette.websockets import WebSocketDisconnect

from app.services.auth import DEV_KEY, DEV_PASSWORD, DEV_USER
from tests.app.conftest import PASSWORD, Service, ServiceFactory, vec

# Routes anyone may call (sign-in, liveness, the OpenAPI document and its viewers).
PUBLIC = {
    ("post", "/api/v1/auth/token"),
    ("post", "/api/v1/auth/session"),
    ("get", "/healthz"),
}

# Every protected route with a valid body, and the roles it admits.
ROBOT, SUPERVISOR, ADMIN = "robot", "supervisor", "admin"
SIGNED_IN = {ROBOT, SUPERVISOR, ADMIN}
ROUTES: list[tuple[str, str, dict[str, Any] | None, set[str]]] = [
    ("post", "/api/v1/objects", {"features": vec("A")}, {ROBOT, ADMIN}),
    ("post", "/api/v1/objects/batch", {"objects": [{"features": vec("A")}]}, {ROBOT, ADMIN}),
    ("get", "/api/v1/objects", None, SIGNED_IN),
    ("get", "/api/v1/objects/1", None, SIGNED_IN),
    ("get", "/api/v1/objects/1/cluster", None, SIGNED_IN),
    ("get", "/api/v1/objects/1/media/rgb", None, SIGNED_IN),
    ("post", "/api/v1/objects/1/label", {"label": "mug"}, {SUPERVISOR, ADMIN}),
    ("delete", "/api/v1/objects/1/label", None, {SUPERVISOR, ADMIN}),
    ("get", "/api/v1/queries", None, {SUPERVISOR, ADMIN}),
    ("get", "/api/v1/queries/1", None, {SUPERVISOR, ADMIN}),
    ("post", "/api/v1/queries/next", None, {SUPERVISOR, ADMIN}),
    ("delete", "/api/v1/queries/1/lease", None, {SUPERVISOR, ADMIN}),
    ("post", "/api/v1/queries/1/lease", None, {SUPERVISOR, ADMIN}),
    ("post", "/api/v1/queries/1/answer", {"label": "mug"}, {SUPERVISOR, ADMIN}),
    ("get", "/api/v1/stats", None, SIGNED_IN),
    ("get", "/api/v1/labels", None, SIGNED_IN),
    ("get", "/api/v1/auth/me", None, SIGNED_IN),
    ("get", "/api/v1/users", None, {ADMIN}),
    (
        "post",
        "/api/v1/users",
        {"name": "newbie", "role": "supervisor", "password": "long enough"},
        {ADMIN},
    ),
    ("post", "/api/v1/users/999/disable", None, {ADMIN}),
    ("post", "/api/v1/users/999/enable", None, {ADMIN}),
    ("get", "/api/v1/keys", None, {ADMIN}),
    ("post", "/api/v1/keys", {"name": "arm"}, {ADMIN}),
    ("delete", "/api/v1/keys/999", None, {ADMIN}),
]
# Signing out is tested on its own (it would end the caller's token mid-table).
SIGN_OUT = [("delete", "/api/v1/auth/token"), ("delete", "/api/v1/auth/session")]


def _call(svc: Service, method: str, path: str, body: Any, headers: dict[str, str]) -> Any:
    return svc.client.request(method.upper(), path, json=body, headers=headers)


def _api_routes(svc: Service) -> list[tuple[str, str]]:
    """(method, path template) of every documented JSON API route (browser pages aside)."""
    spec = svc.client.get("/openapi.json").json()
    return [
        (m, p)
        for p, ops in spec["paths"].items()
        for m in ops
        if p.startswith("/api/") or p == "/healthz"
    ]


def test_the_route_table_names_only_real_routes(svc: Service) -> None:
    """Every entry of ROUTES exists, and (checked separately) every route needs credentials.

    A route missing from the table is still covered by the 401 test below; add it to
    ROUTES to have its roles checked too.
    """
    documented = {(m, re.sub(r"\{[a-z_]+\}", "{}", p)) for m, p in _api_routes(svc)}
    listed = {(m, re.sub(r"\b999\b|\b1\b|rgb$", "{}", p)) for m, p, _, _ in ROUTES} | {
        (m, p) for m, p in [*PUBLIC, *SIGN_OUT]
    }
    assert listed - documented == set(), "table entries without a route"
    assert len(listed) == len(ROUTES) + len(PUBLIC) + len(SIGN_OUT), "duplicate entries"


def test_every_route_needs_credentials(svc: Service) -> None:
    """Without credentials every API route but sign-in and liveness is 401 (from the OpenAPI)."""
    seen = 0
    for method, path in _api_routes(svc):
        if (method, path) in PUBLIC:
            continue
        concrete = re.sub(r"\{name\}", "rgb", re.sub(r"\{[a-z_]+_id\}", "1", path))
        r = svc.client.request(method.upper(), concrete, json={})
        assert r.status_code == 401, (method, path, r.status_code, r.text)
        assert r.headers["www-authenticate"] == "Bearer"
        assert "sign in" in r.json()["detail"]
        seen += 1
    assert seen >= len(ROUTES) + len(SIGN_OUT)
    assert svc.client.get("/healthz").json()["status"] == "ok"


BROKEN_BODIES = [
    ("application/json", b"{"),  # FastAPI decodes a body before the route's dependencies: 422
    ("application/json", b"\xff\xfe"),
    ("application/json", b"\x80{}"),  # not UTF-8: FastAPI's own 400
]


@pytest.mark.parametrize(("content_type", "raw"), BROKEN_BODIES)
def test_credentials_and_role_come_before_an_undecodable_body(
    svc: Service, robot: dict[str, str], sup: dict[str, str], content_type: str, raw: bytes
) -> None:
    """A caller who may not use a route gets its 401/403 whatever body it sent: nothing
    of the route's schema before sign-in; only a caller let in hears about the body."""
    posting = [(m, p) for m, p, body, _ in ROUTES if m == "post" and body is not None]
    for method, path in posting:
        for headers in ({}, {"X-API-Key": "not-a-key"}):
            r = svc.client.request(
                method.upper(), path, content=raw, headers={**headers, "Content-Type": content_type}
            )
            assert r.status_code == 401, (path, headers, r.status_code, r.text)
            assert r.headers["www-authenticate"] == "Bearer"
    refused = svc.client.post(
        "/api/v1/queries/1/answer", content=raw, headers={**robot, "Content-Type": content_type}
    )
    assert refused.status_code == 403, refused.text
    assert "signed in as robot" in refused.json()["detail"]
    let_in = svc.client.post(
        "/api/v1/objects", content=raw, headers={**robot, "Content-Type": content_type}
    )
    assert let_in.status_code in (400, 422), let_in.text
    # a route whose body FastAPI decodes itself, for a caller who may use it
    answer = svc.client.post(
        "/api/v1/queries/1/answer", content=raw, headers={**sup, "Content-Type": content_type}
    )
    assert answer.status_code in (400, 422), answer.text
    # sign-in itself is public: its broken body is reported as such
    form = {"Content-Type": content_type}
    token = svc.client.post("/api/v1/auth/token", content=raw, headers=form)
    assert token.status_code in (400, 422), token.text


def test_roles_admit_exactly_their_routes(
    svc: Service, robot: dict[str, str], sup: dict[str, str], admin: dict[str, str]
) -> None:
    callers = {ROBOT: robot, SUPERVISOR: sup, ADMIN: admin}
    wrong = []
    for method, path, body, allowed in ROUTES:
        for role, headers in callers.items():
            r = _call(svc, method, path, body, headers)
            if role in allowed:
                ok = r.status_code not in (401, 403) and r.status_code < 500
            else:
                ok = r.status_code == 403 and f"signed in as {role}" in r.json()["detail"]
            if not ok:
                wrong.append((role, method, path, r.status_code))
    assert wrong == []


def test_admin_can_post_objects_and_answer(svc: Service, admin: dict[str, str]) -> None:
    rec = svc.post(admin, vec("A"))
    out = svc.answer(admin, rec["query_id"], "mug")
    assert out["query"]["answered_by"] == "root"
    assert svc.get(admin, "/api/v1/auth/me")["role"] == "admin"


def test_me_says_who_is_calling(svc: Service, robot: dict[str, str], sup: dict[str, str]) -> None:
    assert svc.get(robot, "/api/v1/auth/me") | {"id": 0} == {
        "kind": "robot",
        "id": 0,
        "name": "robot",
        "role": "robot",
        "via": "key",
    }
    me = svc.get(sup, "/api/v1/auth/me")
    assert (me["kind"], me["name"], me["role"], me["via"]) == (
        "user",
        "sup1",
        "supervisor",
        "bearer",
    )


def test_an_unknown_key_and_a_malformed_authorization_are_refused(svc: Service) -> None:
    r = svc.client.get("/api/v1/stats", headers={"X-API-Key": "oscl_guess"})
    assert r.status_code == 401
    assert "API key" in r.json()["detail"]
    r = svc.client.get("/api/v1/stats", headers={"Authorization": "Basic cm9vdDpyb290"})
    assert r.status_code == 401
    assert "Bearer" in r.json()["detail"]
    r = svc.client.get("/api/v1/stats", headers={"Authorization": "Bearer not-a-token"})
    assert r.status_code == 401


def test_a_revoked_key_is_refused(svc: Service, admin: dict[str, str]) -> None:
    r = svc.client.post("/api/v1/keys", json={"name": "arm-7"}, headers=admin)
    assert r.status_code == 201
    created = r.json()
    key = created["key"]
    assert key.startswith("oscl_")
    assert created["prefix"] == key[:10]
    assert created["revoked_at"] is None
    robot = {"X-API-Key": key}
    assert (
        svc.client.post("/api/v1/objects", json={"features": vec("A")}, headers=robot).status_code
        == 201
    )
    listed = svc.get(admin, "/api/v1/keys")["data"]
    assert [k["name"] for k in listed] == ["arm-7"]
    assert all(key not in str(k) for k in listed)  # only shown once
    assert svc.client.delete(f"/api/v1/keys/{created['id']}", headers=admin).status_code == 204
    r = svc.client.get("/api/v1/stats", headers=robot)
    assert r.status_code == 401
    assert "revoked" in r.json()["detail"]
    assert svc.get(admin, "/api/v1/keys")["data"][0]["revoked_at"] is not None
    assert svc.client.delete(f"/api/v1/keys/{created['id']}", headers=admin).status_code == 404


def test_a_wrong_password_is_refused(svc: Service) -> None:
    svc.add_user("sup1")
    for name, password in (("sup1", "wrong password"), ("nobody", PASSWORD)):
        r = svc.client.post("/api/v1/auth/token", data={"username": name, "password": password})
        assert r.status_code == 401
        assert r.json()["detail"] == "wrong user name or password"


def test_ten_failures_lock_the_account_even_for_the_right_password(svc: Service) -> None:
    svc.add_user("sup1")
    svc.add_user("sup2")
    for _ in range(10):
        r = svc.client.post("/api/v1/auth/token", data={"username": "sup1", "password": "nope"})
        assert r.status_code == 401
    r = svc.client.post("/api/v1/auth/token", data={"username": "sup1", "password": PASSWORD})
    assert r.status_code == 429
    assert "too many failed logins" in r.json()["detail"]
    r = svc.client.post("/api/v1/auth/session", data={"username": "sup1", "password": PASSWORD})
    assert r.status_code == 429
    # Another account is not affected.
    svc.login("sup2")
    # The lock lasts one window.
    svc.state.auth.throttle.window = 0.1
    time.sleep(0.15)
    svc.login("sup1")


def test_a_successful_login_clears_the_failures(svc: Service) -> None:
    svc.add_user("sup1")
    for _ in range(2):
        for _ in range(9):
            r = svc.client.post("/api/v1/auth/token", data={"username": "sup1", "password": "nope"})
            assert r.status_code == 401
        svc.login("sup1")


def test_an_expired_token_is_refused(make_service: ServiceFactory) -> None:
    svc = make_service(token_ttl_s=0.1)
    sup = svc.user("sup1")
    time.sleep(0.2)
    r = svc.client.get("/api/v1/stats", headers=sup)
    assert r.status_code == 401
    assert "expired" in r.json()["detail"]


def test_signing_out_ends_the_token(svc: Service, sup: dict[str, str]) -> None:
    assert svc.client.get("/api/v1/stats", headers=sup).status_code == 200
    assert svc.client.delete("/api/v1/auth/token", headers=sup).status_code == 204
    r = svc.client.get("/api/v1/stats", headers=sup)
    assert r.status_code == 401
    assert "revoked" in r.json()["detail"]


def test_a_disabled_account_is_signed_out(svc: Service, admin: dict[str, str]) -> None:
    user_id = svc.add_user("sup1")
    sup = svc.login("sup1")
    r = svc.client.post(f"/api/v1/users/{user_id}/disable", headers=admin)
    assert r.status_code == 204
    assert svc.client.get("/api/v1/stats", headers=sup).status_code == 401
    r = svc.client.post("/api/v1/auth/token", data={"username": "sup1", "password": PASSWORD})
    assert r.status_code == 401
    users = {u["name"]: u for u in svc.get(admin, "/api/v1/users")["data"]}
    assert users["sup1"]["disabled"] is True
    # Enabled again: a new sign-in works, the old token stays signed out.
    assert svc.client.post(f"/api/v1/users/{user_id}/enable", headers=admin).status_code == 204
    assert svc.client.get("/api/v1/stats", headers=sup).status_code == 401
    r = svc.client.post("/api/v1/auth/token", data={"username": "sup1", "password": PASSWORD})
    assert r.status_code == 200


class TestSessionCookie:
    @pytest.fixture
    def signed_in(self, svc: Service) -> str:
        """Sign the client in with the browser flow; returns the CSRF token."""
        svc.add_user("sup1")
        r = svc.client.post("/api/v1/auth/session", data={"username": "sup1", "password": PASSWORD})
        assert r.status_code == 200
        cookies = r.headers.get_list("set-cookie")
        session = next(c for c in cookies if c.startswith("oscl_session="))
        csrf_cookie = next(c for c in cookies if c.startswith("oscl_csrf="))
        assert "httponly" in session.lower()
        assert "samesite=strict" in session.lower()
        assert "httponly" not in csrf_cookie.lower()  # the page's script reads it
        csrf: str = r.json()["csrf_token"]
        assert svc.client.cookies["oscl_csrf"] == csrf
        return csrf

    def test_a_cookie_get_works(self, svc: Service, signed_in: str) -> None:
        r = svc.client.get("/api/v1/auth/me")
        assert r.status_code == 200
        assert (r.json()["name"], r.json()["via"]) == ("sup1", "cookie")
        assert svc.client.get("/api/v1/queries").status_code == 200

    def test_an_unsafe_cookie_request_needs_the_csrf_token(
        self, svc: Service, signed_in: str
    ) -> None:
        robot = svc.robot()
        rec = svc.client.post("/api/v1/objects", json={"features": vec("A")}, headers=robot).json()
        path = f"/api/v1/queries/{rec['query_id']}/answer"
        r = svc.client.post(path, json={"label": "mug"})
        assert r.status_code == 403
        assert "X-CSRF-Token" in r.json()["detail"]
        r = svc.client.post(path, json={"label": "mug"}, headers={"X-CSRF-Token": "forged"})
        assert r.status_code == 403
        assert svc.client.get(f"/api/v1/queries/{rec['query_id']}").json()["status"] == "pending"
        r = svc.client.post(path, json={"label": "mug"}, headers={"X-CSRF-Token": signed_in})
        assert r.status_code == 200
        assert r.json()["query"]["answered_by"] == "sup1"

    def test_signing_out_ends_the_session(self, svc: Service, signed_in: str) -> None:
        session = svc.client.cookies["oscl_session"]
        assert svc.client.delete("/api/v1/auth/session").status_code == 403  # CSRF applies
        r = svc.client.delete("/api/v1/auth/session", headers={"X-CSRF-Token": signed_in})
        assert r.status_code == 204
        assert "oscl_session" not in svc.client.cookies
        svc.client.cookies.set("oscl_session", session)
        r = svc.client.get("/api/v1/auth/me")
        assert r.status_code == 401
        assert "revoked" in r.json()["detail"]

    def test_a_session_is_not_a_bearer_token(self, svc: Service, signed_in: str) -> None:
        session = svc.client.cookies["oscl_session"]
        svc.client.cookies.clear()
        r = svc.client.get("/api/v1/auth/me", headers={"Authorization": f"Bearer {session}"})
        assert r.status_code == 401
        bearer = svc.login("sup1")["Authorization"].split()[1]
        svc.client.cookies.set("oscl_session", bearer)
        assert svc.client.get("/api/v1/auth/me").status_code == 401


def test_admin_manages_accounts(svc: Service, admin: dict[str, str], sup: dict[str, str]) -> None:
    body = {"name": "carol", "role": "supervisor", "password": "carols password"}
    r = svc.client.post("/api/v1/users", json=body, headers=admin)
    assert r.status_code == 201
    assert (r.json()["name"], r.json()["role"], r.json()["disabled"]) == (
        "carol",
        "supervisor",
        False,
    )
    svc.login("carol", "carols password")
    r = svc.client.post("/api/v1/users", json=body, headers=admin)
    assert r.status_code == 409
    assert "already exists" in r.json()["detail"]
    users = svc.get(admin, "/api/v1/users")["data"]
    assert [u["name"] for u in users] == ["root", "sup1", "carol"]
    assert all("password" not in k for u in users for k in u)
    for method, path, payload in (
        ("get", "/api/v1/users", None),
        ("post", "/api/v1/users", {**body, "name": "mallory", "role": "admin"}),
        ("get", "/api/v1/keys", None),
        ("post", "/api/v1/keys", {"name": "sneaky"}),
    ):
        assert _call(svc, method, path, payload, sup).status_code == 403
    assert svc.state.accounts.user_by_name("mallory") is None
    assert svc.get(admin, "/api/v1/keys")["data"] == []


def test_no_default_credentials_outside_dev_mode(make_service: ServiceFactory) -> None:
    svc = make_service(dev=False)
    r = svc.client.post(
        "/api/v1/objects", json={"features": vec("A")}, headers={"X-API-Key": DEV_KEY}
    )
    assert r.status_code == 401
    r = svc.client.post("/api/v1/auth/token", data={"username": DEV_USER, "password": DEV_PASSWORD})
    assert r.status_code == 401
    assert svc.state.accounts.list_users() == []
    assert svc.state.accounts.list_keys() == []


def test_dev_mode_creates_the_dev_credentials(make_service: ServiceFactory) -> None:
    svc = make_service(dev=True)
    key = {"X-API-Key": DEV_KEY}
    assert (
        svc.client.post("/api/v1/objects", json={"features": vec("A")}, headers=key).status_code
        == 201
    )
    dev = svc.login(DEV_USER, DEV_PASSWORD)
    assert svc.get(dev, "/api/v1/auth/me")["role"] == "admin"


class TestWebSocket:
    def test_without_credentials_the_handshake_is_refused(self, svc: Service) -> None:
        with (
            pytest.raises(WebSocketDisconnect) as info,
            svc.client.websocket_connect("/api/v1/events"),
        ):
            pass  # pragma: no cover - the server closes before accepting
        assert info.value.code == 1008

    def test_a_robot_key_receives_committed_events(
        self, svc: Service, robot: dict[str, str]
    ) -> None:
        rec = svc.post(robot, vec("A"))
        with svc.client.websocket_connect("/api/v1/events?after=0", headers=dict(robot)) as ws:
            replayed = []
            while (msg := ws.receive_json())["type"] != "ready":
                replayed.append(msg)
        by_type = {e["type"]: e for e in replayed}
        assert sorted(by_type) == ["object.created", "query.created"]
        assert by_type["object.created"]["data"]["id"] == rec["id"]
        assert by_type["query.created"]["data"]["object_id"] == rec["id"]
        assert [e["id"] for e in replayed] == sorted(e["id"] for e in replayed)
        assert msg["last_event_id"] == replayed[-1]["id"]

    def test_an_after_beyond_the_log_is_a_reset(self, svc: Service, robot: dict[str, str]) -> None:
        """A client from another log (the store was reset) starts over from ours."""
        svc.post(robot, vec("A"))
        newest = svc.state.reads.events.last_event_id()
        url = "/api/v1/events?after={}"
        with svc.client.websocket_connect(url.format(newest), headers=dict(robot)) as ws:
            assert ws.receive_json() == {"type": "ready", "last_event_id": newest}
        with svc.client.websocket_connect(url.format(newest + 50), headers=dict(robot)) as ws:
            assert ws.receive_json() == {"type": "ready", "last_event_id": newest, "reset": True}
            rec = svc.post(robot, vec("B"))  # a new center: its events come live, none skipped
            live = ws.receive_json()
        assert (live["id"], live["type"], live["data"]["id"]) == (
            newest + 1,
            "object.created",
            rec["id"],
        )

    def test_a_cookie_socket_must_come_from_our_own_pages(self, svc: Service) -> None:
        svc.add_user("sup1")
        r = svc.client.post("/api/v1/auth/session", data={"username": "sup1", "password": PASSWORD})
        assert r.status_code == 200
        ours = {"origin": "http://testserver"}
        with svc.client.websocket_connect("/api/v1/events?after=0", headers=ours) as ws:
            assert ws.receive_json()["type"] == "ready"
        with (
            pytest.raises(WebSocketDisconnect) as info,
            svc.client.websocket_connect(
                "/api/v1/events", headers={"origin": "http://evil.example"}
            ),
        ):
            pass  # pragma: no cover - the server closes before accepting
        assert info.value.code == 1008

    def test_a_revoked_key_cannot_connect(self, svc: Service, admin: dict[str, str]) -> None:
        created = svc.client.post("/api/v1/keys", json={"name": "arm"}, headers=admin).json()
        svc.client.delete(f"/api/v1/keys/{created['id']}", headers=admin)
        with (
            pytest.raises(WebSocketDisconnect) as info,
            svc.client.websocket_connect("/api/v1/events", headers={"X-API-Key": created["key"]}),
        ):
            pass  # pragma: no cover - the server closes before accepting
        assert info.value.code == 1008


def test_revoked_expired_and_disabled_callers_are_refused_on_every_route(
    make_service: ServiceFactory,
) -> None:
    """The route table again, for callers whose credentials no longer hold: each is
    refused with 401 everywhere, for the same reason as on ``/auth/me``, and changes
    nothing."""
    svc = make_service(token_ttl_s=1.0)
    admin = svc.user("boss", "admin")
    key_id, key = svc.state.auth.add_key("arm")
    assert svc.client.delete(f"/api/v1/keys/{key_id}", headers=admin).status_code == 204
    gone_id = svc.add_user("gone")
    gone = svc.login("gone")
    assert svc.client.post(f"/api/v1/users/{gone_id}/disable", headers=admin).status_code == 204
    expiring = {"expired supervisor": svc.user("old"), "expired admin": admin}
    before = svc.stats(svc.robot())
    time.sleep(1.2)
    callers = {"revoked key": {"X-API-Key": key}, "disabled account": gone, **expiring}
    reasons = {
        "revoked key": "revoked",
        "expired supervisor": "expired",
        "expired admin": "expired",
    }

    wrong = []
    for who, headers in callers.items():
        probe = svc.client.get("/api/v1/auth/me", headers=headers)
        assert probe.status_code == 401, who
        assert reasons.get(who, "") in probe.json()["detail"], (who, probe.text)
        for method, path, body, _ in [*ROUTES, *((m, p, None, set()) for m, p in SIGN_OUT)]:
            r = _call(svc, method, path, body, headers)
            if r.status_code != 401 or r.json() != probe.json():
                wrong.append((who, method, path, r.status_code, r.text[:80]))
    assert wrong == []
    assert svc.stats(svc.robot()) == before


def test_secrets_are_stored_only_as_hashes(svc: Service, admin: dict[str, str]) -> None:
    """No password, key, token, session or CSRF token is anywhere in the database file."""
    r = svc.client.post("/api/v1/keys", json={"name": "arm"}, headers=admin)
    key = r.json()["key"]
    svc.add_user("sup1", password="a password nobody guesses")
    bearer = svc.login("sup1", "a password nobody guesses")["Authorization"].split()[1]
    r = svc.client.post(
        "/api/v1/auth/session", data={"username": "sup1", "password": "a password nobody guesses"}
    )
    session, csrf = r.cookies["oscl_session"], r.json()["csrf_token"]
    assert (
        svc.client.post(
            "/api/v1/objects", json={"features": vec("A")}, headers={"X-API-Key": key}
        ).status_code
        == 201
    )

    files = sorted(svc.settings.data_dir.glob("oscl.db*"))
    stored = b"".join(f.read_bytes() for f in files)
    assert b"sup1" in stored  # the scan does see what was written
    for name, secret in {
        "password": "a password nobody guesses",
        "robot key": key,
        "bearer token": bearer,
        "session": session,
        "CSRF token": csrf,
    }.items():
        assert secret.encode() not in stored, f"the {name} is stored in clear"
    user = svc.state.accounts.user_by_name("sup1")
    assert user is not None
    assert user["password_hash"].startswith("$argon2id$")

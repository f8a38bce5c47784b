"""Issue 15, the outside attack: each finding refused at its cause.

Bodies read only after the caller is let in, and within bounds while they stream;
control characters refused at the boundary; sign-ins bounded (check slots, a throttle
that reserves before it checks); WebSockets closed with their credential; no login
CSRF, no sign-out by a neighbouring port; pages clamped; the password policy and the
last admin; ``Secure`` cookies behind a trusted proxy; no ``Host`` in redirects.
"""

from __future__ import annotations

import io
import json
import random
import threading
import time
from collections.abc import Iterator, MutableMapping
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import pytest
from argon2 import PasswordHasher
from sqlalchemy import update
from starlette.websockets import WebSocketDisconnect

from app import security
from app.api.bodies import JsonBounds
from app.cli import main
from app.db.tables import tokens_t
from app.errors import AuthError, PayloadTooLarge
from app.services import auth as auth_module
from app.services.auth import DEV_PASSWORD, DEV_USER, TooManyAttempts
from oscl_core.exceptions import InvalidInputError
from tests.app.conftest import PASSWORD, Service, ServiceFactory, make_settings, vec

JSON = {"Content-Type": "application/json"}
MiB = 2**20


# ------------------------------------------------------------------ a raw ASGI call
def _raw(
    svc: Service, method: str, path: str, headers: dict[str, str], chunks: Iterator[bytes]
) -> dict[str, Any]:
    """Call the app on the TestClient's loop with a streamed body; how much it read."""
    app = svc.client.app
    out: dict[str, Any] = {"status": None, "body": b"", "read": 0}

    async def call() -> None:
        async def receive() -> MutableMapping[str, Any]:
            try:
                chunk = next(chunks)
            except StopIteration:
                return {"type": "http.request", "body": b"", "more_body": False}
            out["read"] += len(chunk)
            return {"type": "http.request", "body": chunk, "more_body": True}

        async def send(message: MutableMapping[str, Any]) -> None:
            if message["type"] == "http.response.start":
                out["status"] = message["status"]
            elif message["type"] == "http.response.body":
                out["body"] += message.get("body", b"")

        scope = {
            "type": "http",
            "asgi": {"version": "3.0"},
            "http_version": "1.1",
            "method": method,
            "scheme": "http",
            "path": path,
            "raw_path": path.encode(),
            "root_path": "",
            "query_string": b"",
            "headers": [
                (b"host", b"testserver"),
                *((k.lower().encode(), v.encode()) for k, v in headers.items()),
            ],
            "client": ("testclient", 50000),
            "server": ("testserver", 80),
            "state": {},
        }
        await app(scope, receive, send)

    svc.client.portal.call(call)  # type: ignore[union-attr]
    return out


def _repeat(head: bytes, item: bytes, total: int, tail: bytes = b"") -> Iterator[bytes]:
    """``head`` + ``item`` repeated to about ``total`` bytes + ``tail``, in 64 KiB chunks."""
    yield head
    block = item * (65_536 // len(item))
    for _ in range(total // len(block)):
        yield block
    yield tail


@pytest.fixture
def svc(make_service: ServiceFactory) -> Service:
    return make_service()


# ------------------------------------------------------------------ 1. caller before body
SMALL_ROUTES = [
    "/api/v1/queries/1/answer",
    "/api/v1/objects/1/label",
    "/api/v1/users",
    "/api/v1/keys",
]


@pytest.mark.parametrize("path", SMALL_ROUTES)
def test_an_anonymous_body_is_not_read(svc: Service, path: str) -> None:
    """Finding 1: 60 MiB of ``[[],[],…]`` from nobody is a 401 without one byte read."""
    out = _raw(svc, "POST", path, JSON, _repeat(b"[", b"[],", 60 * MiB, b"[]]"))
    assert out["status"] == 401, out
    assert out["read"] == 0


@pytest.mark.parametrize("path", SMALL_ROUTES)
def test_a_signed_in_body_over_the_small_cap_is_refused(svc: Service, path: str) -> None:
    admin = svc.user("root", role="admin")
    declared = {**admin, **JSON, "Content-Length": str(60 * MiB)}
    out = _raw(svc, "POST", path, declared, _repeat(b"[", b"[],", 60 * MiB, b"[]]"))
    assert out["status"] == 413, out
    assert out["read"] == 0, "read a body whose declared length is over the cap"
    out = _raw(svc, "POST", path, {**admin, **JSON}, _repeat(b"[", b"[],", 60 * MiB, b"[]]"))
    assert out["status"] == 413, out
    assert str(svc.settings.small_body_bytes).encode() in out["body"]
    assert out["read"] <= svc.settings.small_body_bytes + 2 * 65_536


def test_no_route_has_fastapi_parse_a_json_body() -> None:
    """Every JSON body is read by the route's own dependency, after its caller check.

    (FastAPI reads a declared body before any dependency runs.) The sign-in forms are
    the only bodies FastAPI parses: their routes are public, and under the small cap.
    """
    from fastapi import params
    from fastapi.dependencies.models import Dependant
    from fastapi.routing import APIRoute

    from app.api.routes import (
        admin,
        auth,
        clusters,
        events,
        me,
        metrics,
        objects,
        pictures,
        queries,
        stats,
    )
    from app.web import pages, signin

    def bodies(d: Dependant) -> list[Any]:
        return [*d.body_params, *(b for sub in d.dependencies for b in bodies(sub))]

    json, forms = [], set()
    for module in (
        admin,
        auth,
        clusters,
        events,
        me,
        metrics,
        objects,
        pictures,
        queries,
        stats,
        signin,
        pages,
    ):
        for r in module.router.routes:
            if isinstance(r, APIRoute):
                for b in bodies(r.dependant):
                    if isinstance(b.field_info, params.Form):
                        forms.add(r.path)
                    else:
                        json.append(r.path)
    assert json == []
    assert forms == {"/api/v1/auth/token", "/api/v1/auth/session", "/login", "/logout"}


# ------------------------------------------------------------------ 6. robot bodies
@pytest.mark.parametrize(
    ("path", "chunks"),
    [
        ("/api/v1/objects", lambda: _repeat(b'{"features": [', b"0,", 60 * MiB, b"0]}")),
        ("/api/v1/objects", lambda: _repeat(b'{"points": [', b"[1,2,3],", 60 * MiB, b"[1,2,3]]}")),
        ("/api/v1/objects/batch", lambda: _repeat(b'{"objects": [', b"{},", 60 * MiB, b"{}]}")),
        ("/api/v1/objects", lambda: _repeat(b'{"features": [', b"[],", 60 * MiB, b"[]]}")),
    ],
    ids=["features", "points", "tiny-objects", "empty-lists"],
)
def test_a_60_mib_robot_body_is_refused_while_it_streams(
    svc: Service, path: str, chunks: Any
) -> None:
    """Finding 6: the 413 comes after a few MiB, before anything is parsed."""
    robot = svc.robot()
    out = _raw(svc, "POST", path, {**robot, **JSON}, chunks())
    assert out["status"] == 413, out
    assert b"the limit is" in out["body"]
    assert out["read"] < 8 * MiB, f"read {out['read'] / MiB:.1f} MiB before refusing"


def test_a_body_within_every_bound_is_still_taken(svc: Service) -> None:
    robot = svc.robot()
    rows = [[1.0 + i, 2.0, 3.0] for i in range(500)]
    body = json.dumps({"points": rows, "stream": "lidar", "source_ref": 'a,[{\\"]'}).encode()
    chunks = iter([body[i : i + 997] for i in range(0, len(body), 997)])
    done = _raw(svc, "POST", "/api/v1/objects", {**robot, **JSON}, chunks)
    # no feature worker in this test: a point cloud is accepted and queued, or refused
    # by the worker; what matters is that the scan let it through to the parser
    assert done["status"] != 413, done


def test_json_bounds_skip_strings_and_count_by_depth() -> None:
    b = JsonBounds((2, 2), max_values=100)
    b.feed(b'{"a": "[[[,,,\\"]]]", "b": [1, ')
    b.feed(b"2]}")
    with pytest.raises(PayloadTooLarge, match="more than 2"):
        JsonBounds((2, 2), 100).feed(b'{"a": [1, 2, 3]}')
    with pytest.raises(InvalidInputError, match="nested 3 deep"):
        JsonBounds((2, 2), 100).feed(b'{"a": [[1]]}')
    with pytest.raises(PayloadTooLarge, match="more than 5 values"):
        JsonBounds((10, 10), 5).feed(b"[[], [], [], [], []]")
    # An escaped backslash before a quote ends the string; one split across chunks too.
    b = JsonBounds((3,), 100)
    for piece in (b'["\\\\', b'", 1, 2]'):
        b.feed(piece)
    b = JsonBounds((3,), 100)
    b.feed(b'["\\\\')
    with pytest.raises(PayloadTooLarge):
        b.feed(b'", 1, 2, 3]')


def _random_json(rng: random.Random, depth: int = 0) -> Any:
    """A JSON value whose strings hold brackets, commas, quotes and backslashes."""
    roll = rng.random()
    if depth >= 4 or roll < 0.3:
        return rng.choice([0, -1.5, True, None, "", '"[', "\\", ',]}{"', 'a\\"b'])
    n = rng.randrange(0, 6)
    if roll < 0.65:
        return [_random_json(rng, depth + 1) for _ in range(n)]
    return {
        f"k{i}{rng.choice(['', '[', ',', chr(34)])}": _random_json(rng, depth + 1) for i in range(n)
    }


def _shape(
    value: Any, depth: int = 1, widest: dict[int, int] | None = None
) -> tuple[int, dict[int, int]]:
    """(values as JsonBounds counts them: containers + commas, widest container per depth)."""
    widest = {} if widest is None else widest
    if not isinstance(value, list | dict):
        return 0, widest
    items = list(value.values()) if isinstance(value, dict) else value
    widest[depth] = max(widest.get(depth, 0), len(items))
    count = 1 + max(0, len(items) - 1)
    for item in items:
        count += _shape(item, depth + 1, widest)[0]
    return count, widest


def test_json_bounds_are_exact_on_random_json_in_random_chunks() -> None:
    rng = random.Random(15)
    for _ in range(300):
        value = _random_json(rng)
        if not isinstance(value, list | dict):
            continue
        text = json.dumps(value).encode()
        values, widest = _shape(value)
        limits = [max(1, widest.get(k, 1)) for k in range(1, max(widest) + 1)]
        cuts = sorted(rng.sample(range(1, len(text)), min(5, len(text) - 1)))
        chunks = [text[i:j] for i, j in zip([0, *cuts], [*cuts, len(text)], strict=True)]

        exact = _fed(JsonBounds(limits, values), chunks)
        assert exact.values == values, text
        for k, limit in enumerate(limits, 1):
            if widest.get(k, 0) >= 2 and limit == widest[k]:
                tight = JsonBounds([*limits[: k - 1], limit - 1, *limits[k:]], values)
                with pytest.raises(PayloadTooLarge, match=f"more than {limit - 1} "):
                    _fed(tight, chunks)
        if len(limits) > 1:
            with pytest.raises(InvalidInputError, match="nested"):
                _fed(JsonBounds(limits[:-1], values), chunks)
        with pytest.raises(PayloadTooLarge, match=f"more than {values - 1} values"):
            _fed(JsonBounds(limits, values - 1), chunks)


def _fed(bounds: JsonBounds, chunks: list[bytes]) -> JsonBounds:
    for c in chunks:
        bounds.feed(c)
    return bounds


# ------------------------------------------------------------------ 2. control characters
def test_a_nul_in_any_robot_string_is_a_422_naming_it(svc: Service) -> None:
    """Finding 2: refused at the door; PostgreSQL would fail the whole group commit."""
    robot = svc.robot()
    for field in ("source_ref", "ground_truth"):
        for bad in ("\x00", "a\x01b", "x\x7f", "\x9f"):
            r = svc.client.post(
                "/api/v1/objects", json={"features": vec("A"), field: bad}, headers=robot
            )
            assert r.status_code == 422, r.text
            assert r.json()["detail"][0]["loc"] == [field]
            assert "control characters" in r.json()["detail"][0]["msg"]
    r = svc.client.post(
        "/api/v1/objects", json={"features": vec("A"), "source_ref": "é ok"}, headers=robot
    )
    assert r.status_code == 201, r.text


def test_a_nul_in_a_label_is_a_422(svc: Service) -> None:
    robot, sup = svc.robot(), svc.user("sup1")
    obj = svc.post_many(robot, "AA")[0]
    for path in (f"/api/v1/queries/{obj['query_id']}/answer", f"/api/v1/objects/{obj['id']}/label"):
        for bad in ("mug\x00", "mu\ng"):
            r = svc.client.post(path, json={"label": bad}, headers=sup)
            assert r.status_code == 422, r.text
            assert r.json()["detail"][0]["loc"] == ["body", "label"]
    assert svc.obj(sup, obj["id"])["label_source"] == "pending"


@pytest.mark.parametrize(
    "path",
    [
        "/api/v1/objects",
        "/api/v1/queries",
        "/api/v1/labels",
        "/api/v1/clusters",
    ],
)
def test_a_nul_in_a_stream_filter_is_a_422(svc: Service, path: str) -> None:
    sup = svc.user("sup1")
    r = svc.client.get(path, params={"stream": "a\x00b"}, headers=sup)
    assert r.status_code == 422, r.text
    assert r.json()["detail"][0]["loc"] == ["query", "stream"]


def test_a_nul_in_a_media_name_or_a_sign_in_is_a_422(svc: Service) -> None:
    sup = svc.user("sup1")
    r = svc.client.get("/api/v1/objects/1/media/rgb%00", headers=sup)
    assert r.status_code == 422, r.text
    assert r.json()["detail"][0]["loc"] == ["path", "name"]
    for form in (
        {"username": "sup1\x00", "password": PASSWORD},
        {"username": "sup1", "password": "a\x00"},
    ):
        r = svc.client.post("/api/v1/auth/token", data=form)
        assert r.status_code == 422, r.text
    r = svc.client.post("/login", data={"username": "sup1\x00", "password": PASSWORD})
    assert r.status_code == 422
    assert "user name" in r.text


def test_a_nul_in_the_socket_stream_is_refused(svc: Service) -> None:
    robot = svc.robot()
    with (
        pytest.raises(WebSocketDisconnect) as info,
        svc.client.websocket_connect("/api/v1/events?stream=a%00", headers=robot),
    ):
        pass  # pragma: no cover - refused before it is accepted
    assert info.value.code == 1008


# ------------------------------------------------------------------ 3, 4. sign-ins
@pytest.fixture
def slow_checks(monkeypatch: pytest.MonkeyPatch) -> threading.Event:
    """Password checks wait for the returned event (at most 10 s)."""
    release = threading.Event()
    real = security.verify_password

    def verify(stored: str, password: str) -> bool:
        release.wait(10)
        return real(stored, password)

    monkeypatch.setattr(auth_module, "verify_password", verify)
    return release


def test_password_checks_beyond_the_slots_are_a_fast_503(
    make_service: ServiceFactory, slow_checks: threading.Event
) -> None:
    """Finding 3: each check is 64 MiB; the next one waits for no memory, it is refused."""
    svc = make_service(sign_in_concurrency=2)
    svc.add_user("sup1")
    with ThreadPoolExecutor(2) as pool:
        busy = [pool.submit(svc.state.auth.login, f"n{i}", "x", "bearer") for i in range(2)]
        deadline = time.monotonic() + 5
        while svc.state.auth._checks._value and time.monotonic() < deadline:
            time.sleep(0.01)
        r = svc.client.post("/api/v1/auth/token", data={"username": "sup1", "password": PASSWORD})
        assert r.status_code == 503, r.text
        assert r.headers["retry-after"] == "1"
        slow_checks.set()
        for f in busy:
            with pytest.raises(AuthError):
                f.result()
    # A refused-for-load attempt is not counted against the name.
    assert (
        svc.client.post(
            "/api/v1/auth/token", data={"username": "sup1", "password": PASSWORD}
        ).status_code
        == 200
    )


def test_concurrent_wrong_passwords_cannot_outrun_the_throttle(
    make_service: ServiceFactory, slow_checks: threading.Event
) -> None:
    """Finding 4: the attempt is reserved before the hash, so 30 at once are not 30 checks."""
    svc = make_service(sign_in_concurrency=64, sign_in_failures=10)
    svc.add_user("sup1")
    auth = svc.state.auth
    with ThreadPoolExecutor(30) as pool:
        tries = [
            pool.submit(auth.login, "sup1", "wrong", "bearer", f"10.0.0.{i}") for i in range(30)
        ]
        time.sleep(0.3)
        slow_checks.set()
        errors = [f.exception() for f in tries]
    assert sum(isinstance(e, TooManyAttempts) for e in errors) == 20
    assert sum(type(e) is AuthError for e in errors) == 10


def test_one_address_is_throttled_across_names(make_service: ServiceFactory) -> None:
    svc = make_service(sign_in_failures_per_address=5)
    for i in range(5):
        r = svc.client.post("/api/v1/auth/token", data={"username": f"n{i}", "password": "x"})
        assert r.status_code == 401
    r = svc.client.post("/api/v1/auth/token", data={"username": "n9", "password": "x"})
    assert r.status_code == 429, r.text
    assert "address" in r.json()["detail"]


def test_a_throttled_refusal_waits_as_long_as_a_check(
    svc: Service, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Finding 11: a throttled name is not answered sooner than a checked one."""
    waits: list[float] = []

    async def sleep(s: float) -> None:
        waits.append(s)

    monkeypatch.setattr(auth_module, "_pause", sleep)
    svc.state.auth.throttle.limit = 1
    svc.client.post("/api/v1/auth/token", data={"username": "nobody", "password": "x"})
    svc.state.auth.check_s = 0.5
    r = svc.client.post("/api/v1/auth/token", data={"username": "nobody", "password": "x"})
    assert r.status_code == 429
    assert 0.45 < waits[-1] <= 0.5  # no check was made: it waits nearly all of one


def test_a_password_check_keeps_to_one_core() -> None:
    """Finding 3's 503s waited for the one admitted check: four Argon2 lanes took every
    core of the machine from the event loop. The real hasher (not the tests' fast one)."""
    made = security.hash_password("a long password")
    assert made.startswith("$argon2id$v=19$m=65536,t=3,p=1$")
    assert not security.needs_rehash(made)


def test_a_hash_of_other_parameters_is_replaced_at_sign_in(svc: Service) -> None:
    old = PasswordHasher(time_cost=1, memory_cost=64, parallelism=2).hash(PASSWORD)
    uid = svc.state.accounts.add_user("sup1", "supervisor", old)
    assert security.needs_rehash(old)
    svc.login("sup1")
    new = svc.state.accounts.user_by_name("sup1")["password_hash"]  # type: ignore[index]
    assert new != old
    assert not security.needs_rehash(new)
    assert svc.login("sup1")  # the same password, the new hash
    assert svc.state.accounts.user_by_name("sup1")["id"] == uid  # type: ignore[index]


# ------------------------------------------------------------------ 5. sockets
def _closed(ws: Any) -> WebSocketDisconnect:
    """The close that ends ``ws`` (events before it are skipped)."""
    while True:
        try:
            ws.receive_json()
        except WebSocketDisconnect as closed:
            return closed


def test_a_socket_closes_when_its_key_is_revoked(svc: Service) -> None:
    admin = svc.user("root", role="admin")
    _, key = svc.state.auth.add_key("arm")
    key_id = svc.state.accounts.key_by_hash(security.digest(key))["id"]  # type: ignore[index]
    with svc.client.websocket_connect("/api/v1/events", headers={"X-API-Key": key}) as ws:
        assert ws.receive_json()["type"] == "ready"
        assert svc.client.delete(f"/api/v1/keys/{key_id}", headers=admin).status_code == 204
        closed = _closed(ws)
    assert closed.code == 1008
    assert "revoked" in closed.reason


def test_a_socket_closes_when_its_user_is_disabled_or_signs_out(svc: Service) -> None:
    admin = svc.user("root", role="admin")
    uid = svc.add_user("sup1")
    sup = svc.login("sup1")
    with svc.client.websocket_connect("/api/v1/events", headers=sup) as ws:
        assert ws.receive_json()["type"] == "ready"
        assert svc.client.post(f"/api/v1/users/{uid}/disable", headers=admin).status_code == 204
        closed = _closed(ws)
    assert (closed.code, closed.reason) == (1008, "the account was disabled")
    assert svc.client.post(f"/api/v1/users/{uid}/enable", headers=admin).status_code == 204
    sup = svc.login("sup1")
    with svc.client.websocket_connect("/api/v1/events", headers=sup) as ws:
        assert ws.receive_json()["type"] == "ready"
        assert svc.client.delete("/api/v1/auth/token", headers=sup).status_code == 204
        closed = _closed(ws)
    assert (closed.code, closed.reason) == (1008, "signed out")


def test_a_socket_closes_when_its_token_expires(make_service: ServiceFactory) -> None:
    svc = make_service(ws_recheck_s=0.1)
    sup = svc.user("sup1")
    with svc.client.websocket_connect("/api/v1/events", headers=sup) as ws:
        assert ws.receive_json()["type"] == "ready"
        with svc.state.repo.engine.begin() as conn:
            conn.execute(update(tokens_t).values(expires_at=tokens_t.c.created_at))
        closed = _closed(ws)
    assert closed.code == 1008
    assert "expired" in closed.reason


def test_a_socket_closes_after_a_revocation_by_another_process(
    make_service: ServiceFactory,
) -> None:
    svc = make_service(ws_recheck_s=0.1)
    robot = svc.robot("arm")
    key_id = svc.state.accounts.list_keys()[0]["id"]
    with svc.client.websocket_connect("/api/v1/events", headers=robot) as ws:
        assert ws.receive_json()["type"] == "ready"
        assert svc.state.accounts.revoke_key(key_id)  # as `oscl keys revoke` would, no hub
        closed = _closed(ws)
    assert closed.code == 1008
    assert "revoked" in closed.reason


# ------------------------------------------------------------------ 7, 9. cross-site forms
NEIGHBOUR = {"Origin": "http://testserver:8081"}
EVIL = {"Origin": "https://evil.example"}


@pytest.mark.parametrize("headers", [EVIL, NEIGHBOUR, {"Sec-Fetch-Site": "cross-site"}])
def test_another_site_cannot_sign_a_browser_in(svc: Service, headers: dict[str, str]) -> None:
    """Finding 7: login CSRF (the victim would label as the attacker)."""
    svc.add_user("attacker")
    form = {"username": "attacker", "password": PASSWORD}
    r = svc.client.post("/login", data=form, headers=headers, follow_redirects=False)
    assert r.status_code == 403, r.text
    assert "set-cookie" not in r.headers
    r = svc.client.post("/api/v1/auth/session", data=form, headers=headers)
    assert r.status_code == 403, r.text
    assert "set-cookie" not in r.headers
    ours = {"Origin": "http://testserver", "Sec-Fetch-Site": "same-origin"}
    r = svc.client.post("/login", data=form, headers=ours, follow_redirects=False)
    assert r.status_code == 303
    assert "oscl_session" in r.headers["set-cookie"]


def _browser(svc: Service) -> str:
    svc.add_user("sup1")
    r = svc.client.post(
        "/login", data={"username": "sup1", "password": PASSWORD}, follow_redirects=False
    )
    assert r.status_code == 303
    return str(svc.client.cookies["oscl_csrf"])


@pytest.mark.parametrize("headers", [NEIGHBOUR, {"Sec-Fetch-Site": "same-site"}])
def test_a_neighbouring_port_cannot_sign_a_browser_out(
    svc: Service, headers: dict[str, str]
) -> None:
    """Finding 9: it can read the CSRF cookie, but its form is not from our pages."""
    csrf = _browser(svc)
    r = svc.client.post("/logout", data={"csrf": csrf}, headers=headers, follow_redirects=False)
    assert r.status_code == 403, r.text
    assert svc.client.get("/api/v1/auth/me").status_code == 200  # still signed in
    # Nor may it make any other cookie-authenticated unsafe request.
    r = svc.client.post("/api/v1/queries/next", headers={**headers, "X-CSRF-Token": csrf})
    assert r.status_code == 403, r.text
    r = svc.client.post(
        "/logout",
        data={"csrf": csrf},
        headers={"Sec-Fetch-Site": "same-origin"},
        follow_redirects=False,
    )
    assert r.status_code == 303
    assert svc.client.get("/api/v1/auth/me").status_code == 401


# ------------------------------------------------------------------ 8. pages
@pytest.mark.parametrize("page", ["200000000000000000", str(10**30)])
def test_a_huge_page_number_is_the_last_page_not_a_500(svc: Service, page: str) -> None:
    _browser(svc)
    r = svc.client.get("/clusters", params={"page": page})
    assert r.status_code == 200, r.text[:300]


# ------------------------------------------------------------------ 10. accounts
@pytest.mark.parametrize(
    ("password", "needle"),
    [
        (" " * 12, "whitespace"),
        ("a" * 12, "repeated"),
        ("elevenchars", "at least 12"),
        ("newbie-newbie", None),
        ("NEWBIE", "at least 12"),
    ],
)
def test_the_password_policy(svc: Service, password: str, needle: str | None) -> None:
    admin = svc.user("root", role="admin")
    body = {"name": "newbie", "role": "supervisor", "password": password}
    r = svc.client.post("/api/v1/users", json=body, headers=admin)
    if needle is None:
        assert r.status_code == 201, r.text
        return
    assert r.status_code == 422, r.text
    assert r.json()["detail"][0]["loc"] == ["body", "password"]
    assert needle in json.dumps(r.json()["detail"])


@pytest.mark.parametrize(
    ("password", "needle"),
    [
        ("password1", "at least 12"),
        (" " * 14, "whitespace"),
        ("x" * 14, "repeated"),
        ("Carol-Account", "name"),
        ("a long pass\x07word", "control"),
    ],
)
def test_the_service_layer_holds_every_new_password_to_the_policy(
    svc: Service, password: str, needle: str
) -> None:
    # Whoever calls it (the API, the CLI, a script): the same policy, nothing stored.
    with pytest.raises(InvalidInputError, match=needle):
        svc.state.auth.add_user("carol-account", "supervisor", password)
    assert svc.state.accounts.user_by_name("carol-account") is None


def test_only_the_dev_account_is_outside_the_password_policy(
    make_service: ServiceFactory,
) -> None:
    svc = make_service(dev=True)
    r = svc.client.post("/api/v1/auth/token", data={"username": DEV_USER, "password": DEV_PASSWORD})
    assert r.status_code == 200, r.text
    assert len(DEV_PASSWORD) < 12


def test_an_admin_cannot_disable_themself_nor_the_last_admin(svc: Service) -> None:
    root = svc.add_user("root", role="admin")
    admin = svc.login("root")
    r = svc.client.post(f"/api/v1/users/{root}/disable", headers=admin)
    assert r.status_code == 409
    assert "your own" in r.json()["detail"]
    with pytest.raises(Exception, match="last enabled admin"):
        svc.state.accounts.set_user_disabled(root, True)
    other = svc.add_user("second", role="admin")
    assert svc.client.post(f"/api/v1/users/{other}/disable", headers=admin).status_code == 204
    assert svc.client.get("/api/v1/auth/me", headers=admin).status_code == 200


def test_the_cli_disables_and_enables_accounts(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    data = str(tmp_path)
    for name, role in (("root", "admin"), ("bob", "supervisor")):
        monkeypatch.setattr("sys.stdin", io.StringIO("a long password\n"))
        assert (
            main(["users", "add", name, "--role", role, "--password-stdin", "--data-dir", data])
            == 0
        )
    assert main(["users", "disable", "root", "--data-dir", data]) == 1
    assert "last enabled admin" in capsys.readouterr().err
    assert main(["users", "disable", "bob", "--data-dir", data]) == 0
    assert main(["users", "list", "--data-dir", data]) == 0
    assert "bob\tsupervisor\tdisabled" in capsys.readouterr().out
    assert main(["users", "enable", "bob", "--data-dir", data]) == 0
    assert main(["users", "list", "--data-dir", data]) == 0
    assert "bob\tsupervisor\tactive" in capsys.readouterr().out
    assert main(["users", "enable", "nobody", "--data-dir", data]) == 1
    monkeypatch.setattr("sys.stdin", io.StringIO(" " * 14 + "\n"))
    assert main(["users", "add", "eve", "--password-stdin", "--data-dir", data]) == 2
    assert "whitespace" in capsys.readouterr().err


# ------------------------------------------------------------------ 11. proxies, redirects
def test_cookies_are_secure_behind_a_trusted_proxy_only(make_service: ServiceFactory) -> None:
    form = {"username": "sup1", "password": PASSWORD}
    tls = {"X-Forwarded-Proto": "https", "X-Forwarded-For": "203.0.113.9"}
    trusting = make_service(trusted_proxies="testclient")
    trusting.add_user("sup1")
    r = trusting.client.post("/api/v1/auth/session", data=form, headers=tls)
    assert r.status_code == 200
    assert all("secure" in c.lower() for c in r.headers.get_list("set-cookie"))
    plain = make_service()
    plain.add_user("sup1")
    r = plain.client.post("/api/v1/auth/session", data=form, headers=tls)
    assert r.status_code == 200
    assert not any("secure" in c.lower() for c in r.headers.get_list("set-cookie"))


def test_a_trusted_proxy_names_the_client_for_the_throttle(make_service: ServiceFactory) -> None:
    svc = make_service(trusted_proxies="testclient", sign_in_failures_per_address=1)
    fail = {"username": "nobody", "password": "x"}
    a, b = {"X-Forwarded-For": "203.0.113.1"}, {"X-Forwarded-For": "203.0.113.2"}
    assert svc.client.post("/api/v1/auth/token", data=fail, headers=a).status_code == 401
    assert svc.client.post("/api/v1/auth/token", data=fail, headers=a).status_code == 429
    assert svc.client.post("/api/v1/auth/token", data=fail, headers=b).status_code == 401


def test_a_slash_redirect_does_not_name_the_host_header(svc: Service) -> None:
    r = svc.client.get(
        "/api/v1/objects/?after=3", headers={"Host": "evil.example"}, follow_redirects=False
    )
    assert r.status_code == 307
    assert r.headers["location"] == "/api/v1/objects?after=3"
    assert svc.client.get("/nothing-here/", follow_redirects=False).status_code == 404


def test_settings_default_to_no_trusted_proxy(tmp_path: Path) -> None:
    s = make_settings(tmp_path)
    assert s.proxies == []
    assert s.small_body_bytes < s.max_body_bytes

"""``oscl users`` and ``oscl keys``: accounts and robot keys written straight into the store."""

from __future__ import annotations

import io
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient

from app.cli import main
from app.main import create_app
from tests.app.conftest import make_settings, vec
from tests.support.live import REPO, free_port

PASSWORD = "a long password"  # the CLI holds new accounts to the password policy


@pytest.fixture
def data_dir(tmp_path: Path, clean_env: None, fast_passwords: None) -> Path:
    return tmp_path / "store"


def _client(data_dir: Path) -> TestClient:
    return TestClient(create_app(make_settings(data_dir)))


@pytest.fixture
def stdin(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("sys.stdin", io.StringIO(f"{PASSWORD}\n"))


def _users_add(data_dir: Path, name: str, *extra: str) -> int:
    return main(["users", "add", name, *extra, "--data-dir", str(data_dir)])


def test_users_add_creates_an_account_that_signs_in(
    data_dir: Path, stdin: None, capsys: pytest.CaptureFixture[str]
) -> None:
    assert _users_add(data_dir, "bob", "--role", "supervisor", "--password-stdin") == 0
    out = capsys.readouterr().out
    assert "user bob (supervisor) created" in out
    assert PASSWORD not in out
    with _client(data_dir) as client:
        r = client.post("/api/v1/auth/token", data={"username": "bob", "password": PASSWORD})
        assert r.status_code == 200
        token = r.json()["access_token"]
        me = client.get("/api/v1/auth/me", headers={"Authorization": f"Bearer {token}"}).json()
        assert (me["name"], me["role"]) == ("bob", "supervisor")
        r = client.post("/api/v1/auth/token", data={"username": "bob", "password": "wrong one"})
        assert r.status_code == 401


def test_users_add_reads_a_password_with_crlf(
    data_dir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr("sys.stdin", io.StringIO(f"{PASSWORD}\r\n"))
    assert _users_add(data_dir, "ann", "--role", "admin", "--password-stdin") == 0
    with _client(data_dir) as client:
        r = client.post("/api/v1/auth/token", data={"username": "ann", "password": PASSWORD})
        assert r.status_code == 200


def test_users_add_needs_password_stdin(data_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert _users_add(data_dir, "bob") == 2
    assert "--password-stdin" in capsys.readouterr().err
    with _client(data_dir) as client:
        assert client.app.state.oscl.accounts.list_users() == []  # type: ignore[attr-defined]


def test_users_add_refuses_a_short_password(
    data_dir: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr("sys.stdin", io.StringIO("short\n"))
    assert _users_add(data_dir, "bob", "--password-stdin") == 2
    assert "at least 12 characters" in capsys.readouterr().err


def test_a_duplicate_user_is_refused(
    data_dir: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr("sys.stdin", io.StringIO(f"{PASSWORD}\n"))
    assert _users_add(data_dir, "bob", "--password-stdin") == 0
    monkeypatch.setattr("sys.stdin", io.StringIO("another password\n"))
    capsys.readouterr()
    assert _users_add(data_dir, "bob", "--role", "admin", "--password-stdin") == 1
    err = capsys.readouterr().err
    assert "a user named 'bob' already exists" in err
    assert "Traceback" not in err
    # The first account is untouched.
    with _client(data_dir) as client:
        r = client.post("/api/v1/auth/token", data={"username": "bob", "password": PASSWORD})
        assert r.status_code == 200


def test_a_bad_role_is_a_usage_error(data_dir: Path, stdin: None) -> None:
    with pytest.raises(SystemExit) as info:
        _users_add(data_dir, "bob", "--role", "robot", "--password-stdin")
    assert info.value.code == 2


def test_users_list_shows_accounts(
    data_dir: Path, stdin: None, capsys: pytest.CaptureFixture[str]
) -> None:
    _users_add(data_dir, "bob", "--password-stdin")
    capsys.readouterr()
    assert main(["users", "list", "--data-dir", str(data_dir)]) == 0
    assert capsys.readouterr().out.split() == ["1", "bob", "supervisor", "active"]


def _keys_add(data_dir: Path, name: str, capsys: pytest.CaptureFixture[str]) -> str:
    capsys.readouterr()
    assert main(["keys", "add", name, "--data-dir", str(data_dir)]) == 0
    captured = capsys.readouterr()
    assert "shown only now" in captured.err
    [key] = captured.out.split()
    return key


def test_keys_add_prints_a_key_that_authenticates(
    data_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    key = _keys_add(data_dir, "arm-1", capsys)
    assert key.startswith("oscl_")
    with _client(data_dir) as client:
        r = client.post("/api/v1/objects", json={"features": vec("A")}, headers={"X-API-Key": key})
        assert r.status_code == 201
        me = client.get("/api/v1/auth/me", headers={"X-API-Key": key}).json()
        assert (me["name"], me["role"]) == ("arm-1", "robot")
    assert main(["keys", "list", "--data-dir", str(data_dir)]) == 0
    listed = capsys.readouterr().out
    assert "arm-1" in listed
    assert "active" in listed
    assert key not in listed
    assert key[:10] in listed


def test_keys_revoke(data_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    keep = _keys_add(data_dir, "keep", capsys)
    gone = _keys_add(data_dir, "gone", capsys)
    assert main(["keys", "revoke", "2", "--data-dir", str(data_dir)]) == 0
    assert "key 2 revoked" in capsys.readouterr().out
    with _client(data_dir) as client:
        assert client.get("/api/v1/stats", headers={"X-API-Key": gone}).status_code == 401
        assert client.get("/api/v1/stats", headers={"X-API-Key": keep}).status_code == 200
    assert main(["keys", "revoke", "2", "--data-dir", str(data_dir)]) == 1
    assert "no active key 2" in capsys.readouterr().err
    assert main(["keys", "revoke", "99", "--data-dir", str(data_dir)]) == 1
    main(["keys", "list", "--data-dir", str(data_dir)])
    rows = [line.split("\t") for line in capsys.readouterr().out.splitlines()]
    assert [(r[1], r[3]) for r in rows] == [("keep", "active"), ("gone", "revoked")]


def test_a_key_revoked_by_the_cli_is_refused_by_a_running_server(
    data_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``oscl keys revoke`` works on the store while ``oscl serve`` runs."""
    key = _keys_add(data_dir, "arm", capsys)
    with _client(data_dir) as client:
        headers = {"X-API-Key": key}
        assert client.get("/api/v1/stats", headers=headers).status_code == 200
        assert main(["keys", "revoke", "1", "--data-dir", str(data_dir)]) == 0
        auth = client.app.state.oscl.auth  # type: ignore[attr-defined]
        # Another process's revocation reaches this one within the key cache's lifetime.
        auth.KEY_CACHE_S = 0.0
        assert client.get("/api/v1/stats", headers=headers).status_code == 401


def test_the_data_dir_comes_from_the_environment(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    clean_env: None,
    fast_passwords: None,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.setenv("OSCL_DATA_DIR", str(tmp_path / "from-env"))
    assert main(["keys", "add", "arm"]) == 0
    assert (tmp_path / "from-env" / "oscl.db").exists()


def _serve(data_dir: Path, port: int) -> subprocess.Popen[str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("OSCL_")}
    env |= {"OSCL_LOG_FORMAT": "text", "OSCL_LOG_LEVEL": "WARNING"}
    cmd = [sys.executable, "-m", "app.cli", "serve", "--port", str(port)]
    return subprocess.Popen(
        [*cmd, "--data-dir", str(data_dir)],
        cwd=REPO,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )


def test_serve_on_a_busy_port_says_so_before_touching_the_store(tmp_path: Path) -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        proc = _serve(tmp_path / "store", port)
        _, err = proc.communicate(timeout=120)
    assert proc.returncode == 1
    assert err == f"oscl: error: cannot serve: 127.0.0.1:{port} is in use\n"
    assert not (tmp_path / "store").exists(), "nothing was created, migrated or loaded"


def test_sigterm_stops_the_server_with_a_line_that_says_so(tmp_path: Path) -> None:
    port = free_port()
    proc = _serve(tmp_path / "store", port)
    try:
        deadline = time.monotonic() + 90
        while True:
            assert proc.poll() is None, proc.communicate()[1]
            try:
                if httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < deadline, "the server did not start"
            time.sleep(0.2)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    lines = err.splitlines()
    assert lines[0].startswith(f"oscl serving on http://127.0.0.1:{port} ")
    assert lines[-2:] == ["oscl: SIGTERM received, shutting down", "oscl: stopped"]

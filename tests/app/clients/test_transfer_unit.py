"""``app.transfer``'s HTTP client (``oscl export`` / ``oscl import``) against an in-memory
server: ``httpx.MockTransport`` plays the server's side, so no server runs here."""

from __future__ import annotations

from pathlib import Path

import httpx
import pytest

from app.transfer import TransferError, export_labels, import_labels, sign_in

URL = "http://oscl.test"
AUTH = {"Authorization": "Bearer t"}


def test_sign_in_gives_a_bearer_header_or_names_the_refusal() -> None:
    def server(request: httpx.Request) -> httpx.Response:
        assert request.url.path == "/api/v1/auth/token"
        form = dict(x.split("=") for x in request.content.decode().split("&"))
        if form["password"] == "right":
            return httpx.Response(200, json={"access_token": "tok"})
        return httpx.Response(401, json={"detail": "wrong user name or password"})

    mock = httpx.MockTransport(server)
    assert sign_in(URL, "alice", "right", transport=mock) == {"Authorization": "Bearer tok"}
    with pytest.raises(TransferError, match=r"sign-in refused \(401\): wrong user name"):
        sign_in(URL, "alice", "wrong", transport=mock)


def test_an_import_posts_the_file_as_it_is_and_lists_refused_rows() -> None:
    seen: list[httpx.Request] = []

    def server(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        if request.url.params["partial"] == "false":
            errors = [{"row": i, "problem": "no such object"} for i in range(2, 25)]
            return httpx.Response(422, json={"detail": "23 bad rows", "errors": errors})
        return httpx.Response(200, json={"human": 1, "changed": 3, "refused": 0, "errors": []})

    mock = httpx.MockTransport(server)
    body = b'{"object_id": 1, "label": "mug"}\n'
    got = import_labels(URL, "s", AUTH, body, jsonl=True, partial=True, transport=mock)
    assert got == {"human": 1, "changed": 3, "refused": 0, "errors": []}
    r = seen[0]
    assert r.url.path == "/api/v1/streams/s/labels:import"
    assert (r.url.params["kind"], r.headers["content-type"]) == ("human", "application/x-ndjson")
    assert (r.content, r.headers["authorization"]) == (body, "Bearer t")
    with pytest.raises(TransferError) as refused:
        import_labels(URL, "s", AUTH, b"object_id,label\n", jsonl=False, transport=mock)
    said = str(refused.value)
    assert said.startswith("422: 23 bad rows\n  row 2: no such object")
    assert "row 21:" in said
    assert "row 22:" not in said
    assert said.endswith("… 3 more")
    assert seen[1].headers["content-type"] == "text/csv"


def test_an_export_streams_to_a_file_or_one_kitti_file_per_frame(tmp_path: Path) -> None:
    lines = "0 3 Car 0 0 0 x\n0 4 Van 0 0 0 y\n-1 5 Car 0 0 0 z\n2 3 Car 0 0 0 w\n"

    def server(request: httpx.Request) -> httpx.Response:
        if request.url.params["format"] == "jsonl":
            return httpx.Response(404, json={"detail": "no stream 'x'"})
        return httpx.Response(200, text=lines)

    mock = httpx.MockTransport(server)
    out = tmp_path / "labels.txt"
    done = export_labels(URL, "s", AUTH, format="kitti", out=out, transport=mock)
    assert (done.bytes, done.files, out.read_text()) == (len(lines), None, lines)
    folder = tmp_path / "label_2"
    done = export_labels(URL, "s", AUTH, format="kitti", out=folder, to_folder=True, transport=mock)
    assert (done.files, done.without_frame) == (2, 1)
    assert (folder / "000000.txt").read_text() == "Car 0 0 0 x\nVan 0 0 0 y\n"
    assert (folder / "000002.txt").read_text() == "Car 0 0 0 w\n"
    with pytest.raises(TransferError, match="404: no stream 'x'"):
        export_labels(URL, "x", AUTH, format="jsonl", out=out, transport=mock)


def test_an_unreachable_server_is_named() -> None:
    def down(request: httpx.Request) -> httpx.Response:
        raise httpx.ConnectError("connection refused", request=request)

    mock = httpx.MockTransport(down)
    with pytest.raises(TransferError, match=f"cannot reach {URL}: connection refused"):
        import_labels(URL, "s", AUTH, b"", jsonl=False, transport=mock)
    with pytest.raises(TransferError, match="cannot reach"):
        export_labels(URL, "s", AUTH, transport=mock)

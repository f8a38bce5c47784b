"""Labels out of one live server and into another, with ``oscl export`` and ``oscl import``.

Server A gets a stream and a supervisor who answers every query (and corrects one
satellite); ``oscl export`` writes its labels to a CSV. Server B, fresh, gets the same
objects in the same order; ``oscl import`` of that very file must reproduce every
label and its source there, push the changes as ``labels.changed`` and answer B's
queries in the importer's name.
"""

from __future__ import annotations

import csv
import io
import json
import os
import subprocess
import sys
from pathlib import Path

from tests.support.api import (
    all_objects,
    answer_all,
    clustered,
    credentials,
    ok,
    post_all,
    with_refs,
)

from .conftest import PASSWORD, REPO, Live


def _oscl(*args: str, stdin: str | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "app.cli", *args],
        cwd=REPO,
        env={k: v for k, v in os.environ.items() if not k.startswith("OSCL_")},
        input=stdin,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )


def test_export_then_import_into_a_fresh_server_reproduces_the_labels(
    live: Live, tmp_path: Path
) -> None:
    # A on the test's backend; B, fresh, on SQLite (a backend's database is one per
    # test): on PostgreSQL the labels travel from one kind of store to the other.
    a, b = live.server("a", omega="3"), live.server("b", sqlite=True, omega="3")
    keys = [credentials(a), credentials(b)]
    a.start()
    b.start()
    items = with_refs(clustered(150, seed=5), "obj")
    post_all(a, keys[0], items)
    sup_a = a.supervisor("sup")
    assert answer_all(sup_a)
    # A correction of one satellite: a human label that is not a center's answer.
    sat = next(o for o in all_objects(sup_a) if o["role"] == "satellite")
    ok(sup_a.post(f"/api/v1/objects/{sat['id']}/label", json={"label": "corrected"}))

    out = tmp_path / "a.csv"
    done = _oscl(
        "export", "--url", a.url, "--stream", "default", "--out", str(out),
        "--token", a.token("sup"),
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    rows = list(csv.DictReader(io.StringIO(out.read_text())))
    assert len(rows) == len(items)
    assert {r["source"] for r in rows} >= {"human", "propagated"}

    post_all(b, keys[1], items)
    before = {o["source_ref"]: o for o in all_objects(b.supervisor("sup"))}
    assert {o["label_source"] for o in before.values()} == {"pending"}
    with b.events(keys[1]) as reader:
        done = _oscl(
            "import", str(out), "--url", b.url, "--stream", "default",
            "--user", "sup", "--password-stdin",
            stdin=PASSWORD + "\n",
        )  # fmt: skip
        assert done.returncode == 0, done.stderr
        humans = sum(r["source"] == "human" for r in rows)
        assert f"{humans} labels applied" in done.stdout, done.stdout
        changed = reader.wait_for(
            lambda ev: (
                sum(len(e["data"]["changes"]) for e in ev if e["type"] == "labels.changed")
                >= len(items)
            )
        )
    assert {e["data"]["cause"] for e in changed if e["type"] == "labels.changed"} == {"relabel"}

    sup_b = b.supervisor("sup")
    want = {o["source_ref"]: o for o in all_objects(sup_a)}
    got = {o["source_ref"]: o for o in all_objects(sup_b)}
    assert want.keys() == got.keys()
    differ = [
        (ref, (w["label"], w["label_source"]), (got[ref]["label"], got[ref]["label_source"]))
        for ref, w in want.items()
        if (w["label"], w["label_source"]) != (got[ref]["label"], got[ref]["label_source"])
    ]
    assert differ == []
    assert ok(sup_b.get("/api/v1/queries", params={"status": "pending"}))["total"] == 0
    answered = ok(sup_b.get("/api/v1/queries", params={"status": "answered"}))["data"]
    assert answered
    assert {q["answered_by"] for q in answered} == {"sup"}

    # Its own export now says the same, row for row, but for the times.
    done = _oscl(
        "export", "--url", b.url, "--stream", "default", "--format", "jsonl",
        "--token", b.token("sup"),
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    again = {r["source_ref"]: r for r in map(json.loads, done.stdout.splitlines())}
    for r in rows:
        o = again[r["source_ref"]]
        assert ((o["label"] or ""), o["source"], o["labelled_by"] or "") == (
            r["label"],
            r["source"],
            r["labelled_by"],
        )


def test_the_cli_names_a_refused_import_and_changes_nothing(live: Live, tmp_path: Path) -> None:
    server = live.server(omega="3", sqlite=True)
    key = credentials(server)
    server.start()
    post_all(server, key, with_refs(clustered(10, seed=1), "x"))
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"source_ref": "x-1", "label": "mug"}\n{"source_ref": "x-99", "label": "a"}\n')
    token = server.token("sup")
    args = ("import", str(bad), "--url", server.url, "--stream", "default", "--token", token)
    done = _oscl(*args)
    assert done.returncode == 1
    assert "row 2: no object with source_ref 'x-99'" in done.stderr
    sup = server.supervisor("sup")
    assert {o["label_source"] for o in all_objects(sup)} == {"pending"}
    done = _oscl(*args, "--partial")
    assert done.returncode == 0, done.stderr
    assert "1 labels applied" in done.stdout
    assert "1 refused" in done.stdout
    # No credentials, a dead server: one line each, no traceback.
    done = _oscl("export", "--url", server.url, "--stream", "default")
    assert done.returncode == 2
    assert "no credentials" in done.stderr
    server.stop()
    done = _oscl("export", "--url", server.url, "--stream", "default", "--token", token)
    assert done.returncode == 1
    assert "cannot reach" in done.stderr

"""The default learner's neighbour lists in the store (``object_neighbours``, migration 0007).

The writer stores each object's k nearest answers with the commit that moved them;
a load reads them back instead of recomputing each from every answer. Checked on a
real SQLite file (and PostgreSQL, which has its own upsert): the stored rows equal the
learner's lists bit for bit after answers, corrections and undos; a reloaded writer
recomputes nothing; a store without the rows (written before the migration) loads
exactly and gets them with its next change; a failed commit leaves rows and memory
equal; a 0006 store with an active stream migrates and the service starts on it.
"""

from __future__ import annotations

import sqlite3
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from alembic import command
from alembic.config import Config
from fastapi.testclient import TestClient
from sqlalchemy import Engine, inspect, text
from sqlalchemy.exc import OperationalError

from app.db.accounts import Accounts
from app.db.engine import MIGRATIONS, make_engine
from app.db.repository import Repository, WriteSet
from app.errors import Unavailable
from app.main import create_app
from app.services.writer import NewObject, Writer
from oscl_core.session import StreamSession
from tests.app.conftest import make_settings, writer_opener
from tests.support.postgres import PG_SERVER_URL, postgres_database, require_postgres

D = 8
STREAM = "s"
WAIT_S = 30.0
Opener = Callable[..., tuple[Writer, "FailingRepository"]]


class FailingRepository(Repository):
    """A store whose next ``fail_next`` commits fail as a disk error would."""

    def __init__(self, engine: Engine) -> None:
        super().__init__(engine)
        self.fail_next = 0

    def write(self, ws: WriteSet) -> None:
        if self.fail_next:
            self.fail_next -= 1
            raise OperationalError("INSERT", {}, sqlite3.OperationalError("disk I/O error"))
        super().write(ws)


@pytest.fixture
def open_writer(tmp_path: Path, clean_env: None) -> Iterator[Opener]:
    settings = make_settings(tmp_path, learner="active", budget=0.25, omega=4, tau=0.05)
    with writer_opener(settings, FailingRepository) as open_:
        yield open_


def _vectors(n: int, seed: int) -> list[np.ndarray]:
    means = np.random.default_rng(7).normal(0.0, 3.0, (5, D))
    rng = np.random.default_rng(seed)
    return [(means[rng.integers(5)] + rng.normal(0.0, 0.5, D)).astype(np.float32) for _ in range(n)]


def _insert(w: Writer, *xs: np.ndarray) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = w.insert([NewObject(stream=STREAM, vector=x) for x in xs]).result(
        WAIT_S
    )
    return out


def _snap(w: Writer) -> dict[str, Any]:
    """The in-memory graph, stored δ as exact bit patterns (NaN, a center's, compares)."""
    snap = w.snapshot(STREAM)
    return {**snap, "stored": [float(d).hex() for d in snap["stored"]]}


def _session(w: Writer) -> StreamSession:
    return w.sessions.by_name[STREAM]


def _memory(w: Writer) -> dict[int, tuple[list[int], list[str]]]:
    """The learner's lists by object id: answer object ids, distances as exact hex."""
    st = _session(w)
    assert st.active is not None
    idx, dist = st.active.neighbour_lists(range(len(st.ids)))
    return {
        st.ids[v]: ([st.ids[a] if a >= 0 else -1 for a in row], [float(x).hex() for x in d])
        for v, (row, d) in enumerate(zip(idx.tolist(), dist.tolist(), strict=True))
    }


def _queue(w: Writer) -> list[tuple[int, int, float]]:
    """Each object's asked object in the queue (object ids) and its question's value."""
    st = _session(w)
    assert st.active is not None
    lr = st.active
    return [
        (st.ids[v], -1 if lr.represented_by(v) < 0 else st.ids[lr.represented_by(v)], lr.value(v))
        for v in range(len(st.ids))
    ]


def _stored(repo: Repository) -> dict[int, tuple[list[int], list[str]]]:
    with repo.engine.connect() as conn:
        rows = conn.execute(
            text("SELECT object_id, answer_ids, distances FROM object_neighbours")
        ).all()
    return {
        int(oid): (
            np.frombuffer(a, dtype="<i8").tolist(),
            [float(x).hex() for x in np.frombuffer(d, dtype="<f8")],
        )
        for oid, a, d in rows
    }


def _supervise(w: Writer, repo: Repository) -> None:
    """Answers, a correction anywhere, a relabel and an undo on the filled stream."""
    user = Accounts(repo.engine).add_user("sup", "supervisor", "not-a-real-hash")
    snap = w.snapshot(STREAM)
    open_q = list(snap["open"].items())  # (object id, query id)
    assert len(open_q) >= 5
    for (_, qid), label in zip(open_q[:4], ("mug", "cup", "bowl", "mug"), strict=True):
        w.answer(qid, label, user).result(WAIT_S)
    human = set(w.snapshot(STREAM)["human"])
    other = next(oid for oid in snap["ids"] if oid not in human)
    w.set_label(other, "spoon", user).result(WAIT_S)  # a correction of an object never asked
    w.set_label(open_q[1][0], "plate", user).result(WAIT_S)  # a relabel: no list moves
    w.set_label(open_q[0][0], None, user).result(WAIT_S)  # an undo: its lists are recomputed


def _fill(w: Writer, repo: Repository, n: int = 60) -> None:
    xs = _vectors(n, seed=3)
    for i in range(0, n - 20, 4):
        _insert(w, *xs[i : i + 4])
    _supervise(w, repo)
    for x in xs[n - 20 :]:
        _insert(w, x)


def test_every_list_is_stored_bit_for_bit_and_a_reload_recomputes_none(
    tmp_path: Path, open_writer: Opener
) -> None:
    w, repo = open_writer(tmp_path / "a.db")
    _fill(w, repo)
    assert _stored(repo) == _memory(w)
    assert len(_stored(repo)) == 60
    w.stop()
    back, _ = open_writer(tmp_path / "a.db", start=False)
    assert _snap(back) == _snap(w)
    assert _memory(back) == _memory(w)
    assert _queue(back) == _queue(w)  # the queue's weights come back from the objects
    assert any(rep >= 0 for _, rep, _ in _queue(w))
    st = _session(back)
    assert st.active is not None
    assert st.active.take_moved().size == 0  # every list was read, none recomputed


@pytest.mark.parametrize("lost", ["all", "some"])
def test_rows_the_store_lacks_are_recomputed_exactly_and_written_with_the_next_change(
    tmp_path: Path, open_writer: Opener, lost: str
) -> None:
    """``all``: a stream stored before migration 0007; ``some``: rows gone missing."""
    w, repo = open_writer(tmp_path / "a.db")
    _fill(w, repo)
    w.stop()
    where = "" if lost == "all" else " WHERE object_id % 3 = 0"
    with repo.engine.begin() as conn:
        conn.execute(text(f"DELETE FROM object_neighbours{where}"))
    assert len(_stored(repo)) < 60
    back, repo2 = open_writer(tmp_path / "a.db")
    assert _snap(back) == _snap(w)
    assert _memory(back) == _memory(w)
    _insert(back, _vectors(1, seed=11)[0])
    assert _stored(repo2) == _memory(back)
    assert len(_stored(repo2)) == 61


def test_a_failed_commit_leaves_the_stored_lists_equal_to_memory(
    tmp_path: Path, open_writer: Opener
) -> None:
    w, repo = open_writer(tmp_path / "a.db")
    _fill(w, repo)
    before = _stored(repo)
    qid = next(iter(w.snapshot(STREAM)["open"].values()))
    user = Accounts(repo.engine).add_user("sup2", "supervisor", "not-a-real-hash")
    repo.fail_next = 1
    with pytest.raises(Unavailable):
        w.answer(qid, "knife", user).result(WAIT_S)
    assert _stored(repo) == before == _memory(w)  # memory reloaded from the store
    w.answer(qid, "knife", user).result(WAIT_S)
    after = _stored(repo)
    assert after == _memory(w)
    assert after != before


def test_on_postgresql_the_lists_are_upserted_and_read_back(tmp_path: Path) -> None:
    require_postgres()
    settings = make_settings(tmp_path, learner="active", budget=0.25, omega=4, tau=0.05)
    with postgres_database("oscl_nb") as name, writer_opener(settings) as open_:
        url = PG_SERVER_URL.format(db=name)
        w, repo = open_(url)
        _fill(w, repo)
        assert _stored(repo) == _memory(w)
        w.stop()
        back, _ = open_(url, start=False)
        assert _memory(back) == _memory(w)
        assert _queue(back) == _queue(w)
        st = _session(back)
        assert st.active is not None
        assert st.active.take_moved().size == 0


def test_a_0006_store_with_an_active_stream_migrates_and_the_service_starts_on_it(
    tmp_path: Path, open_writer: Opener, fast_passwords: None
) -> None:
    settings = make_settings(tmp_path / "svc", learner="active", budget=0.25, omega=4, tau=0.05)
    db = Path(settings.url.removeprefix("sqlite:///"))
    w, repo = open_writer(db)
    _fill(w, repo)
    w.stop()
    snap, lists = _snap(w), _memory(w)
    repo.engine.dispose()
    # The store as revision 0006 left it: no object_neighbours.
    engine = make_engine(settings.url, sqlite_synchronous="NORMAL")
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    with engine.begin() as conn:
        cfg.attributes["connection"] = conn
        command.downgrade(cfg, "0006")
    assert "object_neighbours" not in inspect(engine).get_table_names()
    engine.dispose()
    with TestClient(create_app(settings)) as client:
        writer = client.app.state.oscl.writer  # type: ignore[attr-defined]
        assert _snap(writer) == snap
        assert _memory(writer) == lists
        _, key = client.app.state.oscl.auth.add_key("robot")  # type: ignore[attr-defined]
        x = _vectors(1, seed=12)[0]
        r = client.post(
            "/api/v1/objects",
            json={"stream": STREAM, "features": [float(v) for v in x]},
            headers={"X-API-Key": key},
        )
        assert r.status_code == 201, r.text
        stored = _stored(Repository(writer.repo.engine))
        assert stored == _memory(writer)
        assert len(stored) == 61

"""One writer per store, provably (``app.db.ownership``), and recovery by the batch's marker.

In process, on real SQLite files: a second owner of a store is refused; a writer whose
epoch another process took over commits nothing more (503, ``/healthz`` down); a
commit reported failed is acknowledged only if its own marker is stored, whatever the
counts say. The live suite (``tests/integration/test_ownership.py``) starts two real
``oscl serve`` processes on one store.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from psycopg import errors as pg_errors
from sqlalchemy import Engine, Table, func, insert, select
from sqlalchemy.exc import OperationalError

from app.db.engine import make_engine, migrate
from app.db.models import Event, Object, WriterLease
from app.db.ownership import Ownership
from app.db.repository import Repository, WriteSet
from app.errors import NotOwner, Unavailable
from app.services.writer import NewObject, Writer
from tests.app.conftest import ServiceFactory, make_settings, vec, writer_opener
from tests.support.live import free_port

D = 8
WAIT_S = 30.0
OBJECTS = "/api/v1/objects"
events_t: Table = Event.__table__  # type: ignore[assignment]


def _count(engine: Engine, model: Any) -> int:
    with engine.connect() as conn:
        return int(conn.execute(select(func.count()).select_from(model)).scalar_one())


# ---------------------------------------------------------------- the lock
def test_a_second_owner_of_an_sqlite_store_is_refused_until_the_first_lets_go(
    tmp_path: Path,
) -> None:
    url = f"sqlite:///{tmp_path / 'oscl.db'}"
    with Ownership(url, owner="the first") as first:
        assert first.held
        assert (tmp_path / "oscl.db.lock").read_text().startswith("the first, since ")
        # flock locks an open file, not a process: a second open in this process is
        # refused as another process's would be.
        with pytest.raises(NotOwner) as caught:
            Ownership(url, owner="the second").acquire()
        text = str(caught.value)
        assert text.startswith(f"the store at {url} is served by another oscl serve (the first")
        assert text.endswith("; run one oscl serve per database")
        assert "\n" not in text
    with Ownership(url, owner="the second") as second:
        assert second.held


def test_claim_increments_the_epoch_and_names_the_owner(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'oscl.db'}"
    engine = make_engine(url)
    migrate(engine)
    try:
        assert Ownership(url, owner="a").claim(engine) == 1
        assert Ownership(url, owner="b").claim(engine) == 2
        with engine.connect() as conn:
            row = conn.execute(select(WriterLease.__table__)).mappings().one()
        assert (row["id"], row["epoch"], row["owner"]) == (1, 2, "b")
    finally:
        engine.dispose()


def test_an_unreachable_postgresql_store_is_named_not_taken_for_owned() -> None:
    url = f"postgresql+psycopg://postgres:secret@127.0.0.1:{free_port()}/x"
    with pytest.raises(Unavailable) as caught:
        Ownership(url).acquire()
    assert not isinstance(caught.value, NotOwner)
    text = str(caught.value)
    assert text.startswith("the store at postgresql+psycopg://postgres:***@127.0.0.1:")
    assert "cannot take writes: unreachable (" in text
    assert "secret" not in text


# ------------------------------------------------------------------ fencing
def test_a_writer_whose_epoch_was_taken_over_commits_nothing_more(
    make_service: ServiceFactory,
) -> None:
    svc = make_service()
    robot, sup = svc.robot(), svc.user("sup")
    svc.post_many(robot, "AB")
    before = svc.stats(sup)
    repo = svc.state.writer.repo
    mine = repo.epoch
    assert mine is not None
    # Another process takes the store over (its lock lost, say): it claims a new epoch.
    other = make_engine(svc.settings.url)
    try:
        assert Ownership(svc.settings.url, owner="the usurper").claim(other) == mine + 1
        objects = _count(other, Object)

        r = svc.client.post(OBJECTS, json={"features": vec("C")}, headers=robot)
        assert r.status_code == 503, r.text
        detail = r.json()["detail"]
        assert detail.startswith("the database refused the write: taken over by another writer")
        assert f"writer epoch {mine} is no longer the store's: epoch {mine + 1}" in detail
        assert "the usurper" in detail
        assert _count(other, Object) == objects  # nothing of the batch is stored

        # The writer stays fenced: later commands fail the same way without a commit,
        # and /healthz says this process is down.
        r = svc.client.post(OBJECTS, json={"features": vec("D")}, headers=robot)
        assert r.status_code == 503
        assert r.json()["detail"] == detail
        assert svc.stats(sup) == before
        health = svc.client.get("/healthz")
        assert health.status_code == 503
        assert (health.json()["status"], health.json()["writer"]) == ("down", "fenced")
        assert health.json()["store"]["problem"] == "taken over by another writer"
        with other.connect() as conn:
            epoch = conn.execute(select(WriterLease.__table__.c.epoch)).scalar_one()
        assert epoch == mine + 1
    finally:
        other.dispose()


def test_a_fenced_repository_refuses_commits_and_probes(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'oscl.db'}"
    engine = make_engine(url)
    migrate(engine)
    try:
        repo = Repository(engine, epoch=Ownership(url).claim(engine))
        repo.probe_write()
        repo.write(WriteSet(events=[_event(1)]))
        Ownership(url, owner="next").claim(engine)
        with pytest.raises(NotOwner):
            repo.probe_write()
        with pytest.raises(NotOwner):
            repo.write(WriteSet(events=[_event(2)]))
        assert _count(engine, Event) == 1
    finally:
        engine.dispose()


# ----------------------------------------------------------------- recovery
def _event(event_id: int) -> dict[str, Any]:
    return {
        "id": event_id,
        "stream_id": None,
        "type": "test.marker",
        "data": "{}",
        "created_at": datetime.now(UTC),
    }


def _cut() -> OperationalError:
    return OperationalError("COMMIT", {}, pg_errors.AdminShutdown("terminating connection"))


class CutRepository(Repository):
    """A store whose next commit fails: ``stored`` says whether the database had made it
    durable first (the connection cut while COMMIT was answered) or not. ``meanwhile``
    runs before a failure that stored nothing (another writer's rows, say)."""

    def __init__(self, engine: Engine) -> None:
        super().__init__(engine)
        self.fail_next: bool | None = None  # None: commits work; else: stored or not
        self.meanwhile: Callable[[], None] = lambda: None
        self.markers: list[str] = []

    def write(self, ws: WriteSet) -> None:
        stored, self.fail_next = self.fail_next, None
        self.markers.append(ws.marker)
        if stored is False:
            self.meanwhile()
            raise _cut()
        super().write(ws)
        if stored:
            raise _cut()


Opened = tuple[Writer, CutRepository]


@pytest.fixture
def open_writer(tmp_path: Path) -> Iterator[Callable[[], Opened]]:
    with writer_opener(make_settings(tmp_path, omega=4, tau=0.05), CutRepository) as open_:

        def opened() -> Opened:
            w, repo = open_(tmp_path / "w.db")
            return w, repo

        yield opened


def _insert(w: Writer, x: np.ndarray) -> Any:
    return w.insert([NewObject(stream="s", vector=x)])


def _x(i: int) -> np.ndarray:
    return np.random.default_rng(i).normal(0.0, 3.0, D).astype(np.float32)


def test_a_commit_stored_before_it_failed_is_acknowledged_by_its_marker(
    open_writer: Callable[[], Opened],
) -> None:
    w, repo = open_writer()
    for i in range(3):
        _insert(w, _x(i)).result(WAIT_S)
    repo.fail_next = True
    [rec] = _insert(w, _x(3)).result(WAIT_S)  # no Unavailable: its marker is stored
    assert rec["vertex"] == 3
    assert repo.committed(repo.markers[-1])
    assert w.health.public() == {"status": "ok"}
    assert _count(repo.engine, Object) == 4
    [nxt] = _insert(w, _x(4)).result(WAIT_S)
    assert nxt["id"] == rec["id"] + 1


def test_a_commit_that_failed_is_not_acknowledged_though_the_counts_moved_past_it(
    open_writer: Callable[[], Opened],
) -> None:
    w, repo = open_writer()
    for i in range(3):
        _insert(w, _x(i)).result(WAIT_S)
    objects, events = _count(repo.engine, Object), _count(repo.engine, Event)

    def another_writer() -> None:
        # Rows beyond the failed batch's ids: its first event id is now below max(id).
        with repo.engine.begin() as conn:
            conn.execute(insert(events_t), [_event(10_000)])

    repo.fail_next, repo.meanwhile = False, another_writer
    exc = _insert(w, _x(3)).exception(WAIT_S)
    assert isinstance(exc, Unavailable)
    assert str(exc).startswith("the database refused the write: unreachable (")
    assert not repo.committed(repo.markers[-1])
    assert _count(repo.engine, Object) == objects
    assert _count(repo.engine, Event) == events + 1  # only the other writer's row
    [rec] = _insert(w, _x(3)).result(WAIT_S)  # the retry is stored, once
    assert rec["vertex"] == 3
    assert _count(repo.engine, Object) == objects + 1

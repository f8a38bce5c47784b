"""The writer's ids come from the store (app.db.ids): PostgreSQL sequences, SQLite max + 1.

The PostgreSQL cases use a fresh database on ``127.0.0.1:5432`` (user ``postgres``)
and are skipped without one, unless ``OSCL_REQUIRE_POSTGRES=1``, where they fail
(as the integration backends do).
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
from sqlalchemy import Engine, text
from sqlalchemy.exc import OperationalError

from app.db.engine import MIGRATIONS, migrate
from app.db.ids import TABLES
from app.db.repository import Repository, WriteSet
from app.errors import Unavailable
from app.services.writer import NewObject, Writer
from tests.app.conftest import make_settings, writer_opener
from tests.support.postgres import PG_SERVER_URL, postgres_database, require_postgres

WAIT_S = 30.0
D = 4


class FlakyRepository(Repository):
    """A store whose next commit fails (``fail_next``), or is stored and then reported
    failed (``lose_ack``), or whose id reservations fail (``no_ids``)."""

    def __init__(self, engine: Engine) -> None:
        super().__init__(engine)
        self.fail_next = False
        self.lose_ack = False
        self.no_ids = False
        self.no_rewind = False

    def _error(self) -> OperationalError:
        return OperationalError("COMMIT", {}, sqlite3.OperationalError("disk I/O error"))

    def write(self, ws: WriteSet) -> None:
        if self.fail_next:
            self.fail_next = False
            raise self._error()
        super().write(ws)
        if self.lose_ack:
            self.lose_ack = False
            raise self._error()

    def reserve_ids(self, table: str, n: int) -> list[int]:
        if self.no_ids:
            raise self._error()
        return super().reserve_ids(table, n)

    def rewind_ids(self) -> None:
        if self.no_rewind:
            raise self._error()
        super().rewind_ids()


@pytest.fixture
def pg_url() -> Iterator[str]:
    """The URL of a fresh PostgreSQL database (dropped afterwards)."""
    require_postgres()
    with postgres_database("oscl_ids") as name:
        yield PG_SERVER_URL.format(db=name)


@pytest.fixture
def open_pg(tmp_path: Path, pg_url: str) -> Iterator[Callable[..., tuple[Writer, Any]]]:
    """``open_pg()``: a started writer on the PostgreSQL database, and its FlakyRepository."""
    settings = make_settings(tmp_path, omega=4, tau=0.05)
    with writer_opener(settings, FlakyRepository) as open_:
        yield lambda: open_(pg_url)


def _xs(n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.normal(0.0, 3.0, D).astype(np.float32) for _ in range(n)]


def _insert(w: Writer, x: np.ndarray) -> int:
    [rec] = w.insert([NewObject(stream="s", vector=x)]).result(WAIT_S)
    return int(rec["id"])


def _ids(repo: Repository, table: str) -> list[int]:
    with repo.engine.connect() as conn:
        return [int(i) for i in conn.execute(text(f"SELECT id FROM {table} ORDER BY id")).scalars()]


def _max_ids(repo: Repository) -> dict[str, int]:
    return {t: max(_ids(repo, t), default=0) for t in TABLES}


# ------------------------------------------------------------------ PostgreSQL
def test_on_postgresql_ids_come_from_the_sequences_in_blocks(open_pg: Any) -> None:
    w, repo = open_pg()
    assert repo.has_sequences
    assert w.sessions.ids.sequences
    w.sessions.ids.block = 2
    first = [_insert(w, x) for x in _xs(2)]
    assert first == [1, 2]
    # Someone else takes object ids from the sequence meanwhile: the writer's next block
    # comes after them, never one of them.
    taken = Repository(repo.engine).reserve_ids("objects", 5)
    assert taken == [3, 4, 5, 6, 7]
    later = [_insert(w, x) for x in _xs(3, seed=1)]
    assert later == [8, 9, 10]
    assert _ids(repo, "objects") == first + later
    events = _ids(repo, "events")
    assert events == sorted(set(events))  # increasing in commit order, no id twice


def test_on_postgresql_a_failed_commit_hands_its_ids_out_again_and_a_stored_one_keeps_them(
    open_pg: Any,
) -> None:
    w, repo = open_pg()
    a = _insert(w, _xs(1)[0])
    events = _ids(repo, "events")
    repo.fail_next = True
    doomed = w.insert([NewObject(stream="s", vector=_xs(1, seed=1)[0])])
    assert isinstance(doomed.exception(WAIT_S), Unavailable)
    b = _insert(w, _xs(1, seed=2)[0])
    assert b == a + 1  # the reload rewound the sequence: nothing holds the failed ids
    assert min(set(_ids(repo, "events")) - set(events)) == max(events) + 1
    # A commit stored, then reported failed: acknowledged by its marker, its ids kept.
    repo.lose_ack = True
    c = _insert(w, _xs(1, seed=3)[0])
    d = _insert(w, _xs(1, seed=4)[0])
    assert (c, d) == (b + 1, b + 2)
    assert _ids(repo, "objects") == [a, b, c, d]
    events = _ids(repo, "events")
    assert events == sorted(set(events))


def test_on_postgresql_ids_the_store_cannot_hand_out_fail_the_batch_and_it_recovers(
    open_pg: Any,
) -> None:
    w, repo = open_pg()
    a = _insert(w, _xs(1)[0])
    w.sessions.ids.reset()  # the next id needs a reservation
    repo.no_ids = True
    doomed = w.insert([NewObject(stream="s", vector=_xs(1, seed=1)[0])])
    exc = doomed.exception(WAIT_S)
    assert isinstance(exc, Unavailable)
    assert "disk I/O error" in str(exc)
    repo.no_ids = False
    b = _insert(w, _xs(1, seed=2)[0])
    assert b > a
    assert _ids(repo, "objects") == [a, b]
    assert w.snapshot("s")["ids"] == [a, b]


def test_on_postgresql_a_rewind_that_fails_skips_the_ids_in_hand(open_pg: Any) -> None:
    w, repo = open_pg()
    a = _insert(w, _xs(1)[0])
    repo.no_rewind = True  # (a read-only database refuses setval)
    repo.fail_next = True
    assert isinstance(
        w.insert([NewObject(stream="s", vector=_xs(1, seed=1)[0])]).exception(WAIT_S),
        Unavailable,
    )
    b = _insert(w, _xs(1, seed=2)[0])
    assert b > a + 1  # the rest of the block is skipped: a gap, never a reused id
    assert _ids(repo, "objects") == [a, b]
    assert w.snapshot("s")["ids"] == [a, b]


def test_the_migration_starts_each_sequence_after_the_stored_ids(open_pg: Any) -> None:
    w, repo = open_pg()
    for x in _xs(6):
        _insert(w, x)
    w.stop()
    before = _max_ids(repo)
    assert before["objects"] == 6
    assert before["events"] > 6
    assert before["queries"] >= 1
    # A store of revision 0005, with rows: its sequences were never advanced. (Down to
    # 0005 for real: the tables of later revisions go, and come back with the upgrade.)
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    with repo.engine.begin() as conn:
        cfg.attributes["connection"] = conn
        command.downgrade(cfg, "0005")
        for t in TABLES:
            conn.execute(text(f"SELECT setval('{t}_id_seq', 1, false)"))
    migrate(repo.engine)  # through 0006
    for t in TABLES:
        assert repo.reserve_ids(t, 1) == [before[t] + 1]
    w2, repo2 = open_pg()
    new = _insert(w2, _xs(1, seed=9)[0])
    assert new == before["objects"] + 1  # the owner's start rewinds past what it reserved
    assert min(i for i in _ids(repo2, "events") if i > before["events"]) == before["events"] + 1
    assert len(_ids(repo2, "objects")) == 7


def test_on_postgresql_a_restarted_owner_continues_the_ids_without_a_gap(open_pg: Any) -> None:
    w, repo = open_pg()
    a = [_insert(w, x) for x in _xs(3)]
    w.stop()  # (most of its block unused)
    w2, _ = open_pg()
    b = [_insert(w2, x) for x in _xs(2, seed=1)]
    assert a + b == [1, 2, 3, 4, 5]
    assert _ids(repo, "objects") == [1, 2, 3, 4, 5]


# ---------------------------------------------------------------------- SQLite
def test_on_sqlite_ids_are_max_plus_one_reused_only_if_the_commit_did_not_land(
    tmp_path: Path,
) -> None:
    with writer_opener(make_settings(tmp_path), FlakyRepository) as open_:
        w, repo = open_(tmp_path / "ids.db")
        assert not repo.has_sequences
        a = _insert(w, _xs(1)[0])
        repo.fail_next = True
        assert isinstance(
            w.insert([NewObject(stream="s", vector=_xs(1, seed=1)[0])]).exception(WAIT_S),
            Unavailable,
        )
        b = _insert(w, _xs(1, seed=2)[0])
        assert b == a + 1  # nothing holds the failed commit's id: it is handed out again
        repo.lose_ack = True
        c = _insert(w, _xs(1, seed=3)[0])  # stored, reported failed, acknowledged
        d = _insert(w, _xs(1, seed=4)[0])
        assert (c, d) == (b + 1, b + 2)
        assert _ids(repo, "objects") == [a, b, c, d]

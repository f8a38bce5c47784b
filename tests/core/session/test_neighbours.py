"""The session's NeighboursMoved changes: what a store keeps to restart cheaply.

Folding every step's :class:`~oscl_core.session.changes.NeighboursMoved` into a
table (one row per object, the last write wins), as the store does, must give exactly
the learner's lists after any mix of inserts, answers, relabels, undos and renames; a
session restored from that table equals the original and continues identically.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from oscl_core.session import StoredNeighbours, StreamSession, restore_session, stored_params
from oscl_core.session import changes as ch
from tests.core.session.test_session import T0, Ids, _comparable, _session, _stored, _vectors

Table = dict[int, tuple[tuple[int, ...], tuple[float, ...]]]


def _fold(table: Table, changes: list[ch.Change]) -> int:
    """Write a step's lists into ``table``; how many rows it wrote."""
    rows = [c for c in changes if isinstance(c, ch.NeighboursMoved)]
    for c in rows:
        table[c.object_id] = (c.answer_ids, c.distances)
    return len(rows)


def _as_stored(st: StreamSession, table: Table) -> StoredNeighbours:
    assert st.active is not None
    n, k = len(st.ids), st.active.k
    ids, dist = np.full((n, k), -1, dtype=np.int64), np.full((n, k), np.inf)
    known = np.zeros(n, dtype=np.bool_)
    for v, oid in enumerate(st.ids):
        if oid in table:
            ids[v], dist[v] = table[oid][0], table[oid][1]
            known[v] = True
    return StoredNeighbours(ids, dist, known)


def _memory(st: StreamSession) -> Table:
    """The learner's lists as the store names them (object ids)."""
    assert st.active is not None
    idx, dist = st.active.neighbour_lists(range(len(st.ids)))
    return {
        st.ids[v]: (tuple(st.ids[a] if a >= 0 else -1 for a in row), tuple(d))
        for v, (row, d) in enumerate(zip(idx.tolist(), dist.tolist(), strict=True))
    }


def _restore(st: StreamSession, neighbours: StoredNeighbours | None) -> StreamSession:
    graph, queries, given = _stored(st)
    assert st.active is not None
    ids = Ids()
    ids.next = dict(st._ids.next)  # type: ignore[attr-defined]
    return restore_session(
        st.id,
        st.name,
        stored_params(st.learner),
        ids,
        graph=graph,
        queries=queries,
        given=given,
        controller=st.active.controller_state(),
        labels=st.labels,
        neighbours=neighbours,
    )


def _drive(st: StreamSession, table: Table, xs: list[np.ndarray]) -> None:
    for x in xs:
        _fold(table, st.insert(x, T0).changes)
    for qid in list(st.open_query.values())[:4]:
        _fold(table, st.answer(qid, f"l{qid % 3}", 1, T0).changes)


def test_the_folded_changes_are_the_learners_lists_after_every_kind_of_step() -> None:
    st = _session(active=True)
    table: Table = {}
    xs = list(_vectors(60, seed=5))
    _drive(st, table, xs[:30])
    assert table == _memory(st)
    human = sorted(st.learner.human_labels())
    _fold(table, st.set_label(st.ids[human[0]], "other", 1, T0).changes)  # relabel
    _fold(table, st.set_label(st.ids[human[1]], None, 1, T0).changes)  # undo
    _fold(table, st.set_label(st.ids[3], "corr", 1, T0).changes)  # a correction
    before = dict(table)
    step = st.adopt_labels(st.labels.grown("zz"), "set", 1, T0)
    assert _fold(table, step.changes) == 0
    assert table == before
    assert table == _memory(st)
    _drive(st, table, xs[30:])
    assert table == _memory(st)


@pytest.mark.parametrize("lose", [0, 7, 60])
def test_a_session_restored_from_stored_lists_equals_the_original(lose: int) -> None:
    """``lose``: rows the store lacks (0: none; 60: a store from before it kept lists)."""
    st = _session(active=True)
    table: Table = {}
    xs = list(_vectors(70, seed=6))
    _drive(st, table, xs[:40])
    human = sorted(st.learner.human_labels())
    _fold(table, st.set_label(st.ids[human[0]], None, 1, T0).changes)
    _fold(table, st.set_label(st.ids[human[1]], "other", 1, T0).changes)
    for oid in st.ids[:lose]:
        table.pop(oid, None)
    back = _restore(st, _as_stored(st, table))
    assert back.active is not None
    assert st.active is not None
    assert _memory(back) == _memory(st)
    assert back.learner.labels() == st.learner.labels()
    # The next step writes the missing rows back, with its own.
    nxt: list[Any] = []
    x = xs[40]
    got, want = back.insert(x, T0).changes, st.insert(x, T0).changes
    moved = {c.object_id for c in got if isinstance(c, ch.NeighboursMoved)}
    assert moved == set(st.ids[:lose]) | {st.ids[-1]}
    _fold(table, got)
    assert table == _memory(back) == _memory(st)
    strip = [c for c in got if not isinstance(c, ch.NeighboursMoved)]
    assert _comparable(strip) == _comparable(
        [c for c in want if not isinstance(c, ch.NeighboursMoved)]
    )
    for x in xs[41:]:
        a, b = back.insert(x, T0).changes, st.insert(x, T0).changes
        assert _comparable(a) == _comparable(b)
        nxt.append(a)
    qid = next(iter(st.open_query.values()))
    assert _comparable(back.answer(qid, "late", 1, T0).changes) == _comparable(
        st.answer(qid, "late", 1, T0).changes
    )
    assert _memory(back) == _memory(st)


def test_the_paper_method_emits_no_lists() -> None:
    st = _session(active=False)
    changes = [c for x in _vectors(20, seed=1) for c in st.insert(x, T0).changes]
    assert not [c for c in changes if isinstance(c, ch.NeighboursMoved)]

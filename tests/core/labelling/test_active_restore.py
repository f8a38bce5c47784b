"""The default learner's restart from stored neighbour lists: exact, and cheap.

A store keeps each vertex's k nearest answers (``take_moved`` says which lists a call
moved); ``ActiveLearner.restore(..., neighbours=...)`` takes them back and recomputes
only the rows it is not given, or that cannot be current.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from oscl_core import ActiveLearner, ExemplarClusterer
from oscl_core.evaluation.synthetic import make_stream
from oscl_core.exceptions import StateError


def _all_lists(lr: ActiveLearner) -> tuple[np.ndarray, np.ndarray]:
    return lr.neighbour_lists(range(len(lr)))


def _same_lists(a: ActiveLearner, b: ActiveLearner) -> None:
    (ai, ad), (bi, bd) = _all_lists(a), _all_lists(b)
    np.testing.assert_array_equal(ai, bi)
    # Bit for bit, not within a tolerance.
    np.testing.assert_array_equal(ad.view(np.uint64), bd.view(np.uint64))


def _rebuilt(lr: ActiveLearner, **kw: Any) -> ActiveLearner:
    """A learner over a copy of the graph, with the same answers (``kw``: the lists)."""
    graph = ExemplarClusterer.from_state(lr.clusterer.get_state())
    return ActiveLearner.restore(
        graph, lr.human_labels(), lr.queried(), lr.controller_state(), **kw, **lr.get_params()
    )


def _stored(lr: ActiveLearner) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    idx, dist = _all_lists(lr)
    return idx, dist, np.ones(len(lr), dtype=np.bool_)


def _busy(seed: int = 4, n: int = 300) -> tuple[ActiveLearner, np.ndarray, np.ndarray]:
    """A stream with answers, open questions, relabels, undos and corrections."""
    X, y = make_stream(n, 16, n_classes=5, seed=seed)
    rng = np.random.default_rng(seed)
    lr = ActiveLearner(ExemplarClusterer(omega=3), budget=0.1, k=3)
    for x in X[: n - 50]:
        ins = lr.insert(x)
        if ins.ask and rng.random() < 0.8:
            lr.answer(ins.vertex, f"c{y[ins.vertex]}")
    human = sorted(lr.human_labels())
    for v in rng.choice(human, size=4, replace=False).tolist():
        lr.answer(v, "other")  # relabel
    for v in rng.choice(human, size=4, replace=False).tolist():
        lr.forget(v)  # undo
    for v in rng.choice(n - 50, size=4, replace=False).tolist():
        lr.answer(v, f"c{y[v]}")  # corrections anywhere
    lr.rename({"c1": "c2"})  # a merge
    return lr, X, y


def test_restore_from_stored_lists_equals_a_full_rebuild_and_continues_identically() -> None:
    lr, X, y = _busy()
    full = _rebuilt(lr)
    back = _rebuilt(lr, neighbours=_stored(lr))
    _same_lists(back, full)
    _same_lists(back, lr)
    assert back.labels() == full.labels() == lr.labels()
    assert back.take_moved().size == 0  # every list was given: nothing is due
    n = len(lr)
    for x in X[n:]:
        a, b = lr.insert(x), back.insert(x)
        assert (a.queries, a.label) == (b.queries, b.label)
        if a.ask:
            assert lr.answer(a.vertex, f"c{y[a.vertex]}") == back.answer(
                b.vertex, f"c{y[b.vertex]}"
            )
    v = sorted(lr.human_labels())[0]
    assert lr.forget(v) == back.forget(v)
    _same_lists(back, lr)
    assert back.labels() == lr.labels()


def test_stored_lists_are_read_not_recomputed() -> None:
    # A list that could be current (answered vertices, ascending) is taken as given:
    # the restart does no L1 work for it. (What keeps it current is the store writing
    # each list with the step that moved it.)
    lr, _, _ = _busy(n=120)
    idx, dist, known = _stored(lr)
    u = next(u for u in range(len(lr)) if u not in lr.human_labels() and idx[u, 0] >= 0)
    dist = dist.copy()
    dist[u] = dist[u] * 0.5  # still ascending and finite: indistinguishable without the vectors
    back = _rebuilt(lr, neighbours=(idx, dist, known))
    assert back.neighbour_lists([u])[1][0].tolist() == dist[u].tolist()


def test_rows_not_stored_or_not_current_are_recomputed_and_due() -> None:
    lr, _, _ = _busy(seed=6)
    idx, dist, known = (a.copy() for a in _stored(lr))
    n = len(lr)
    rng = np.random.default_rng(0)
    missing = rng.choice(n, size=30, replace=False)
    known[missing] = False
    idx[missing] = 0  # whatever an unknown row holds is ignored
    assert len(lr.human_labels()) > lr.k
    not_answered = next(u for u in range(n) if u not in lr.human_labels())
    rows = [u for u in range(n) if u not in set(missing.tolist())][:4]
    idx[rows[0], 0] = not_answered  # names a vertex nobody answered
    dist[rows[1], 0] = np.nan  # not a distance
    idx[rows[2]], dist[rows[2]] = idx[rows[2], ::-1], dist[rows[2], ::-1]  # not ascending
    idx[rows[3], -1], dist[rows[3], -1] = -1, np.inf  # fewer than k with k answers known
    back = _rebuilt(lr, neighbours=(idx, dist, known))
    _same_lists(back, lr)
    assert back.labels() == lr.labels()
    assert back.take_moved().tolist() == sorted({*missing.tolist(), *rows})


def test_a_store_without_lists_restores_exactly_and_has_every_row_due() -> None:
    lr, _, _ = _busy(seed=8)
    n = len(lr)
    none = (np.full((n, lr.k), -1), np.full((n, lr.k), np.inf), np.zeros(n, dtype=np.bool_))
    back = _rebuilt(lr, neighbours=none)
    _same_lists(back, lr)
    assert back.labels() == lr.labels()
    assert back.take_moved().tolist() == list(range(n))
    # Without a store of lists (neighbours None), nothing is due.
    assert _rebuilt(lr).take_moved().size == 0


def test_take_moved_names_exactly_the_lists_a_call_changed() -> None:
    X, y = make_stream(250, 8, n_classes=4, seed=3)
    rng = np.random.default_rng(3)
    lr = ActiveLearner(ExemplarClusterer(omega=3), budget=0.15, k=3)

    def changed(before: tuple[np.ndarray, np.ndarray], n0: int) -> set[int]:
        after = _all_lists(lr)
        diff = (before[0] != after[0][:n0]).any(axis=1) | (
            before[1].view(np.uint64) != after[1][:n0].view(np.uint64)
        ).any(axis=1)
        return {*np.flatnonzero(diff).tolist(), *range(n0, len(lr))}

    for x in X:
        before, n0 = _all_lists(lr), len(lr)
        ins = lr.insert(x)
        assert lr.take_moved().tolist() == [ins.vertex]
        assert changed(before, n0) == {ins.vertex}
        if ins.ask:
            before = _all_lists(lr)
            lr.answer(ins.vertex, f"c{y[ins.vertex]}")
            assert set(lr.take_moved().tolist()) == changed(before, len(lr))
    human = sorted(lr.human_labels())
    for v in rng.choice(human, size=5, replace=False).tolist():
        before = _all_lists(lr)
        lr.answer(v, "other")  # a relabel moves no list
        assert lr.take_moved().size == 0
        assert changed(before, len(lr)) == set()
    before = _all_lists(lr)
    lr.rename({"c0": "c3"})
    assert lr.take_moved().size == 0
    assert changed(before, len(lr)) == set()
    for v in rng.choice(human, size=5, replace=False).tolist():
        before = _all_lists(lr)
        lr.forget(v)
        moved = set(lr.take_moved().tolist())
        assert moved == changed(before, len(lr))
        assert moved
    assert lr.take_moved().size == 0  # read once


def test_the_state_round_trip_keeps_the_lists_and_an_older_state_recomputes_them() -> None:
    lr, _, _ = _busy(seed=9, n=150)
    state = lr.get_state()
    assert state["learner.neighbour_vertex"].shape == (len(lr), lr.k)
    back = ActiveLearner.from_state(state)
    _same_lists(back, lr)
    older = {k: v for k, v in state.items() if not k.startswith("learner.neighbour")}
    again = ActiveLearner.from_state(older)
    _same_lists(again, lr)
    assert again.labels() == back.labels() == lr.labels()


def test_lists_of_the_wrong_shape_are_refused() -> None:
    lr, _, _ = _busy(seed=2, n=100)
    idx, dist, known = _stored(lr)
    with pytest.raises(StateError, match="neighbour lists"):
        _rebuilt(lr, neighbours=(idx[:, :2], dist[:, :2], known))
    with pytest.raises(StateError, match="neighbour lists"):
        _rebuilt(lr, neighbours=(idx[:-1], dist[:-1], known[:-1]))

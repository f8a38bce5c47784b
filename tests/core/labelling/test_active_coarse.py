"""The default learner's coarse passes (16-bit over the asked objects at an insertion,
8-bit over every object at an answer): certified bounds, results equal to the exact pass's."""

from __future__ import annotations

import numpy as np
import pytest

from oscl_core import ActiveLearner, ExemplarClusterer
from oscl_core.cluster.kernels import InverseCityBlock
from oscl_core.evaluation.synthetic import make_stream
from oscl_core.labelling import _ahead
from oscl_core.labelling._coarse import CoarseRows

OFF = 1 << 62  # coarse_min_work that no pass reaches


@pytest.mark.parametrize(("bits", "width"), [(16, 1e-3), (8, 0.03)])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_the_bounds_hold_the_exact_distance_and_are_tight(
    dtype: type, bits: int, width: float
) -> None:
    rng = np.random.default_rng(1)
    d = 700  # not a multiple of the kernel's block: the tail is summed too
    rows: np.ndarray = rng.normal(size=(50, d)).astype(dtype)
    rows[3] = 0.0  # an all-zero row
    rows[4, :] = 1e-3
    rows[4, 7] = 40.0  # one large entry: a coarse scale, a wide but valid interval
    coarse = CoarseRows(d, bits=bits)
    for r in rows:
        coarse.append(r)
    exact = InverseCityBlock(xi=0.0)
    for x in [rng.normal(size=d).astype(dtype), rows[10].copy(), np.zeros(d, dtype=dtype)]:
        lower, upper = coarse.bounds(x)
        true = exact.l1(x, rows)
        assert np.all(lower <= true)
        assert np.all(true <= upper)
        typical = np.delete(np.arange(50), [3, 4])
        assert np.median((upper - lower)[typical] / true[typical].clip(1.0)) < width


def test_rows_of_the_wrong_length_are_refused() -> None:
    coarse = CoarseRows(4)
    with pytest.raises(ValueError, match="expected"):
        coarse.append(np.zeros(5))
    with pytest.raises(ValueError, match="16 or 8"):
        CoarseRows(4, bits=4)


def _run(coarse_min_work: int, seed: int, n: int = 900, d: int = 256) -> ActiveLearner:
    """A stream answered at once by a scripted supervisor, with undos and relabels."""
    X, y = make_stream(n, d, n_classes=6, seed=seed)
    X = X.astype(np.float32)
    X[200] = X[150]  # a duplicate of an earlier object: a distance of 0
    lr = ActiveLearner(ExemplarClusterer(omega=5), budget=0.15, k=3)
    lr.coarse_min_work = coarse_min_work
    answered: list[int] = []
    for i, x in enumerate(X):
        ins = lr.insert(x)
        if ins.ask:
            lr.answer(ins.vertex, f"c{y[i]}")
            answered.append(ins.vertex)
        if i % 97 == 96 and answered:
            lr.forget(answered.pop(0))  # an undo
        if i % 131 == 130:
            lr.answer(i, f"c{y[i]}")  # a correction of an object nobody was asked about
    return lr


@pytest.mark.parametrize("seed", [0, 1])
def test_the_coarse_pass_gives_exactly_the_exact_passs_learner(seed: int) -> None:
    exact, coarse = _run(OFF, seed), _run(0, seed)
    assert coarse._coarse is not None  # the coarse passes were taken
    assert coarse._search.every is not None
    assert len(coarse._search.every) == len(coarse)
    assert exact._coarse is None
    assert exact._search.every is None
    assert exact.n_queries > 50
    np.testing.assert_array_equal(coarse.queried(), exact.queried())
    assert coarse.controller_state() == exact.controller_state()
    assert coarse.labels() == exact.labels()
    n = len(exact)
    np.testing.assert_array_equal(coarse._lists.idx[:n], exact._lists.idx[:n])
    np.testing.assert_array_equal(coarse._lists.dist[:n], exact._lists.dist[:n])
    stands = [(coarse.represented_by(v), exact.represented_by(v)) for v in range(n)]
    assert all(a == b for a, b in stands)
    assert [coarse.value(v) for v in range(n)] == [exact.value(v) for v in range(n)]


def test_the_coarse_copies_follow_an_undo() -> None:
    lr = _run(0, seed=2, n=400)
    assert lr._coarse is not None
    assert len(lr._coarse) == len(lr._covered)


def test_near_ties_among_the_answers_are_measured_exactly() -> None:
    # 60 answers at L1 distances 1, 1 + 1e-6, 1 + 2e-6, … from the origin, closer
    # together than the 16-bit error (~3e-5): the k nearest must still be exact.
    rng = np.random.default_rng(3)
    d = 512
    u = rng.normal(size=(60, d))
    u /= np.abs(u).sum(axis=1, keepdims=True)
    order = rng.permutation(60)
    rows = (u * (1.0 + 1e-6 * order)[:, None]).astype(np.float32)
    results = []
    for work in (OFF, 0):
        lr = ActiveLearner(ExemplarClusterer(omega=5), budget=0.2, k=3)
        lr.coarse_min_work = work
        for i, r in enumerate(rows):
            lr.insert(r)
            lr.answer(i, f"c{i % 4}")
        v = lr.insert(np.zeros(d, dtype=np.float32)).vertex
        results.append((lr._lists.idx[v].tolist(), lr._lists.dist[v].tolist(), lr.label(v)))
    assert results[0] == results[1]
    assert results[0][0] == np.argsort(order)[:3].tolist()


def test_an_answer_near_the_lists_kth_distance_is_measured_exactly() -> None:
    # Ten copies of one object, then 40 answers at L1 distances 1, 1 + 1e-6, … from it:
    # each new answer is within the 8-bit error of the copies' k-th nearest answer, and
    # whether it enters their lists (ties broken by vertex) must be decided exactly.
    rng = np.random.default_rng(4)
    d = 512
    p = (1e-3 * rng.normal(size=d)).astype(np.float32)
    u = rng.normal(size=(40, d))
    u /= np.abs(u).sum(axis=1, keepdims=True)
    order = rng.permutation(40)
    answers = (p + u * (1.0 + 1e-6 * order)[:, None]).astype(np.float32)
    results = []
    for work in (OFF, 0):
        lr = ActiveLearner(ExemplarClusterer(omega=5), budget=0.2, k=3)
        lr.coarse_min_work = work
        for _ in range(10):
            lr.insert(p)
        for a in answers:
            v = lr.insert(a).vertex
            lr.answer(v, f"c{v % 3}")
        results.append((lr._lists.idx[:10].tolist(), lr._lists.dist[:10].tolist(), lr.labels()))
    assert results[0] == results[1]
    assert lr._search.every is not None
    nearest = 10 + np.argsort(order, kind="stable")[:3]
    assert results[0][0][0] == nearest.tolist()  # the three nearest answers, exactly


def _run_prepared(seed: int, n: int = 900, d: int = 256) -> tuple[ActiveLearner, int]:
    """``_run``'s stream with the coarse passes, inserted in batches announced to
    ``prepare`` first: some hints right, some with a vector that never comes or comes
    out of order, answers and undos between the insertions of a batch."""
    X, y = make_stream(n, d, n_classes=6, seed=seed)
    X = X.astype(np.float32)
    X[200] = X[150]
    lr = ActiveLearner(ExemplarClusterer(omega=5), budget=0.15, k=3)
    lr.coarse_min_work = 0
    rng = np.random.default_rng(seed)
    answered: list[int] = []
    used = 0
    i = 0
    while i < n:
        batch = list(range(i, min(n, i + int(rng.integers(1, 7)))))
        hint = [X[j] for j in batch]
        if rng.random() < 0.2:
            hint.insert(int(rng.integers(len(hint) + 1)), rng.normal(size=d))  # never comes
        if rng.random() < 0.1:
            hint.reverse()
        lr.prepare(hint)
        for j in batch:
            used += bool(lr._ahead)
            ins = lr.insert(X[j])
            if ins.ask:
                lr.answer(ins.vertex, f"c{y[j]}")
                answered.append(ins.vertex)
            if j % 97 == 96 and answered:
                lr.forget(answered.pop(0))
            if j % 131 == 130:
                lr.answer(j, f"c{y[j]}")
        i = batch[-1] + 1
    return lr, used


@pytest.mark.parametrize("seed", [0, 1])
def test_insertions_measured_ahead_give_exactly_the_same_learner(seed: int) -> None:
    plain, (ahead, used) = _run(0, seed), _run_prepared(seed)
    assert used > 300  # most insertions had bounds measured ahead
    np.testing.assert_array_equal(ahead.queried(), plain.queried())
    assert ahead.controller_state() == plain.controller_state()
    assert ahead.labels() == plain.labels()
    n = len(plain)
    np.testing.assert_array_equal(ahead._lists.idx[:n], plain._lists.idx[:n])
    np.testing.assert_array_equal(ahead._lists.dist[:n], plain._lists.dist[:n])
    assert [ahead.represented_by(v) for v in range(n)] == [
        plain.represented_by(v) for v in range(n)
    ]


def test_bounds_of_several_queries_equal_one_at_a_time() -> None:
    rng = np.random.default_rng(6)
    d = 700
    rows = rng.normal(size=(40, d)).astype(np.float32)
    coarse = CoarseRows.of(rows, range(40), bits=16)
    xs = rng.normal(size=(11, d)).astype(np.float32)  # more than one pass's worth
    lower, upper = coarse.bounds_many(xs, start=5)
    assert lower.shape == upper.shape == (11, 35)
    exact = InverseCityBlock(xi=0.0)
    for x, lo, up in zip(xs, lower, upper, strict=True):
        one = coarse.bounds(x, start=5)
        np.testing.assert_allclose(lo, one[0], rtol=1e-12)
        np.testing.assert_allclose(up, one[1], rtol=1e-12)
        true = exact.l1(x, rows[5:])
        assert np.all(lo <= true)
        assert np.all(true <= up)


def test_a_long_batch_is_measured_ahead_up_to_its_cap_and_the_rest_at_insertion() -> None:
    X, y = make_stream(300, 128, n_classes=6, seed=4)
    X = X.astype(np.float32)
    learners = []
    for hint in (True, False):
        lr = ActiveLearner(ExemplarClusterer(omega=5), budget=0.2, k=3)
        lr.coarse_min_work = 0
        for i in range(200):
            if lr.insert(X[i]).ask:
                lr.answer(i, f"c{y[i]}")
        if hint:
            lr.prepare(list(X[200:]))
            assert len(lr._ahead) == _ahead.PREPARE_MAX < 100
        for x in X[200:]:
            lr.insert(x)
        learners.append(lr)
    np.testing.assert_array_equal(learners[0].queried(), learners[1].queried())
    assert learners[0].labels() == learners[1].labels()
    np.testing.assert_array_equal(learners[0]._lists.idx[:300], learners[1]._lists.idx[:300])

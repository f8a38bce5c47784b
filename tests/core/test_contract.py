"""One contract, every learner: input untouched, bad input refused without a trace,
state round-trips, same input same result."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from oscl_core import (
    ActiveLearner,
    DimensionMismatchError,
    ExemplarClusterer,
    GraphPropagation,
    InvalidInputError,
    InvalidParameterError,
    Learner,
    NonFiniteInputError,
    OnlineStarClustering,
    UnknownVertexError,
)
from oscl_core.synthetic import make_stream

FACTORIES: dict[str, Callable[[], Learner | ActiveLearner]] = {
    "active": lambda: ActiveLearner(ExemplarClusterer(omega=3), budget=0.2),
    "exemplar": lambda: Learner(ExemplarClusterer(omega=3)),
    "exemplar-fraction": lambda: Learner(ExemplarClusterer(omega=3, selection="fraction")),
    "exemplar-cosine": lambda: Learner(ExemplarClusterer(omega=3, kernel="cosine")),
    "osc": lambda: Learner(OnlineStarClustering(theta=0.012)),
    "osc-lp": lambda: Learner(OnlineStarClustering(theta=0.012), GraphPropagation()),
}


@pytest.fixture(params=sorted(FACTORIES))
def learner_factory(request: pytest.FixtureRequest) -> Callable[[], Learner | ActiveLearner]:
    return FACTORIES[request.param]


@pytest.fixture(scope="module")
def stream() -> tuple[np.ndarray, np.ndarray]:
    X, y = make_stream(120, 64, n_classes=4, seed=3)
    return X, y


def fill(lr: Learner | ActiveLearner, X: np.ndarray, y: np.ndarray) -> None:
    for x in X:
        ins = lr.insert(x)
        for v in ins.queries:
            lr.answer(v, f"c{y[v]}")


def snapshot(lr: Learner | ActiveLearner) -> dict[str, np.ndarray]:
    return {k: np.array(v, copy=True) for k, v in lr.get_state().items()}


def assert_same_state(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert np.array_equal(a[k], b[k], equal_nan=a[k].dtype.kind == "f"), k


def test_input_is_not_mutated(learner_factory, stream) -> None:
    X, y = stream
    lr = learner_factory()
    copy = X.copy()
    fill(lr, X, y)
    assert np.array_equal(X, copy)


@pytest.mark.parametrize(
    ("bad", "error"),
    [
        (np.zeros(63), DimensionMismatchError),
        (np.zeros((2, 64)), DimensionMismatchError),
        (np.array([]), DimensionMismatchError),
        (np.full(64, np.nan), NonFiniteInputError),
        (np.r_[np.zeros(63), np.inf], NonFiniteInputError),
        (["a"] * 64, InvalidInputError),
        (None, InvalidInputError),
    ],
)
def test_bad_vectors_raise_and_change_nothing(learner_factory, stream, bad, error) -> None:
    X, y = stream
    lr = learner_factory()
    fill(lr, X[:40], y[:40])
    before = snapshot(lr)
    with pytest.raises(error):
        lr.insert(bad)
    assert_same_state(before, snapshot(lr))
    lr.insert(X[40])  # still usable
    assert len(lr) == 41


def test_bad_answers_and_unknown_ids_raise_and_change_nothing(learner_factory, stream) -> None:
    X, y = stream
    lr = learner_factory()
    fill(lr, X[:30], y[:30])
    before = snapshot(lr)
    for vertex, label, error in [
        (30, "x", UnknownVertexError),
        (-1, "x", UnknownVertexError),
        ("seven", "x", UnknownVertexError),
        (2.5, "x", UnknownVertexError),
        (True, "x", UnknownVertexError),
        (0, "", InvalidInputError),
        (0, "   ", InvalidInputError),
        (0, 42, InvalidInputError),
        (0, "x" * 201, InvalidInputError),
    ]:
        with pytest.raises(error):
            lr.answer(vertex, label)
    with pytest.raises(UnknownVertexError):
        lr.label(99)
    with pytest.raises(UnknownVertexError):
        lr.clusterer.satellites(99)
    assert_same_state(before, snapshot(lr))


def test_state_round_trips_exactly(learner_factory, stream) -> None:
    X, y = stream
    lr = learner_factory()
    fill(lr, X[:80], y[:80])
    loaded = type(lr).from_state(lr.get_state())
    assert_same_state(snapshot(lr), snapshot(loaded))
    assert lr.labels() == loaded.labels()
    assert lr.labels() == [lr.label(v) for v in range(len(lr))]
    for x in X[80:]:
        a, b = lr.insert(x), loaded.insert(x)
        assert a.event == b.event
        assert a.label == b.label


def test_same_input_same_result(learner_factory, stream) -> None:
    X, y = stream
    a, b = learner_factory(), learner_factory()
    fill(a, X, y)
    fill(b, X, y)
    assert_same_state(snapshot(a), snapshot(b))


def test_a_second_stream_dimension_is_refused(learner_factory, stream) -> None:
    X, y = stream
    lr = learner_factory()
    fill(lr, X[:5], y[:5])
    with pytest.raises(DimensionMismatchError, match="has 10 dimensions, this stream has 64"):
        lr.insert(np.zeros(10))


@pytest.mark.parametrize(
    "kwargs",
    [
        {"omega": 0},
        {"omega": 2.5},
        {"q": 0.0},
        {"q": 1.5},
        {"tau_q": -1.0},
        {"selection": "top"},
        {"dtype": "int8"},
        {"kernel": "l2"},
        {"prune": "yes"},
        {"xi": float("nan")},
        {"omega": True},
    ],
)
def test_parameters_out_of_range_are_refused(kwargs) -> None:
    with pytest.raises(InvalidParameterError):
        ExemplarClusterer(**kwargs)

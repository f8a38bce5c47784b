"""One contract, every learner: input untouched, bad input refused without a trace,
state round-trips, same input same result."""

from __future__ import annotations

import inspect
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
    Label,
    Learner,
    NonFiniteInputError,
    OnlineStarClustering,
    UnknownVertexError,
)
from oscl_core.evaluation.synthetic import make_stream
from oscl_core.labelling.learner import PENDING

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


# ------------------------------------------------------------ predict, parameters
def test_predict_reads_only_and_refuses_what_insert_refuses(learner_factory, stream) -> None:
    X, y = stream
    lr = learner_factory()
    assert lr.predict(X[0]) == PENDING  # nothing known yet
    fill(lr, X[:80], y[:80])
    lr.labels()  # settle a lazy propagation, so that only predict could change something
    before = snapshot(lr)
    labels = [lr.predict(x) for x in X[80:]]
    assert_same_state(before, snapshot(lr))
    assert len(lr) == 80
    assert all(isinstance(p, Label) and p.source != "human" for p in labels)
    assert any(p.value is not None for p in labels)
    with pytest.raises(DimensionMismatchError):
        lr.predict(np.zeros(63))
    with pytest.raises(NonFiniteInputError):
        lr.predict(np.full(64, np.nan))
    assert_same_state(before, snapshot(lr))


def test_predict_is_the_label_the_insertion_gives(learner_factory, stream) -> None:
    X, y = stream
    lr = learner_factory()
    graph = isinstance(lr, Learner) and not lr.propagation.incremental
    if graph:
        # Between two runs of graph propagation a new vertex's label is the one Eq. (6)
        # step from its neighbours' last scores that predict gives (refresh_every=1 would
        # re-run it over the new graph at every read).
        lr = Learner(lr.clusterer, GraphPropagation(refresh_every=10**6))
    fill(lr, X[:80], y[:80])
    compared = 0
    for x in X[80:]:
        predicted, center = lr.predict(x), lr.clusterer.predict(x)
        ins = lr.insert(x)
        # Center copy: a vertex that joins the center predicted gets that center's label;
        # the active learner's label and graph propagation's never depend on the center.
        if isinstance(lr, ActiveLearner) or graph or (ins.event.center == center != ins.vertex):
            assert ins.label == predicted, ins.vertex
            compared += 1
    assert compared >= 10


def test_clusterer_predict_is_the_center_a_satellite_joins() -> None:
    oc = ExemplarClusterer(omega=1, dtype="float64", xi=0.0)
    assert oc.predict(np.array([0.0])) == -1
    for x in ([0.0], [0.1]):  # the module's example: 5.0 joins 0, 5.1 starts a cluster
        oc.insert(np.array(x))
    assert oc.predict(np.array([5.0])) == oc.insert(np.array([5.0])).center == 0
    osc = OnlineStarClustering(theta=2.0, dtype="float64", xi=0.0)
    for x in ([0.0], [0.1], [5.0]):
        osc.insert(np.array(x))
    assert osc.predict(np.array([0.05])) == 0
    assert osc.predict(np.array([50.0])) == -1  # no center within ϑ


def _components(lr: Learner | ActiveLearner) -> list[object]:
    parts: list[object] = [lr, lr.clusterer]
    if isinstance(lr, Learner):
        parts.append(lr.propagation)
    return parts


def test_get_params_are_the_signature_and_clone_is_an_empty_twin(learner_factory, stream) -> None:
    X, y = stream
    lr = learner_factory()
    fill(lr, X[:40], y[:40])
    twin = lr.clone()
    assert type(twin) is type(lr)
    assert len(twin) == 0
    for part, copy in zip(_components(lr), _components(twin), strict=True):
        assert copy is not part
        params = part.get_params()
        assert copy.get_params() == params
        signature = list(inspect.signature(type(part).__init__).parameters.values())[1:]
        names = [p.name for p in signature if p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)]
        assert set(params) == set(names) - {"clusterer", "propagation"}
        assert set(type(part).default_params()) <= set(params)
    fresh = learner_factory()
    fill(twin, X, y)
    fill(fresh, X, y)
    assert_same_state(snapshot(fresh), snapshot(twin))


def test_set_params_checks_like_init_and_keeps_the_state(learner_factory, stream) -> None:
    X, y = stream
    lr = learner_factory()
    fill(lr, X[:40], y[:40])
    before = snapshot(lr)
    for part in _components(lr):
        params = part.get_params()
        assert part.set_params(**params) is part
        assert part.get_params() == params
        with pytest.raises(InvalidParameterError, match="unknown parameters: nope"):
            part.set_params(nope=1)
        assert part.get_params() == params
    cl = lr.clusterer
    for bad in ({"dtype": "float64"}, {"kernel": "gaussian"}, {"xi": 0.5}, {"capacity": -1}):
        with pytest.raises(InvalidParameterError):
            cl.set_params(**bad)
    assert_same_state(before, snapshot(lr))
    lr.insert(X[40])  # still usable
    assert len(lr) == 41


def test_set_params_changes_what_the_state_is_not_built_for() -> None:
    oc = ExemplarClusterer(omega=3)
    assert oc.set_params(omega=5, q=0.5, selection="fraction") is oc
    assert (oc.omega, oc.q, oc.selection) == (5, 0.5, "fraction")
    assert oc.clone().get_params() == oc.get_params()
    with pytest.raises(InvalidParameterError):
        oc.set_params(q=2.0)
    assert oc.q == 0.5
    gp = GraphPropagation()
    gp.set_params(alpha=0.01, graph="star")
    assert gp.lp.alpha == 0.01 and gp.params()["graph"] == "star"  # noqa: PT018
    lr = ActiveLearner(ExemplarClusterer(), budget=0.2)
    assert lr.set_params(budget=0.5).budget == 0.5
    with pytest.raises(InvalidParameterError, match="k is fixed"):
        lr.set_params(k=5)


@pytest.mark.parametrize(
    "kwargs",
    [{"graph": "full"}, {"refresh_every": 0}, {"refresh_every": 1.5}, {"alpha": 1.0}],
)
def test_graph_propagation_parameters_out_of_range_are_refused(kwargs) -> None:
    with pytest.raises(InvalidParameterError):
        GraphPropagation(**kwargs)
    assert issubclass(InvalidParameterError, ValueError)


def test_the_paper_defaults_are_the_class_defaults() -> None:
    assert ExemplarClusterer.default_params() == {
        **ExemplarClusterer.default_params(),
        "omega": 25,
        "q": 0.9,
        "tau_omega": 2e-4,
        "tau_q": 2e-4,
    }
    assert OnlineStarClustering.default_params()["theta"] == 0.009
    assert GraphPropagation.default_params()["alpha"] == 0.001
    assert GraphPropagation.default_params()["epsilon"] == 0.7


def test_the_public_names_are_deliberate() -> None:
    import oscl_core

    assert sorted(oscl_core.__all__) == sorted(set(oscl_core.__all__))
    for name in oscl_core.__all__:
        assert hasattr(oscl_core, name), name
    assert "MalformedFileError" in oscl_core.__all__
    assert not [n for n in oscl_core.__all__ if n.startswith("_") or n == "RowStore"]
    errors = [n for n in dir(oscl_core.exceptions) if n.endswith(("Error", "Warning"))]
    assert set(errors) <= set(oscl_core.__all__)

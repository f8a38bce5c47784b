"""The default learner: budget steering, labels from the nearest answers, confidence, state."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest

from oscl_core import ActiveLearner, ExemplarClusterer, InvalidParameterError, Label
from oscl_core.evaluation.synthetic import make_stream
from oscl_core.labelling.active import FIRST


def _learner(**kw: object) -> ActiveLearner:
    return ActiveLearner(ExemplarClusterer(omega=3, dtype="float64"), **kw)  # type: ignore[arg-type]


def _line(*xs: float) -> list[np.ndarray]:
    return [np.array([x]) for x in xs]


def brute_force_labels(lr: ActiveLearner) -> list[Label]:
    """What every label must be: a fresh learner over the same graph and answers."""
    fresh = ActiveLearner.restore(
        lr.clusterer, lr.human_labels(), lr.queried(), lr.controller_state(), **lr.get_params()
    )
    return fresh.labels()


@pytest.mark.parametrize("budget", [0.05, 0.2])
def test_the_ask_rate_converges_to_the_budget_on_a_stationary_stream(budget: float) -> None:
    rng = np.random.default_rng(0)
    lr = _learner(budget=budget, uncertainty=0.0)
    asked = []
    for _ in range(4000):
        ins = lr.insert(rng.normal(size=4))
        asked.append(ins.ask)
        if ins.ask:
            lr.answer(ins.vertex, "x")
    late = np.mean(asked[2000:])  # after the controller's transient
    assert late == pytest.approx(budget, rel=0.15)
    assert np.mean(asked) == pytest.approx(budget, rel=0.25)


def test_the_first_object_is_asked_and_a_far_one_is_novel() -> None:
    lr = _learner(budget=0.2, uncertainty=0.0)
    assert lr.insert(np.array([0.0])).queries == (0,)
    assert not lr.insert(np.array([0.1])).ask  # the threshold starts at this distance
    assert lr.insert(np.array([50.0])).ask


def test_a_pending_question_already_covers_its_neighbourhood() -> None:
    # Nobody answers. 0.01 sets the threshold's scale; 10 is novel; 10.01 is next to
    # the pending question about 10, so it is not asked about too.
    lr = _learner(budget=0.2, uncertainty=0.0)
    for x in _line(0.0, 0.01, 10.0, 10.01):
        lr.insert(x)
    assert lr.unanswered() == [0, 2]


def test_a_later_closer_answer_relabels_an_object() -> None:
    lr = _learner(budget=0.5, uncertainty=0.0, k=1)
    for x in _line(0.0, 4.0, 6.0):
        lr.insert(x)
    lr.answer(0, "car")
    assert lr.label(1) == Label("car", "predicted", 1.0)
    changes = lr.answer(2, "tram")  # 6 is nearer to 4 than 0 is
    assert [(c.vertex, c.new.value) for c in changes] == [(1, "tram"), (2, "tram")]
    assert lr.label(1).value == "tram"
    # Undo: the object falls back to the answer that remains.
    assert [(c.vertex, c.new.value) for c in lr.forget(2)] == [(1, "car"), (2, "car")]


def test_confidence_is_monotone_in_agreement() -> None:
    # Object 0 at the origin; its three answered neighbours at distance 1, 2, 2.
    def conf(labels: tuple[str, str, str]) -> float:
        lr = _learner(budget=0.5, k=3)
        for x in _line(0.0, 1.0, -2.0, 2.0):
            lr.insert(x)
        for v, lab in zip((1, 2, 3), labels, strict=True):
            lr.answer(v, lab)
        label = lr.label(0)
        assert label.value == "a" and label.source == "predicted"  # noqa: PT018
        assert label.confidence is not None
        return label.confidence

    all_agree, one_against, two_against = (
        conf(("a", "a", "a")),
        conf(("a", "a", "b")),
        conf(("a", "b", "c")),
    )
    assert all_agree == 1.0
    assert all_agree > one_against > two_against > 0.0
    # Weights 1/d²: 1 against 1/4 + 1/4 → share 1 / 1.5
    assert two_against == pytest.approx(round(1 / 1.5, 2))


def test_human_labels_win_and_have_full_confidence() -> None:
    lr = _learner(budget=0.5)
    for x in _line(0.0, 0.1):
        lr.insert(x)
    lr.answer(0, "mug")
    lr.answer(1, "cup")  # a correction of an object never asked about
    assert lr.label(1) == Label("cup", "human", 1.0)
    assert lr.label(0) == Label("mug", "human", 1.0)


def test_incremental_labels_equal_a_rebuild_after_answers_relabels_and_undos() -> None:
    X, y = make_stream(300, 16, n_classes=5, seed=4)
    rng = np.random.default_rng(1)
    lr = ActiveLearner(ExemplarClusterer(omega=3), budget=0.1, k=3)
    for x in X:
        ins = lr.insert(x)
        if ins.ask and rng.random() < 0.8:  # some questions stay open
            lr.answer(ins.vertex, f"c{y[ins.vertex]}")
    human = sorted(lr.human_labels())
    for v in rng.choice(human, size=5, replace=False).tolist():
        lr.answer(v, "other")  # relabel
    for v in rng.choice(human, size=5, replace=False).tolist():
        lr.forget(v)  # undo
    for v in rng.choice(len(X), size=5, replace=False).tolist():
        lr.answer(v, f"c{y[v]}")  # corrections anywhere
    assert lr.labels() == brute_force_labels(lr)


def test_changes_report_exactly_what_changed() -> None:
    X, y = make_stream(200, 8, n_classes=4, seed=2)
    lr = ActiveLearner(ExemplarClusterer(omega=3), budget=0.1)
    seen = [lr.insert(x).label for x in X]
    for v in lr.unanswered():
        before = lr.labels()
        changes = lr.answer(v, f"c{y[v]}")
        after = lr.labels()
        assert {c.vertex for c in changes} == {u for u in range(len(X)) if before[u] != after[u]}
        assert all(after[c.vertex] == c.new and before[c.vertex] == c.old for c in changes)
    assert seen[0].source == "pending"


def test_predict_reads_without_inserting() -> None:
    lr = _learner(budget=0.5, k=1)
    for x in _line(0.0, 10.0):
        lr.insert(x)
    lr.answer(0, "near")
    lr.answer(1, "far")
    assert lr.predict(np.array([8.0])).value == "far"
    assert len(lr) == 2


def test_the_controller_survives_a_restart() -> None:
    X, y = make_stream(150, 8, n_classes=3, seed=5)
    lr = ActiveLearner(ExemplarClusterer(omega=3), budget=0.15)
    for x in X[:100]:
        ins = lr.insert(x)
        if ins.ask:
            lr.answer(ins.vertex, f"c{y[ins.vertex]}")
    back = ActiveLearner.from_state(lr.get_state())
    assert back.threshold == lr.threshold
    for x in X[100:]:
        a, b = lr.insert(x), back.insert(x)
        assert (a.queries, a.label) == (b.queries, b.label)


def test_value_is_the_distance_to_the_nearest_answer_times_what_it_stands_for() -> None:
    lr = _learner(budget=0.5, k=3)
    for x in _line(0.0, 0.01, 0.02, 0.03, 9.0, 9.01):
        lr.insert(x)
    stands = Counter(lr.represented_by(v) for v in range(6))
    weight = [math.sqrt(1 + stands[v]) for v in range(6)]
    assert weight != [1.0] * 6  # some question stands for later objects
    assert [lr.value(v) for v in range(6)] == [FIRST * w for w in weight]  # none answered
    lr.answer(0, "near")
    theta = lr.threshold
    for v in range(1, 6):
        x = float(lr.clusterer.features()[v, 0])
        assert lr.value(v) == pytest.approx(min(x / theta, FIRST) * weight[v])
    assert lr.value(0) == 0.0  # answered
    lr.answer(4, "far")
    assert lr.value(5) == pytest.approx(0.01 / theta * weight[5])


def test_each_object_stands_with_the_nearest_object_asked_before_it() -> None:
    X, _ = make_stream(400, 8, n_classes=4, seed=5)
    lr = _learner(budget=0.2, k=3)
    covered: list[int] = []
    for v, x in enumerate(X):
        asked = lr.insert(x).ask
        if asked or not covered:
            assert lr.represented_by(v) == -1
        else:
            d = np.abs(X[covered] - x).sum(axis=1)
            nearest = min(u for u, du in zip(covered, d, strict=True) if du == d.min())
            assert lr.represented_by(v) == nearest
        if asked:
            covered.append(v)
    back = ActiveLearner.from_state(lr.get_state())
    assert [back.value(v) for v in range(400)] == [lr.value(v) for v in range(400)]


@pytest.mark.parametrize(
    "kwargs", [{"budget": 0.0}, {"budget": 1.5}, {"k": 0}, {"uncertainty": 1.0}, {"rate": 0.0}]
)
def test_parameters_out_of_range_are_refused(kwargs: dict[str, float]) -> None:
    with pytest.raises(InvalidParameterError):
        _learner(**kwargs)

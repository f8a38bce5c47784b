"""Renaming and merging human labels: every label derived from them follows, state round-trips."""

from __future__ import annotations

import numpy as np
import pytest

from oscl_core import ActiveLearner, ExemplarClusterer, InvalidInputError, Label, Learner
from oscl_core.labelling.learner import GraphPropagation


def _points(seed: int = 0) -> list[np.ndarray]:
    """Three tight groups on a line: near 0, near 10, near 20."""
    rng = np.random.default_rng(seed)
    return [np.array([10.0 * (i % 3) + rng.normal(0, 0.1)]) for i in range(30)]


def _center_copy() -> Learner:
    lr = Learner(ExemplarClusterer(omega=3, dtype="float64"))
    for x in _points():
        lr.insert(x)
    return lr


def _active() -> ActiveLearner:
    lr = ActiveLearner(ExemplarClusterer(omega=3, dtype="float64"), budget=0.2)
    for x in _points():
        lr.insert(x)
    return lr


def test_center_copy_a_merge_relabels_the_centers_and_their_satellites() -> None:
    lr = _center_copy()
    centers = sorted({lr.clusterer.center_of(v) for v in range(len(lr))})
    assert len(centers) >= 3
    for i, c in enumerate(centers):
        lr.answer(c, ["c1", "C1", "tram"][i % 3])
    before = lr.labels()
    assert any(b.value == "c1" and b.source == "propagated" for b in before)

    changes = lr.rename({"c1": "C1"})

    after = lr.labels()
    want = [Label("C1", b.source) if b.value == "c1" else b for b in before]
    assert after == want
    assert {c.vertex for c in changes} == {v for v, b in enumerate(before) if b.value == "c1"}
    assert all(c.new == after[c.vertex] for c in changes)
    assert sorted(set(lr.human_labels().values())) == ["C1", "tram"]
    # The state holds the new names: a reloaded learner gives the same labels.
    assert Learner.from_state(lr.get_state()).labels() == after


def test_a_rename_that_changes_nothing_returns_nothing_and_bad_names_are_refused() -> None:
    lr = _center_copy()
    lr.answer(lr.clusterer.center_of(0), "car")
    assert lr.rename({"bus": "tram"}) == ()
    assert lr.rename({"car": "car"}) == ()
    with pytest.raises(InvalidInputError):
        lr.rename({"car": "  "})
    assert set(lr.human_labels().values()) == {"car"}  # a refusal changes nothing


def test_graph_propagation_rename_is_lazy_like_an_answer() -> None:
    lr = Learner(ExemplarClusterer(omega=3, dtype="float64"), GraphPropagation())
    for x in _points():
        lr.insert(x)
    lr.answer(0, "a")
    lr.refresh()
    assert lr.rename({"a": "b"}) == ()
    changes = lr.refresh()
    assert changes
    assert {c.new.value for c in changes} == {"b"}


def test_active_a_merge_recounts_the_votes_and_round_trips() -> None:
    lr = _active()
    # Two spellings of one kind answered side by side, and another kind.
    lr.answer(0, "car")
    lr.answer(3, "Car")
    lr.answer(1, "tram")
    before = lr.labels()
    assert any(b.value == "car" and b.confidence is not None and b.confidence < 1 for b in before)

    changes = lr.rename({"car": "Car"})

    after = lr.labels()
    assert {lab.value for lab in after} == {"Car", "tram"}
    for b, a in zip(before, after, strict=True):
        assert a.source == b.source
        assert a.value == ("Car" if b.value == "car" else b.value)
        if b.value in ("car", "Car") and a.source == "predicted":
            assert a.confidence is not None
            assert b.confidence is not None
            assert a.confidence >= b.confidence  # the two spellings' votes now agree
    assert {c.vertex for c in changes} == {
        v for v, (b, a) in enumerate(zip(before, after, strict=True)) if a != b
    }
    restored = ActiveLearner.restore(
        lr.clusterer, lr.human_labels(), lr.queried(), lr.controller_state(), **lr.get_params()
    )
    assert restored.labels() == after
    # New answers vote with the merged label as one.
    more = lr.answer(6, "Car")
    assert all(c.new.value in ("Car", "tram") for c in more)

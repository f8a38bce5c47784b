from __future__ import annotations

import numpy as np
import pytest

from oscl_core import (
    ExemplarClusterer,
    GraphPropagation,
    Label,
    Learner,
    OnlineStarClustering,
)


def exemplar_learner() -> Learner:
    return Learner(ExemplarClusterer(omega=1, dtype="float64", xi=0.0))


def test_answers_arrive_late_and_in_any_order() -> None:
    lr = exemplar_learner()
    for x in (0.0, 0.1, 5.0, 5.1):  # 0 and 3 become centers (asked), 1 and 2 satellites
        lr.insert([x])
    assert lr.unanswered() == [0, 3]
    assert lr.label(2) == Label(None, "pending")
    changes = lr.answer(3, "mug")  # the later query first
    assert [(c.vertex, c.new) for c in changes] == [
        (2, Label("mug", "propagated")),
        (3, Label("mug", "human")),
    ]
    lr.answer(0, "cup")
    assert [lr.label(v).value for v in range(4)] == ["cup", "cup", "mug", "mug"]
    assert lr.unanswered() == []


def test_labels_follow_moves_at_once_and_insert_reports_them() -> None:
    lr = exemplar_learner()
    for x in (0.0, 0.1, 5.0):
        lr.insert([x])
    lr.answer(0, "cup")
    assert lr.label(2) == Label("cup", "propagated")
    ins = lr.insert([5.1])  # new center 3 steals 2: its label becomes pending at once
    assert ins.ask
    assert ins.label == Label(None, "pending")
    assert [(c.vertex, c.old, c.new) for c in ins.changes] == [
        (2, Label("cup", "propagated"), Label(None, "pending"))
    ]


def test_a_human_label_is_never_overwritten_by_propagation() -> None:
    lr = exemplar_learner()
    for x in (0.0, 0.1, 5.0):
        lr.insert([x])
    lr.answer(0, "cup")
    lr.answer(2, "bowl")  # correction of a satellite
    lr.insert([5.1])  # 2 moves to the new center 3
    lr.answer(3, "mug")
    assert lr.label(2) == Label("bowl", "human")
    assert lr.label(0) == Label("cup", "human")
    assert lr.label(1) == Label("cup", "propagated")


def test_forget_undoes_an_answer_and_derived_labels_follow() -> None:
    lr = exemplar_learner()
    for x in (0.0, 0.1):
        lr.insert([x])
    lr.answer(0, "cup")
    changes = lr.forget(0)
    assert [(c.vertex, c.new) for c in changes] == [
        (0, Label(None, "pending")),
        (1, Label(None, "pending")),
    ]
    assert lr.forget(0) == ()
    lr.answer(0, "mug")  # relabel
    assert lr.label(1) == Label("mug", "propagated")


def test_dissolved_center_keeps_its_human_label() -> None:
    lr = Learner(ExemplarClusterer(omega=3, tau_omega=50.0, tau_q=1e-6, dtype="float64", xi=0.0))
    for x in (0.0, 10.0, 10.1, 10.2):
        lr.insert([x])
    lr.answer(0, "wall")
    ins = lr.insert([10.15])  # 0 is dissolved into the new center 4
    assert [d.center for d in ins.event.dissolved] == [0]
    assert lr.label(0) == Label("wall", "human")
    assert {c.vertex for c in ins.changes} == {1, 2, 3}  # their center's label went away


def test_graph_propagation_spreads_labels_over_the_osc_graph() -> None:
    lr = Learner(OnlineStarClustering(theta=1.0, dtype="float64", xi=0.0), GraphPropagation())
    for x in (0.0, 0.5, 0.9, 5.0, 5.4):
        ins = lr.insert([x])
        for v in ins.queries:
            lr.answer(v, "left" if x < 3 else "right")
    assert [lr.label(v).value for v in range(5)] == ["left"] * 3 + ["right"] * 2
    assert lr.label(1).source in ("human", "propagated")
    lr.refresh()
    assert lr.answer(1, "middle") == ()  # global propagation is lazy: no changes yet
    changes = lr.refresh()  # … they come, once, from the refresh
    assert any(c.vertex == 1 and c.new == Label("middle", "human") for c in changes)
    assert lr.refresh() == ()


def test_graph_propagation_between_refreshes_uses_one_eq6_step() -> None:
    lr = Learner(
        OnlineStarClustering(theta=1.0, dtype="float64", xi=0.0),
        GraphPropagation(refresh_every=100),
    )
    lr.insert([0.0])
    lr.answer(0, "left")
    ins = lr.insert([0.5])  # not in the last run: estimated from its neighbour 0
    assert ins.label == Label("left", "propagated")
    assert lr.insert([9.0]).label == Label(None, "pending")  # no labelled neighbour


def test_state_survives_numpy_savez(tmp_path) -> None:
    lr = exemplar_learner()
    for x in (0.0, 0.1, 5.0, 5.1):
        lr.insert([x])
    lr.answer(3, "mug")
    np.savez(tmp_path / "state.npz", **lr.get_state())
    with np.load(tmp_path / "state.npz", allow_pickle=False) as z:
        loaded = Learner.from_state(dict(z))
    assert loaded.labels() == lr.labels()
    assert loaded.human_labels() == {3: "mug"}


def test_labels_of_a_state_with_human_label_out_of_range_are_refused() -> None:
    from oscl_core import StateError

    lr = exemplar_learner()
    lr.insert([0.0])
    state = lr.get_state()
    state["learner.human_vertex"] = np.array([7])
    state["learner.human_label"] = np.array(["x"])
    with pytest.raises(StateError):
        Learner.from_state(state)


def test_a_recluster_cascade_reports_the_dissolved_centers_old_labels() -> None:
    # The cascade of test_exemplar_rules: A (1) passes through B (2) into v (9).
    from tests.core.cluster.test_exemplar_rules import from_graph, make

    g = from_graph(
        make(3), [0.0, 10.0, 12.5, 0.5, 13.5, 13.6, 14.6, 0.6, 0.7], [0, 1, 2, 0, 1, 1, 2, 0, 0]
    )
    lr = Learner(g)
    lr.answer(2, "b")  # B is labelled, A is not
    ins = lr.insert([14.0])
    changes = {c.vertex: (c.old, c.new) for c in ins.changes}
    assert changes[6] == (Label("b", "propagated"), Label(None, "pending"))
    assert 1 not in changes  # A was pending and is pending (its new center 9 is unanswered)
    assert 2 not in changes  # B keeps its human label although it was dissolved
    lr.answer(9, "v")
    assert lr.label(1) == Label("v", "propagated")


def test_osc_rejects_a_threshold_that_would_link_dissimilar_vertices() -> None:
    from oscl_core import InvalidParameterError

    for theta in (0.0, -0.5):
        with pytest.raises(InvalidParameterError):
            OnlineStarClustering(theta=theta)

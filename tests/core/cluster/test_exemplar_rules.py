"""Tiny hand-computed streams: the exact roles and assignments after each rule of Algorithm 1."""

from __future__ import annotations

import json

import numpy as np
import pytest

from oscl_core import ExemplarClusterer, Role
from oscl_core.cluster._store import RowStore

# ω_t = ω from the first insertion on (τ_ω large), and q_t ≈ 0 (τ_q tiny: every center
# is selected) or q_t = q (τ_q large), so that each rule can be set up by hand.
FIXED_OMEGA = 50.0


def make(omega: int, q: float = 0.9, tau_q: float = 1e-6, **kw: object) -> ExemplarClusterer:
    return ExemplarClusterer(
        omega=omega, q=q, tau_omega=FIXED_OMEGA, tau_q=tau_q, dtype="float64", xi=0.0, **kw
    )


def from_graph(oc: ExemplarClusterer, X: list[float], center: list[int]) -> ExemplarClusterer:
    """A clusterer holding exactly the given 1-D graph (stored distances recomputed)."""
    arr = np.asarray(X, dtype=np.float64)[:, None]
    c = np.asarray(center)
    stored = np.where(c == np.arange(len(c)), np.nan, np.abs(arr[:, 0] - arr[c, 0]))
    state = oc.get_state()
    state.update(X=arr, center=c, stored=stored, queried=c == np.arange(len(c)))
    return type(oc).from_state(state)


def test_start_up_first_vertex_is_a_center_and_the_second_its_satellite() -> None:
    oc = ExemplarClusterer(dtype="float64", xi=0.0)
    e0 = oc.insert([0.0])
    e1 = oc.insert([100.0])  # however far: ω_t = 1 but c_max has no satellite to mark
    assert (e0.role, e0.center, e0.queries) == (Role.CENTER, 0, (0,))
    assert (e1.role, e1.center, e1.queries) == (Role.SATELLITE, 0, ())
    assert oc.stored_similarity(1) == pytest.approx(1 / 100.0)


def test_no_cluster_while_average_size_is_not_above_omega() -> None:
    # ω_t = 3: t must exceed 3·C. With one center, insertion t = 3 cannot create one
    # even though it would mark both satellites.
    oc = make(3)
    for x in (0.0, 10.0, 10.1):
        oc.insert([x])
    assert oc.partition().tolist() == [0, 0, 0]
    e = oc.insert([10.2])  # t = 4 > 3: marks 1 and 2 (K = 2), but K + 1 = 3 is not > 3
    assert (e.role, e.center, e.moved) == (Role.SATELLITE, 0, ())
    assert oc.partition().tolist() == [0, 0, 0, 0]


def test_marking_creates_a_cluster_and_recluster_dissolves_the_emptied_center() -> None:
    oc = make(3)
    for x in (0.0, 10.0, 10.1, 10.2):
        oc.insert([x])
    e = oc.insert([10.15])  # marks 1, 2, 3 (each closer to v than to 0): K + 1 = 4 > 3
    assert (e.role, e.center, e.queries) == (Role.CENTER, 4, (4,))
    assert [(m.vertex, m.source, m.target) for m in e.moved] == [(1, 0, 4), (2, 0, 4), (3, 0, 4)]
    # c_max = 0 lost its satellites: size 1 < ω_t = 3, so it joins the closest center, 4.
    assert [(d.center, d.target) for d in e.dissolved] == [(0, 4)]
    assert oc.partition().tolist() == [4, 4, 4, 4, 4]
    assert oc.stored_similarity(0) == pytest.approx(1 / 10.15)
    assert oc.stored_similarity(1) == pytest.approx(1 / 0.15)


def test_marking_uses_the_stored_satellite_center_similarity() -> None:
    # Eq. (8) compares with s(u, ĉ) as stored on u; ω = 1 so one mark suffices.
    oc = ExemplarClusterer(omega=1, dtype="float64", xi=0.0)
    for x in (0.0, 0.1, 5.0, 5.1):
        oc.insert([x])
    assert oc.satellites(3) == [2]  # 2 was 5.0 from 0 but 0.1 from 3
    e = oc.insert([0.05])  # 1 is 0.1 from its center 0 and 0.05 from v: marked
    assert (e.role, [m.vertex for m in e.moved]) == (Role.CENTER, [1])
    assert oc.satellites(4) == [1]


def test_a_rejected_cluster_leaves_every_marked_satellite_in_place() -> None:
    oc = make(3, q=0.9, tau_q=FIXED_OMEGA)
    g = from_graph(oc, [0.0, 10.0, 10.5, 0.2, 0.3, 0.4], [0, 1, 1, 0, 0, 0])
    before = g.partition().copy()
    e = g.insert([10.4])  # marks 2 (0.1 < 0.5) only: K + 1 = 2 ≤ ω_t = 3
    assert (e.role, e.center, e.moved, e.dissolved) == (Role.SATELLITE, 1, (), ())
    assert g.partition()[:6].tolist() == before.tolist()
    assert g.stored_similarity(2) == pytest.approx(1 / 0.5)  # unchanged


def test_recluster_cascade_in_id_order() -> None:
    # Z = 0 (x 0) with 3, 7, 8; A = 1 (x 10) with 4, 5; B = 2 (x 12.5) with 6; v = 9 at 14.
    oc = make(3)
    X = [0.0, 10.0, 12.5, 0.5, 13.5, 13.6, 14.6, 0.6, 0.7]
    g = from_graph(oc, X, [0, 1, 2, 0, 1, 1, 2, 0, 0])
    e = g.insert([14.0])
    assert (e.role, e.center) == (Role.CENTER, 9)
    # v steals 4 and 5 from A and 6 from B (K = 3, K + 1 > 3).
    # Recluster candidates in id order: Z (size 4, kept), A (now size 1: joins its
    # closest center B at 2.5), then B (size 2 after receiving A: joins v at 1.5,
    # taking A along).
    # Events are net: A passed through B but is reported as dissolved into v, where it is.
    assert [(d.center, d.target) for d in e.dissolved] == [(1, 9), (2, 9)]
    assert [(m.vertex, m.source, m.target) for m in e.moved] == [(4, 1, 9), (5, 1, 9), (6, 2, 9)]
    assert g.partition().tolist() == [0, 9, 9, 0, 9, 9, 9, 0, 0, 9]
    assert g.stored_similarity(1) == pytest.approx(1 / 4.0)  # re-measured to its new center
    assert g.stored_similarity(2) == pytest.approx(1 / 1.5)
    assert g.centers().tolist() == [0, 9]
    assert [g.cluster_size(c) for c in (0, 9)] == [4, 6]
    assert list(g.iter_clusters()) == [(0, [3, 7, 8]), (9, [1, 2, 4, 5, 6])]


def test_ties_keep_both_centers_and_the_lowest_id_is_c_max() -> None:
    oc = make(2, q=0.9, tau_q=FIXED_OMEGA)
    g = from_graph(oc, [0.0, 2.0, -0.1, 2.1, -0.2, 2.2], [0, 1, 0, 1, 0, 1])
    e = g.insert([1.0])  # exactly 1.0 from both centers
    assert (e.role, e.center, e.selected) == (Role.SATELLITE, 0, 2)


def test_fraction_selection_examines_floor_q_times_c_centers() -> None:
    X = [0.0, 10.0, 20.0, 30.0, 0.1, 10.1, 20.1, 30.1]
    center = [0, 1, 2, 3, 0, 1, 2, 3]
    ratio = from_graph(make(2, q=0.9, tau_q=FIXED_OMEGA), X, center)
    fraction = from_graph(make(2, q=0.5, tau_q=FIXED_OMEGA, selection="fraction"), X, center)
    assert ratio.insert([4.0]).selected == 1  # 6.0 is not < 4.0 / 0.9
    assert fraction.insert([4.0]).selected == 2  # ⌊0.5 · 4⌋ centers, nearest first


def test_schedules_follow_the_code() -> None:
    oc = ExemplarClusterer()
    assert oc.omega_t(0) == 1  # the 1e-52 keeps the ceiling at 1 on the first insertion
    assert [oc.omega_t(i) for i in (1, 204, 205, 16094, 16095)] == [1, 1, 2, 24, 25]
    assert oc.q_t(5000) == pytest.approx(0.9 * (1 - np.exp(-1.0)))


def test_params_survive_the_state_round_trip() -> None:
    oc = make(4, q=0.7, selection="fraction", prune=False)
    state = oc.get_state()
    params = json.loads(str(state["params"]))
    assert params["omega"] == 4
    assert params["selection"] == "fraction"
    assert params["prune"] is False
    assert type(oc).from_state(state).get_params() == oc.get_params()


def test_from_state_adopts_a_row_store_without_copying_it() -> None:
    rng = np.random.default_rng(3)
    oc = ExemplarClusterer(dtype="float32", omega=3)
    for x in rng.normal(size=(40, 6)):
        oc.insert(x)
    state = oc.get_state()
    store = RowStore(6, np.dtype(np.float32), 40)
    for x in state["X"]:
        store.append(x)
    loaded = ExemplarClusterer.from_state({**state, "X": store})
    copied = ExemplarClusterer.from_state(state)
    assert np.shares_memory(loaded.features(), store.view())
    assert not np.shares_memory(copied.features(), state["X"])
    nxt = rng.normal(size=(10, 6))
    assert [loaded.insert(x) for x in nxt] == [copied.insert(x) for x in nxt]
    # A store of another dtype is copied into one of the clusterer's.
    wide = RowStore(6, np.dtype(np.float64), 40)
    wide.extend(state["X"].astype(np.float64))
    assert ExemplarClusterer.from_state({**state, "X": wide}).features().dtype == np.float32

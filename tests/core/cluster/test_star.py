from __future__ import annotations

import numpy as np
import pytest

from oscl_core import Dissolved, OnlineStarClustering, Promoted, Role, UnknownVertexError
from oscl_core.cluster.star import _StdPriorityQueue


def osc(theta: float = 1.0) -> OnlineStarClustering:
    return OnlineStarClustering(theta=theta, dtype="float64", xi=0.0)  # edge iff L1 < 1/θ


def test_isolated_vertices_are_centers_and_neighbours_join_the_highest_degree() -> None:
    g = osc()
    assert g.insert([0.0]).queries == (0,)
    e = g.insert([0.5])
    assert (e.role, e.center, e.queries) == (Role.SATELLITE, 0, ())
    e = g.insert([5.0])
    assert (e.role, e.queries) == (Role.CENTER, (2,))
    assert g.partition().tolist() == [0, 0, 2]
    assert g.neighbours(0) == {1: pytest.approx(2.0)}


def test_a_satellite_with_a_higher_degree_breaks_its_center() -> None:
    g = osc()
    g.insert([0.0])
    g.insert([0.8])  # satellite of 0, both of degree 1
    e = g.insert([1.6])  # linked to 1 only: 1 now has degree 2 > deg(0) = 1
    assert e.promoted == (Promoted(1, 0),)
    assert e.dissolved == (Dissolved(0, 1, pytest.approx(1 / 0.8)),)
    assert (e.role, e.center, e.queries) == (Role.SATELLITE, 1, (1,))
    assert g.partition().tolist() == [1, 1, 1]
    assert g.n_queries == 2  # 0 was a center once: it stays counted (paper Sec. IV-C)


def test_fast_delete_restores_the_star_cover() -> None:
    g = osc()
    for x in (0.0, 0.8, 1.6):
        g.insert([x])
    e = g.delete(1)
    assert g.centers().tolist() == [0, 2]
    assert e.queries == (2,)
    with pytest.raises(UnknownVertexError, match="deleted"):
        g.role(1)
    e = g.insert([0.85])  # linked to 0 and 2 (not to the deleted 1): degree 2 beats both
    assert 1 not in g.neighbours(3)
    assert (e.role, [d.center for d in e.dissolved]) == (Role.CENTER, [0, 2])
    assert g.partition().tolist() == [3, -1, 3, 3]
    loaded = OnlineStarClustering.from_state(g.get_state())
    assert loaded.partition().tolist() == g.partition().tolist()
    assert loaded.neighbours(3) == g.neighbours(3)


def test_priority_queue_follows_libstdcxx_for_equal_keys() -> None:
    # std::priority_queue<int-like> pushing keys 1,1,2,1,2 (ids 0..4) pops ids in
    # the order libstdc++'s sift-up/adjust-heap yields: 2, 4, 0, 3, 1.
    # (Both sequences were printed by a std::priority_queue compiled with g++ 12.)
    q = _StdPriorityQueue()
    for vid, key in enumerate([1, 1, 2, 1, 2]):
        q.push(key, vid)
    assert [q.pop() for _ in range(5)] == [2, 4, 0, 3, 1]
    r = _StdPriorityQueue()
    for vid, key in enumerate([3, 1, 3, 2, 3, 1, 2, 3, 1, 1, 2]):
        r.push(key, vid)
    r.pop()
    r.push(3, 11)
    r.push(1, 12)
    assert [r.pop() for _ in range(len(r))] == [2, 4, 11, 7, 6, 10, 3, 12, 5, 1, 9, 8]


def test_threshold_graph_edges_are_strictly_above_theta() -> None:
    g = osc(theta=1.0)
    g.insert([0.0])
    g.insert([1.0])  # s = 1/1 = θ: no edge (Galaxy uses >)
    assert g.degree(0) == 0
    assert g.partition().tolist() == [0, 1]
    u, v, w = g.edges()
    assert u.size == 0
    assert v.size == 0
    assert w.size == 0
    assert np.isinf(
        OnlineStarClustering(theta=1.0, xi=0.0).kernel.similarity(np.zeros(1), np.zeros((1, 1)))
    )[0]

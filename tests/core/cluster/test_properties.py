"""Invariants after every insertion, on streams drawn by hypothesis."""

from __future__ import annotations

import io

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from oscl_core import ExemplarClusterer, Learner, OnlineStarClustering, Role
from tests.core.cluster.reference_exemplar import reference_partitions

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# Small integer coordinates: distances are exact in float64 (so every backend and the
# naive reference agree bit for bit) and ties are frequent (so tie rules are exercised).
int_streams = st.integers(2, 4).flatmap(
    lambda d: arrays(
        np.float64,
        st.tuples(st.integers(1, 40), st.just(d)),
        elements=st.integers(-6, 6).map(float),
    )
)
params = st.fixed_dictionaries(
    {
        "omega": st.integers(1, 5),
        "q": st.sampled_from([0.3, 0.9, 1.0]),
        "tau_omega": st.sampled_from([2e-4, 0.05, 50.0]),
        "tau_q": st.sampled_from([2e-4, 0.05, 50.0]),
    }
)


def check_star_invariants(oc: ExemplarClusterer | OnlineStarClustering) -> None:
    part = oc.partition()
    centers = set(oc.centers().tolist())
    n = len(oc)
    assert centers == {v for v in range(n) if part[v] == v}
    members: list[int] = []
    for c in centers:
        sats = oc.satellites(c)
        assert all(part[u] == c and u not in centers for u in sats)
        members += sats
    assert sorted(members) == sorted(set(range(n)) - centers)  # exactly one center each
    X = oc.features()
    for u in set(range(n)) - centers:  # stored similarity == recomputed, bit for bit
        recomputed = oc.kernel.dissimilarity(X[part[u]], X, np.array([u]))[0]
        assert oc.stored_similarity(u) == (np.inf if recomputed == 0 else 1.0 / recomputed)


@SETTINGS
@given(X=int_streams, p=params)
def test_exemplar_invariants_and_the_naive_reference(X: np.ndarray, p: dict) -> None:
    oc = ExemplarClusterer(**p, dtype="float64", xi=0.0)
    for x, ref in zip(
        X, reference_partitions(X, p["omega"], p["q"], p["tau_omega"], p["tau_q"]), strict=True
    ):
        oc.insert(x)
        check_star_invariants(oc)
        assert oc.partition().tolist() == ref


@SETTINGS
@given(X=int_streams, p=params)
def test_pruning_and_backends_never_change_the_graph(X: np.ndarray, p: dict) -> None:
    variants = [
        ExemplarClusterer(**p, dtype="float64", xi=0.0),
        ExemplarClusterer(**p, dtype="float64", xi=0.0, prune=False),
        ExemplarClusterer(**p, dtype="float64", xi=0.0, backend="numpy"),
    ]
    for x in X:
        events = [oc.insert(x) for oc in variants]
        assert events[0] == events[1] == events[2]


@SETTINGS
@given(X=int_streams, theta=st.sampled_from([0.1, 0.2, 0.5]))
def test_osc_star_cover_invariants(X: np.ndarray, theta: float) -> None:
    osc = OnlineStarClustering(theta=theta, dtype="float64", xi=0.0)
    for x in X:
        e = osc.insert(x)
        check_star_invariants(osc)
        part = osc.partition()
        for c in osc.centers().tolist():  # no two centers are adjacent
            assert not any(part[u] == u for u in osc.neighbours(c))
        for u in range(len(osc)):  # a satellite is adjacent to its dominant center
            if part[u] != u:
                assert part[u] in osc.neighbours(u)
        assert all(osc.queried()[q] for q in e.queries)


@SETTINGS
@given(X=int_streams, p=params, answer_every=st.integers(1, 4), data=st.data())
def test_learner_labels_follow_the_graph_and_humans_win(
    X: np.ndarray, p: dict, answer_every: int, data: st.DataObject
) -> None:
    lr = Learner(ExemplarClusterer(**p, dtype="float64", xi=0.0))
    asked: list[int] = []
    for step, x in enumerate(X):
        ins = lr.insert(x)
        asked += ins.queries
        if step % answer_every == 0 and asked:  # answers arrive late and out of order
            v = asked.pop(data.draw(st.integers(0, len(asked) - 1)))
            lr.answer(v, f"class{int(X[v].sum()) % 3}")
        if step % 5 == 3:  # a human correction on some satellite
            lr.answer(step, "corrected")
        human = lr.human_labels()
        part = lr.clusterer.partition()
        assert lr.labels() == [lr.label(u) for u in range(len(lr))]
        for u in range(len(lr)):
            lab = lr.label(u)
            if u in human:
                assert (lab.value, lab.source) == (human[u], "human")
            elif part[u] in human:
                assert (lab.value, lab.source) == (human[int(part[u])], "propagated")
            else:
                assert (lab.value, lab.source) == (None, "pending")


@SETTINGS
@given(X=int_streams, p=params, split=st.integers(0, 40))
def test_save_load_is_the_identity(X: np.ndarray, p: dict, split: int) -> None:
    split = min(split, len(X))
    lr = Learner(ExemplarClusterer(**p, dtype="float64", xi=0.0))
    for step, x in enumerate(X[:split]):
        ins = lr.insert(x)
        if ins.ask and step % 2 == 0:
            lr.answer(ins.vertex, "a" if x[0] > 0 else "b")
    buf = io.BytesIO()
    np.savez(buf, **lr.get_state())
    buf.seek(0)
    with np.load(buf, allow_pickle=False) as z:
        loaded = Learner.from_state({k: z[k] for k in z.files})
    for a, b in ((lr, loaded),):
        assert np.array_equal(a.clusterer.partition(), b.clusterer.partition())
        assert a.labels() == b.labels()
        assert a.clusterer.queried().tolist() == b.clusterer.queried().tolist()
    for x in X[split:]:  # and both continue identically
        assert lr.insert(x) == loaded.insert(x)
    assert [lr.label(v) for v in range(len(lr))] == [loaded.label(v) for v in range(len(lr))]
    assert all(loaded.clusterer.role(v) in (Role.CENTER, Role.SATELLITE) for v in range(len(lr)))

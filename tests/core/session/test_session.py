"""oscl_core.session without a database: leases, suggestions, label changes, restore."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import asdict
from datetime import UTC, datetime, timedelta
from typing import Any

import numpy as np
import pytest

from oscl_core.cluster.exemplar import ExemplarClusterer
from oscl_core.labelling.active import ActiveLearner
from oscl_core.labelling.learner import Label, Learner
from oscl_core.session import (
    SessionConflict,
    StoredQuery,
    StreamSession,
    UnknownItemError,
    restore_session,
    stored_params,
)
from oscl_core.session import changes as ch

T0 = datetime(2026, 1, 1, 12, 0, tzinfo=UTC)


class Ids:
    """Ids as a store hands them out: one counter per table."""

    def __init__(self, start: int = 1) -> None:
        self.next = {"objects": start, "queries": start}

    def __call__(self, kind: str, /) -> int:
        i = self.next[kind]
        self.next[kind] += 1
        return i


def _session(active: bool = False, omega: int = 2) -> StreamSession:
    cl = ExemplarClusterer(omega=omega, q=0.9, dtype="float32", backend="numpy")
    learner = ActiveLearner(cl, budget=0.3) if active else Learner(cl)
    return StreamSession(7, "s", learner, Ids(100))


def _vectors(n: int, seed: int = 0, dim: int = 4) -> Iterator[np.ndarray]:
    rng = np.random.default_rng(seed)
    centers = rng.uniform(0, 10, size=(4, dim))
    for i in range(n):
        yield (centers[i % 4] + rng.normal(0, 0.3, dim)).astype(np.float32)


def _fill(st: StreamSession, n: int, seed: int = 0) -> list[dict[str, Any]]:
    return [st.insert(x, T0).result for x in _vectors(n, seed)]


def _events(changes: list[ch.Change]) -> list[ch.EventRaised]:
    return [c for c in changes if isinstance(c, ch.EventRaised)]


def test_an_insertion_returns_its_rows_and_events_first_the_object() -> None:
    st = _session()
    step = st.insert(np.zeros(4, dtype=np.float32), T0)
    assert step.result["id"] == 100
    assert step.result["query_id"] == 100
    kinds = [type(c).__name__ for c in step.changes]
    assert kinds[:2] == ["ObjectInserted", "EventRaised"]
    assert [e.type for e in _events(step.changes)] == ["object.created", "query.created"]
    assert _events(step.changes)[0].data == step.result
    assert all(c.stream_id == 7 for c in step.changes)
    inserted = step.changes[0]
    assert isinstance(inserted, ch.ObjectInserted)
    assert (inserted.queried, inserted.label, inserted.at) == (True, Label(None, "pending"), T0)
    assert ch.DimensionFixed(7, 4) in step.changes


def test_a_lease_holds_until_the_given_time_and_not_a_microsecond_longer() -> None:
    st = _session()
    _fill(st, 6)
    qid = next(iter(st.open_query.values()))
    until = T0 + timedelta(seconds=30)
    q = st.check_leasable(qid, user_id=1, now=T0)
    step = st.grant(q, 1, until)
    assert step.changes == [ch.LeaseChanged(7, qid, 1, until)]
    assert step.result["lease_expires_at"] == until.isoformat()

    early = until - timedelta(microseconds=1)
    with pytest.raises(SessionConflict, match="leased by another supervisor"):
        st.answer(qid, "mug", 2, early)
    with pytest.raises(SessionConflict):
        st.check_leasable(qid, 2, early)
    found = st.best_free(2, set(), early).result
    assert found is None or found[1].id != qid
    # The holder may answer at any time; another once the lease ran out.
    assert st.best_free(2, set(), until).result is not None
    assert st.answer(qid, "mug", 2, until).result["query"]["status"] == "answered"


def test_release_frees_only_the_holders_lease() -> None:
    st = _session()
    _fill(st, 3)
    qid = next(iter(st.open_query.values()))
    st.grant(st.queries[qid], 1, T0 + timedelta(minutes=1))
    assert st.release(qid, 2).changes == []  # not the holder: nothing
    assert st.queries[qid].leased_by == 1
    assert st.release(qid, 1).changes == [ch.LeaseChanged(7, qid, None, None)]
    assert st.queries[qid].leased_by is None
    st.grant(st.queries[qid], 1, T0 + timedelta(minutes=1))
    assert st.release_held(1, keep=None) == [ch.LeaseChanged(7, qid, None, None)]


def test_the_next_query_is_the_largest_cluster_and_skips_what_is_asked() -> None:
    st = _session(omega=3)
    _fill(st, 20)
    best = st.best_free(1, set(), T0).result
    assert best is not None
    gain, q = best
    sizes = {qid: st.queries[qid].cluster_size for qid in st.open_query.values()}
    assert gain == max(sizes.values()) == q.cluster_size
    assert q.id == min(i for i, s in sizes.items() if s == gain)  # the oldest among equals
    other = st.best_free(1, {q.id}, T0).result
    assert other is not None
    assert other[1].id != q.id


def test_an_answer_propagates_and_says_so_in_its_events() -> None:
    st = _session()
    _fill(st, 12)
    qid, q = next((i, st.queries[i]) for i in st.open_query.values())
    members = [q.center, *st.clusterer.satellites(q.center)]
    step = st.answer(qid, "mug", 5, T0)
    assert step.result["changed"] == len(members)
    assert ch.QueryAnswered(7, qid, "mug", 5, T0) in step.changes
    assert ch.AnswerLogged(7, st.ids[q.center], qid, 5, "answer", "mug", T0) in step.changes
    answered, changed = [e for e in _events(step.changes) if e.type != "query.created"][:2]
    assert answered.type == "query.answered"
    assert answered.data == {
        "query_id": qid,
        "object_id": st.ids[q.center],
        "label": "mug",
        "user_id": 5,
    }
    assert changed.type == "labels.changed"
    assert changed.data["cause"] == "answer"
    assert changed.data["query_id"] == qid
    assert sorted(c["object_id"] for c in changed.data["changes"]) == sorted(
        st.ids[v] for v in members
    )
    labelled = [c for c in step.changes if isinstance(c, ch.ObjectLabelled)]
    by = {c.object_id: (c.label.source, c.by) for c in labelled}
    assert by[st.ids[q.center]] == ("human", 5)
    assert all(v == ("propagated", None) for k, v in by.items() if k != st.ids[q.center])
    with pytest.raises(SessionConflict, match="already answered"):
        st.answer(qid, "cup", 5, T0)
    with pytest.raises(UnknownItemError, match="no query 1"):
        st.answer(1, "cup", 5, T0)


def test_the_guess_of_a_query_is_the_most_similar_answered_center() -> None:
    st = _session()
    _fill(st, 16)
    first, second, *rest = list(st.open_query.values())
    assert rest, "the stream needs at least three open queries"
    st.answer(first, "mug", None, T0)
    step = st.answer(second, "cup", None, T0)
    X = st.clusterer.features()
    kernel = st.clusterer.kernel
    a, b = st.queries[first].center, st.queries[second].center
    for qid in rest:
        q = st.queries[qid]
        s = kernel.similarity(X[q.center], X, np.array([a, b], dtype=np.int64))
        want = ("mug", a) if s[0] >= s[1] else ("cup", b)
        assert q.suggestion is not None
        assert (q.suggestion.label, q.suggestion.center) == want
        assert q.suggestion.similarity == pytest.approx(float(max(s)))
    suggested = [c for c in step.changes if isinstance(c, ch.QuerySuggested)]
    assert {c.query_id for c in suggested} <= set(rest)
    assert all(c.suggested is not None and c.suggested.label == "cup" for c in suggested)


def test_undo_reopens_the_question_and_a_preannotation_is_its_guess() -> None:
    st = _session()
    _fill(st, 8)
    qid = next(iter(st.open_query.values()))
    center = st.queries[qid].center
    st.answer(qid, "mug", 3, T0)
    step = st.set_label(st.ids[center], None, 3, T0)
    assert st.queries[qid].status == "pending"
    assert st.open_query[center] == qid
    assert next(e.type for e in _events(step.changes)) == "query.reopened"
    assert step.result["object"]["label_source"] == "pending"
    with pytest.raises(SessionConflict, match="no human label to undo"):
        st.set_label(st.ids[center], None, 3, T0)
    pre = st.preannotate(st.ids[center], "bowl", 3, T0)
    s = st.queries[qid].suggestion
    assert s is not None
    assert (s.label, s.center) == ("bowl", center)
    assert np.isnan(s.similarity)
    assert pre.changes[-1] == ch.QuerySuggested(7, qid, st.suggested(s))
    assert st.public_query(st.queries[qid])["suggested"] == {
        "label": "bowl",
        "similarity": None,
        "from_object": st.ids[center],
    }


def test_an_archived_stream_and_a_budget_are_settings_with_events() -> None:
    st = _session(active=True)
    out = st.set_archived(True, T0)
    assert out[0] == ch.ArchivedChanged(7, T0)
    assert [e.type for e in _events(out)] == ["stream.archived"]
    assert st.set_archived(True, T0) == []
    [changed] = st.set_budget(0.5)
    assert isinstance(changed, ch.ParamsChanged)
    assert changed.params["learner"]["budget"] == 0.5
    with pytest.raises(SessionConflict, match="no budget"):
        _session().set_budget(0.5)


def _stored(st: StreamSession) -> tuple[Any, list[StoredQuery], dict[int, str]]:
    """What a store keeps of a session: per-vertex arrays, queries, pre-annotations."""
    cl, ids = st.clusterer, np.array(st.ids, dtype=np.int64)
    graph = type(
        "Graph",
        (),
        {
            "ids": ids,
            "center_ids": ids[cl.partition()],
            "stored": np.array([cl.stored_delta(v) for v in range(len(cl))]),
            "queried": st.learner.queried(),
            "X": np.array(cl.features()),
            "human": {st.ids[v]: lab for v, lab in st.learner.human_labels().items()},
            "represented_by": np.array(
                [
                    -1 if (u := st.active.represented_by(v)) < 0 else st.ids[u]
                    for v in range(len(cl))
                ]
                if st.active is not None
                else [-1] * len(cl),
                dtype=np.int64,
            ),
        },
    )()
    queries = []
    for q in st.queries.values():
        s = st.suggested(q.suggestion)
        queries.append(
            StoredQuery(
                q.id,
                st.ids[q.center],
                q.status,
                q.cluster_size,
                q.priority,
                None if s is None else s.label,
                None if s is None else s.similarity,
                None if s is None else s.from_object,
                q.leased_by,
                q.lease_expires,
            )
        )
    return graph, queries, {st.ids[v]: lab for v, lab in st.given.items()}


def _canon(snapshot: dict[str, Any]) -> dict[str, Any]:
    """A snapshot with NaN (no stored δ: a center) as None, so that it compares equal."""
    return {**snapshot, "stored": [None if np.isnan(d) else d for d in snapshot["stored"]]}


def _comparable(changes: list[ch.Change]) -> list[Any]:
    out = []
    for c in changes:
        d = asdict(c) if not isinstance(c, ch.ObjectInserted) else {**asdict(c), "vector": None}
        out.append((type(c).__name__, d))
    return out


@pytest.mark.parametrize("active", [False, True])
def test_a_restored_session_equals_the_original_and_continues_identically(active: bool) -> None:
    st = _session(active=active)
    xs = list(_vectors(40, seed=3))
    for x in xs[:30]:
        st.insert(x, T0)
    open_ = list(st.open_query.values())
    st.answer(open_[0], "mug", 1, T0)
    st.answer(open_[1], "cup", 1, T0)
    st.set_label(st.ids[5], "bowl", 1, T0)
    st.preannotate(st.ids[st.queries[open_[2]].center], "pan", 1, T0)
    st.grant(st.queries[open_[3]], 9, T0 + timedelta(minutes=5))

    graph, queries, given = _stored(st)
    controller = st.active.controller_state() if st.active is not None else None
    ids = Ids()
    ids.next = dict(st._ids.next)  # type: ignore[attr-defined]
    back = restore_session(
        7,
        "s",
        stored_params(st.learner),
        ids,
        graph=graph,
        queries=queries,
        given=given,
        controller=controller,
        labels=st.labels,
    )
    assert _canon(back.snapshot()) == _canon(st.snapshot())
    assert back.learner.labels() == st.learner.labels()
    assert back.given == st.given
    assert {i: st.public_query(q) for i, q in st.queries.items()} == {
        i: back.public_query(q) for i, q in back.queries.items()
    }
    assert back.answered_query == st.answered_query
    # The same next objects and answers change both alike.
    for x in xs[30:]:
        assert _comparable(back.insert(x, T0).changes) == _comparable(st.insert(x, T0).changes)
    qid = open_[3]  # leased: its lease came back too
    assert back.queries[qid].leased_by == 9
    with pytest.raises(SessionConflict):
        back.answer(qid, "mug", 2, T0)
    assert _comparable(back.answer(qid, "mug", 9, T0).changes) == _comparable(
        st.answer(qid, "mug", 9, T0).changes
    )
    assert _canon(back.snapshot()) == _canon(st.snapshot())

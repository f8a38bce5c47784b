"""A question's suggested label: read from the default learner's lists, as the full pass."""

from __future__ import annotations

import numpy as np
import pytest

from oscl_core import ActiveLearner, ExemplarClusterer
from oscl_core.evaluation.synthetic import make_stream
from oscl_core.session.queue import Suggestion
from oscl_core.session.suggest import _from_list, answered_centers, best_answered, similarities


def full_pass(lr: ActiveLearner, v: int) -> Suggestion | None:
    """The suggestion by a pass over every answer (what best_answered did before)."""
    answered = answered_centers(lr)
    if not answered:
        return None
    assert isinstance(lr.clusterer, ExemplarClusterer)
    s = similarities(lr.clusterer, v, answered)
    k = int(np.argmax(s))
    return Suggestion(lr.human_labels()[answered[k]], float(s[k]), answered[k])


def stream_with_answers(kernel: str, xi: float, duplicates: bool) -> ActiveLearner:
    X, y = make_stream(400, 16, n_classes=6, seed=3)
    if duplicates:  # identical vectors, answered below: ties of distance and similarity
        X[200:230] = X[100:130]
        X[300:310] = X[100:110]
    lr = ActiveLearner(ExemplarClusterer(omega=3, kernel=kernel, xi=xi), budget=0.15, k=3)
    rng = np.random.default_rng(5)
    for x in X:
        lr.insert(x)
        for v in lr.unanswered():
            if rng.random() < 0.5:
                lr.answer(v, f"c{y[v]}")
    if duplicates:
        for v in [*range(100, 130), *range(200, 230), *range(300, 310)]:
            lr.answer(v, f"c{y[v]}")
    # A relabel and an undo: the lists and the answers still agree.
    some = sorted(lr.human_labels())
    lr.answer(some[0], "other")
    lr.forget(some[1])
    return lr


@pytest.mark.parametrize(
    ("kernel", "xi", "duplicates", "listed"),
    [
        ("icb", 0.0, False, True),
        ("icb", 1e-6, False, True),
        ("icb", 0.0, True, True),
        # ξ so large that 1 / (d + ξ) rounds to one value: every answer ties, and
        # only the full pass knows the lowest vertex among them
        ("icb", 1e17, False, False),
        ("cosine", 0.0, False, False),  # similarity is not a function of L1
    ],
)
def test_the_suggestion_equals_the_full_pass_for_every_object(
    kernel: str, xi: float, duplicates: bool, listed: bool
) -> None:
    lr = stream_with_answers(kernel, xi, duplicates)
    assert len(lr.human_labels()) > 10
    for v in range(len(lr)):
        assert best_answered(lr, {}, v) == full_pass(lr, v), v
    # (and the lists did the work where they can: every object but the tied ones)
    read = sum(_from_list(lr, v) is not None for v in range(len(lr)))
    assert read > len(lr) // 2 if listed else read == 0


def test_no_answer_no_suggestion_and_a_preannotation_wins() -> None:
    lr = ActiveLearner(ExemplarClusterer(omega=3), budget=0.2)
    lr.insert(np.ones(4))
    assert best_answered(lr, {}, 0) is None
    lr.answer(0, "human")
    given = best_answered(lr, {0: "given"}, 0)
    assert given is not None
    assert (given.label, given.center) == ("given", 0)

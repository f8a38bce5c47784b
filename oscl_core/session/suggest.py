"""Label suggestions: the guess a query shows before anyone answers it.

The guess for a vertex is the label of the answered vertex most similar to it
under the clusterer's own kernel (the paper's method draws from answered centers
only; the default learner, which labels from the nearest answers wherever they
are, from every answer), or a pre-annotation imported for the vertex itself.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from ..cluster.exemplar import ExemplarClusterer
from ..labelling.active import ActiveLearner
from ..labelling.learner import Learner
from .queue import Suggestion

__all__ = ["answered_centers", "best_answered", "similarities"]


def answered_centers(learner: Learner | ActiveLearner) -> list[int]:
    """Where suggestions come from: answered centers (every answer, for the default
    learner)."""
    if isinstance(learner, ActiveLearner):
        return sorted(learner.human_labels())
    cl = learner.clusterer
    return [v for v in learner.human_labels() if cl.center_of(v) == v]


def similarities(
    clusterer: ExemplarClusterer, vertex: int, rows: Sequence[int] | NDArray[np.int64]
) -> NDArray[np.float64]:
    """The kernel similarity of ``vertex`` to each of ``rows``."""
    X = clusterer.features()
    return clusterer.kernel.similarity(X[vertex], X, np.asarray(rows, dtype=np.int64))


def best_answered(
    learner: Learner | ActiveLearner, given: Mapping[int, str], vertex: int
) -> Suggestion | None:
    """The label of the answered vertex most similar to ``vertex`` (a guess), or the
    pre-annotation in ``given`` for ``vertex`` itself (similarity NaN: none measured)."""
    if vertex in given:
        return Suggestion(given[vertex], float("nan"), vertex)
    answered = answered_centers(learner)
    if not answered:
        return None
    cl = learner.clusterer
    assert isinstance(cl, ExemplarClusterer)
    s = similarities(cl, vertex, answered)
    k = int(np.argmax(s))
    return Suggestion(learner.human_labels()[answered[k]], float(s[k]), answered[k])

"""Label suggestions: the guess a query shows before anyone answers it.

The guess for a vertex is the label of the answered vertex most similar to it
under the clusterer's own kernel (the paper's method draws from answered centers
only; the default learner, which labels from the nearest answers wherever they
are, from every answer), or a pre-annotation imported for the vertex itself.

With the inverse city block kernel the default learner already knows the answer:
the similarity falls as the L1 distance grows, so the most similar answer is at
the head of the vertex's k-nearest-answer list, whose distances are the kernel's
own. Reading it there spares a pass over every answer each time a question opens
(4.8 % of a writer's time at 10,000 × 42,000; ``benchmarks/long_stream.py``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from ..cluster.exemplar import ExemplarClusterer
from ..cluster.kernels import InverseCityBlock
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
    if isinstance(learner, ActiveLearner):
        listed = _from_list(learner, vertex)
        if listed is not None:
            return listed
    answered = answered_centers(learner)
    if not answered:
        return None
    cl = learner.clusterer
    assert isinstance(cl, ExemplarClusterer)
    s = similarities(cl, vertex, answered)
    k = int(np.argmax(s))
    return Suggestion(learner.human_labels()[answered[k]], float(s[k]), answered[k])


def _from_list(learner: ActiveLearner, vertex: int) -> Suggestion | None:
    """:func:`best_answered` read from ``vertex``'s nearest answers, where that gives
    the full pass's result exactly; None where it may not (another kernel, no list, or
    a tie of similarities that may reach past the list's end).

    The full pass takes the first maximum over the answers in ascending vertex order.
    s = 1 / (d + ξ) never rises with d, so the maximum is the head's, and only
    vertices at the head's similarity tie with it: inside the list, found here; past
    its end only if the list's last entry ties too (it is the nearest of the rest).
    """
    kernel = learner.clusterer.kernel
    if not isinstance(kernel, InverseCityBlock):
        return None
    idx, dist = (a[0] for a in learner.neighbour_lists([vertex]))
    filled = idx >= 0
    if not filled.any():
        return None
    d = dist[filled]
    if kernel.xi:  # (the kernel's arithmetic: d += ξ, then 1 / d)
        d = d + kernel.xi
    with np.errstate(divide="ignore"):
        s = 1.0 / d
    if filled.all() and s[-1] == s[0]:
        return None
    best = int(idx[filled][s == s[0]].min())
    return Suggestion(learner.human_labels()[best], float(s[0]), best)

"""A session's learner as stored parameters, and back.

The stored form is the clusterer's :meth:`get_params`, with the default learner's
own under ``"learner"`` (``{"kind": "active", "budget": …}``); a stream of the
paper's method has no ``"learner"`` entry.

>>> from oscl_core.labelling.active import ActiveLearner
>>> from oscl_core.cluster.exemplar import ExemplarClusterer
>>> p = stored_params(ActiveLearner(ExemplarClusterer(omega=3), budget=0.2))
>>> p["omega"], p["learner"]["kind"], p["learner"]["budget"]
(3, 'active', 0.2)
>>> type(learner_from_params(p)).__name__
'ActiveLearner'
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from ..cluster.exemplar import ExemplarClusterer
from ..labelling.active import ActiveLearner
from ..labelling.learner import Learner

__all__ = ["learner_from_params", "split_params", "stored_params"]


def stored_params(learner: Learner | ActiveLearner) -> dict[str, Any]:
    """The clusterer's parameters, and the default learner's under ``"learner"``."""
    params: dict[str, Any] = learner.clusterer.get_params()
    if isinstance(learner, ActiveLearner):
        params["learner"] = {"kind": learner.name, **learner.get_params()}
    return params


def split_params(params: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """``(clusterer parameters, the default learner's or None)`` of stored parameters."""
    clusterer = dict(params)
    learner = clusterer.pop("learner", None)  # absent: a stream of the paper's method
    if learner is None:
        return clusterer, None
    learner = dict(learner)
    if learner.pop("kind") != ActiveLearner.name:
        return clusterer, None
    return clusterer, learner


def learner_from_params(params: Mapping[str, Any]) -> Learner | ActiveLearner:
    """An empty learner with these stored parameters."""
    clusterer, active = split_params(params)
    fresh = ExemplarClusterer(**clusterer)
    return Learner(fresh) if active is None else ActiveLearner(fresh, **active)

"""The default learner's two query thresholds, steered online to a label budget.

:class:`~oscl_core.labelling.active.ActiveLearner` asks about an object when it is
*novel* (its L1 distance to the nearest object already asked about exceeds θ) or,
with a share ``uncertainty`` of the budget, when it lies almost halfway between two
differently-labelled answers (the ratio of the two distances exceeds a margin).
:class:`BudgetController` keeps both thresholds on a log scale and moves each after
every insertion so that the share of objects asked tracks its part of the budget.

Example
-------
>>> c = BudgetController()
>>> c.steer(2.0, t=1, budget=0.5, uncertainty=0.0, rate=0.05)   # sets θ's scale
False
>>> round(c.threshold, 3)   # the first distance, moved down by half a (first, 1/√1) step
1.213
"""

from __future__ import annotations

import json
import math

import numpy as np
from numpy.typing import NDArray

__all__ = ["BudgetController"]


class BudgetController:
    """θ (novelty, log L1) and the uncertainty margin (log D₁/D₂), with their steering."""

    def __init__(self) -> None:
        self.log_theta = math.nan  # set by the first distance seen
        self.log_margin = math.log(0.8)

    @property
    def threshold(self) -> float:
        """θ, an L1 distance (NaN before the first distance)."""
        return math.exp(self.log_theta) if math.isfinite(self.log_theta) else math.nan

    def steer(
        self,
        novelty: float,
        d: NDArray[np.float64] | None = None,
        codes: NDArray[np.int64] | None = None,
        *,
        t: int,
        budget: float,
        uncertainty: float,
        rate: float,
    ) -> bool:
        """Decide whether to ask about the ``t``-th object, at distance ``novelty`` from
        the nearest asked one and ``d`` from the answers (labels ``codes``; needed only
        with an ``uncertainty`` share); move each threshold toward its share.

        Robbins–Monro on log θ: E[Δ] = step · (P(score > θ) − target) is zero exactly
        when the ask rate equals the target, and the log scale makes it unit-free.
        The step starts at 1/√t (θ's first value, the first distance seen, is only a
        guess of the scale) and settles at ``rate``, which keeps tracking a stream
        whose kinds of objects change.
        """
        log_n = math.log(max(novelty, 1e-300))
        if not math.isfinite(self.log_theta):
            self.log_theta = log_n  # the scale of the first distance seen
        novel = log_n > self.log_theta
        target = budget * (1.0 - uncertainty)
        step = max(rate, 1.0 / math.sqrt(t))
        self.log_theta += step * (float(novel) - target)
        if uncertainty == 0.0 or d is None or codes is None or d.size == 0:
            return novel
        nearest = int(np.argmin(d))
        rival = d[codes != codes[nearest]]
        if rival.size == 0:
            return novel  # one label known: no boundary yet
        d2 = float(rival.min())
        margin = float(d[nearest]) / d2 if d2 > 0 else 1.0  # 1: halfway between two labels
        unsure = math.log(max(margin, 1e-300)) > self.log_margin
        step = float(unsure) - budget * uncertainty
        self.log_margin = min(0.0, self.log_margin + rate * step)
        return novel or unsure

    def state(self) -> str:
        """Both thresholds as JSON (what a store keeps of the controller)."""
        theta = self.log_theta if math.isfinite(self.log_theta) else None
        return json.dumps({"log_theta": theta, "log_margin": self.log_margin}, sort_keys=True)

    def load(self, text: str) -> None:
        """Take the thresholds back from :meth:`state`."""
        c = json.loads(text)
        self.log_theta = math.nan if c["log_theta"] is None else float(c["log_theta"])
        self.log_margin = float(c["log_margin"])

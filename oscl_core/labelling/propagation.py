"""Label propagation, Eqs. (5)–(6) of the paper (Chapelle et al., Algorithm 11.2).

Jacobi iteration over a *sparse* affinity matrix W (the OSC graph, never a
dense N × N): with μ = α/(1−α), for a labelled vertex (a center)

    y_i ← (Σ_j W_ij y_j + y_i⁽⁰⁾/μ) / (Σ_j W_ij + 1/μ + ε)            (5)

and for an unlabelled one

    y_i ← Σ_j W_ij y_j / (Σ_j W_ij + ε).                               (6)

Both rules are one vectorised step Y ← (W Y + Y⁽⁰⁾/μ) ⊘ d with
d_i = Σ_j W_ij + ε + [i labelled]/μ, whose fixed point solves the linear system
(diag(d) − W) Y = Y⁽⁰⁾/μ; the iteration converges because that matrix is
strictly diagonally dominant for ε > 0. Iteration stops when
‖Y⁽ᵗ⁺¹⁾ − Y⁽ᵗ⁾‖₂ ≤ tol (the authors' test, tol = 1e−5), with a
:class:`~oscl_core.exceptions.ConvergenceWarning` if ``max_iter`` is reached first.

Targets: ``"one-hot"`` is the paper's (1 for the vertex's class, 0 elsewhere);
``"signed"`` is the authors' LP code (+1 own class, −1 for labelled vertices of
other classes). The defaults α = 0.001, ε = 0.7 are the code's final constants.

How a :class:`~oscl_core.labelling.learner.Learner` derives labels is a :class:`Propagation`
rule, also here: :class:`CenterCopy` (the paper's method, Sec. V-C) or
:class:`GraphPropagation` (the OSC+LP baseline, :class:`LabelPropagation` over the
OSC graph).

Example
-------
>>> import numpy as np
>>> W = affinity_from_edges(3, np.array([0, 1]), np.array([1, 2]), np.array([1.0, 1.0]))
>>> LabelPropagation().fit_predict(W, np.array([0]), np.array([4])).tolist()
[4, 4, 4]
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from typing import Any, ClassVar, Protocol, Self

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from .._estimator import Estimator
from .._validation import Flag, Options, Param
from ..cluster._graph import Clusterer, StreamGraph
from ..cluster.star import OnlineStarClustering
from ..exceptions import (
    ConvergenceWarning,
    DimensionMismatchError,
    InvalidInputError,
    UnknownVertexError,
)

__all__ = [
    "CenterCopy",
    "GraphPropagation",
    "LabelPropagation",
    "Propagation",
    "affinity_from_edges",
]


def affinity_from_edges(
    n: int, u: NDArray[np.int64], v: NDArray[np.int64], w: NDArray[np.float64]
) -> sp.csr_matrix:
    """Symmetric sparse W (n × n) with W_uv = W_vu = w and a zero diagonal.

    Infinite weights (identical vectors under ICB with ξ = 0) are replaced by the
    largest finite weight, so that one duplicate pair cannot swamp the sums.
    """
    u = np.asarray(u, dtype=np.int64)
    v = np.asarray(v, dtype=np.int64)
    w = np.asarray(w, dtype=np.float64).copy()
    if not (u.shape == v.shape == w.shape):
        raise DimensionMismatchError("edge arrays u, v, w must have the same length")
    keep = u != v
    u, v, w = u[keep], v[keep], w[keep]
    finite = np.isfinite(w)
    if not finite.all():
        w[~finite] = w[finite].max() if finite.any() else 1.0
    rows = np.concatenate([u, v])
    cols = np.concatenate([v, u])
    data = np.concatenate([w, w])
    return sp.csr_matrix((data, (rows, cols)), shape=(n, n))


class LabelPropagation(Estimator):
    """Semi-supervised label propagation over a sparse graph (Eqs. 5–6).

    Parameters
    ----------
    alpha : α in (0, 1); μ = α/(1−α) weighs the clamping of labelled vertices.
    epsilon : ε > 0, the regulariser of both denominators.
    tol : convergence threshold on ‖ΔY‖₂.
    max_iter : iteration limit (a ConvergenceWarning when reached).
    targets : ``"one-hot"`` (paper) or ``"signed"`` (authors' code).
    """

    _parameter_table: ClassVar[dict[str, Param | Options | Flag]] = {
        "alpha": Param(float, 0.0, 1.0, low_open=True, high_open=True),
        "epsilon": Param(float, 0.0, low_open=True),
        "tol": Param(float, 0.0, low_open=True),
        "max_iter": Param(int, 1),
        "targets": Options(("one-hot", "signed")),
    }

    def __init__(
        self,
        alpha: float = 0.001,
        epsilon: float = 0.7,
        tol: float = 1e-5,
        max_iter: int = 1000,
        targets: str = "one-hot",
    ) -> None:
        self.alpha = alpha
        self.epsilon = epsilon
        self.tol = tol
        self.max_iter = max_iter
        self.targets = targets
        self._validate()
        self.n_iter_ = 0
        self.converged_ = False

    def _check(
        self, W: Any, labelled: NDArray[Any], classes: NDArray[Any]
    ) -> tuple[sp.csr_matrix, NDArray[np.int64], NDArray[np.int64]]:
        W = sp.csr_matrix(W, dtype=np.float64)
        n = W.shape[0]
        if W.shape != (n, n):
            raise DimensionMismatchError(f"affinity matrix must be square, got {W.shape}")
        if W.nnz and (not np.isfinite(W.data).all() or W.data.min() < 0):
            raise InvalidInputError("affinity weights must be finite and non-negative")
        lab = np.asarray(labelled, dtype=np.int64)
        cls = np.asarray(classes, dtype=np.int64)
        if lab.shape != cls.shape or lab.ndim != 1:
            raise DimensionMismatchError("labelled and classes must be 1-D and of equal length")
        if lab.size and (lab.min() < 0 or lab.max() >= n):
            raise InvalidInputError("a labelled vertex id is out of range")
        if cls.size and cls.min() < 0:
            raise InvalidInputError("class indices must be non-negative")
        return W, lab, cls

    def fit(self, W: Any, labelled: NDArray[Any], classes: NDArray[Any]) -> NDArray[np.float64]:
        """Propagate; return the converged scores ``(n, K)``, K = max class + 1."""
        W, denom, Y0, B = self._system(W, labelled, classes)
        Y = Y0.copy()
        self.converged_ = False
        it = 0
        while it < self.max_iter:
            it += 1
            Y_next = (W @ Y + B) / denom[:, None]
            step = float(np.linalg.norm(Y_next - Y))
            Y = Y_next
            if step <= self.tol:
                self.converged_ = True
                break
        self.n_iter_ = it
        if not self.converged_:
            warnings.warn(
                f"label propagation did not converge in {self.max_iter} iterations "
                f"(last step {step:.3g} > tol {self.tol:g})",
                ConvergenceWarning,
                stacklevel=2,
            )
        return np.asarray(Y)

    def fit_predict(
        self, W: Any, labelled: NDArray[Any], classes: NDArray[Any]
    ) -> NDArray[np.int64]:
        """Class index per vertex (first maximum wins); −1 where no label reached it."""
        Y = self.fit(W, labelled, classes)
        pred: NDArray[np.int64] = np.argmax(Y, axis=1).astype(np.int64)
        reached = np.abs(Y).max(axis=1) > 0.0
        pred[~reached] = -1
        return pred

    def solve(self, W: Any, labelled: NDArray[Any], classes: NDArray[Any]) -> NDArray[np.float64]:
        """The fixed point by a direct sparse solve (the oracle the iteration is tested against)."""
        from scipy.sparse.linalg import spsolve

        W, denom, Y0, B = self._system(W, labelled, classes)
        sol = spsolve((sp.diags(denom) - W).tocsc(), B)
        return np.asarray(sol).reshape(Y0.shape)

    def _system(
        self, W: Any, labelled: NDArray[Any], classes: NDArray[Any]
    ) -> tuple[sp.csr_matrix, NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """W, the denominators d, the targets Y⁽⁰⁾ and the constant term Y⁽⁰⁾/μ."""
        W, lab, cls = self._check(W, labelled, classes)
        n = W.shape[0]
        k = int(cls.max()) + 1 if cls.size else 1
        Y0 = np.zeros((n, k))
        if self.targets == "signed":
            Y0[lab, :] = -1.0
        Y0[lab, cls] = 1.0
        mu = self.alpha / (1.0 - self.alpha)
        is_lab = np.zeros(n)
        is_lab[lab] = 1.0
        denom = np.asarray(W.sum(axis=1)).ravel() + self.epsilon + is_lab / mu
        return W, denom, Y0, Y0 / mu


# ---------------------------------------------------- the learner's propagation rules
class Propagation(Protocol):
    """How labels flow from the human-labelled vertices to the others."""

    name: str

    def derived(self, clusterer: Clusterer, human: Mapping[int, str], vertex: int) -> str | None:
        """The propagated label of a vertex without a human label, or None."""
        ...

    def derived_all(self, clusterer: Clusterer, human: Mapping[int, str]) -> list[str | None]:
        """``derived`` for every vertex at once (None for a deleted one)."""
        ...

    def predict(self, clusterer: Clusterer, human: Mapping[int, str], x: Any) -> str | None:
        """The label a vector not inserted would be given now (None: pending); reads only."""
        ...

    def invalidate(self, answers: bool = True) -> None:
        """The answers (``answers=True``) or only the graph changed."""
        ...

    @property
    def incremental(self) -> bool:
        """True if the affected vertices of an event are all a change can touch."""
        ...

    def params(self) -> dict[str, Any]: ...

    def clone(self) -> Self: ...


class CenterCopy(Estimator):
    """Sec. V-C: every satellite is linked to exactly one center, so Eq. (6) is a copy."""

    name = "center-copy"
    incremental = True

    def predict(self, clusterer: Clusterer, human: Mapping[int, str], x: Any) -> str | None:
        """The human label of the center the vector would join."""
        center = clusterer.predict(x)
        return human.get(center) if center >= 0 else None

    def derived(self, clusterer: Clusterer, human: Mapping[int, str], vertex: int) -> str | None:
        return human.get(clusterer.center_of(vertex))

    def derived_all(self, clusterer: Clusterer, human: Mapping[int, str]) -> list[str | None]:
        return [human.get(c) for c in clusterer.partition().tolist()]  # −1 (deleted): None

    def invalidate(self, answers: bool = True) -> None:
        return None

    def params(self) -> dict[str, Any]:
        return {"propagation": self.name}


class GraphPropagation(Estimator):
    """Eqs. (5)–(6) over the OSC graph from the human-labelled vertices.

    ``graph="threshold"`` uses every edge of G_ϑ with its similarity (the
    authors' "threshold" variant); ``"star"`` only the center–satellite edges.
    A vertex that no label reaches is pending.

    Label propagation is a global computation. With ``refresh_every = 1`` every
    read after a change re-runs it (exact, costly on long streams). With
    ``refresh_every = k`` the scores are re-run after an answer, on
    :meth:`Learner.refresh`, or once k insertions have passed; in between, a new
    vertex gets one Eq. (6) step from its neighbours' last scores — the online
    estimate a robot can be given at once.
    """

    name = "label-propagation"
    incremental = False
    _parameter_table: ClassVar[dict[str, Param | Options | Flag]] = {
        **{k: v for k, v in LabelPropagation._parameter_table.items() if k != "targets"},
        "graph": Options(("threshold", "star")),
        "refresh_every": Param(int, 1),
    }

    def __init__(
        self,
        alpha: float = 0.001,
        epsilon: float = 0.7,
        graph: str = "threshold",
        tol: float = 1e-5,
        max_iter: int = 1000,
        refresh_every: int = 1,
    ) -> None:
        self.alpha = alpha
        self.epsilon = epsilon
        self.graph = graph
        self.tol = tol
        self.max_iter = max_iter
        self.refresh_every = refresh_every
        self._validate()
        self._params_changed()
        self._scores: NDArray[np.float64] | None = None  # (n_run, K) from the last run
        self._names: list[str] = []
        self._pending_inserts = 0

    def invalidate(self, answers: bool = True) -> None:
        if answers:
            self._scores = None
        else:
            self._pending_inserts += 1

    def _params_changed(self) -> None:
        self.lp = LabelPropagation(
            alpha=self.alpha, epsilon=self.epsilon, tol=self.tol, max_iter=self.max_iter
        )
        self._scores = None  # the next read re-runs propagation with the new parameters

    def params(self) -> dict[str, Any]:
        return {"propagation": self.name, **self.get_params()}

    def _affinity(self, clusterer: Clusterer) -> Any:
        n = len(clusterer)
        if self.graph == "threshold" and isinstance(clusterer, OnlineStarClustering):
            return affinity_from_edges(n, *clusterer.edges())
        part = clusterer.partition()
        sats = np.flatnonzero((part >= 0) & (part != np.arange(n)))
        assert isinstance(clusterer, StreamGraph)
        w = np.array([clusterer.stored_similarity(int(s)) for s in sats], dtype=np.float64)
        return affinity_from_edges(n, sats, part[sats], w)

    def derived_all(self, clusterer: Clusterer, human: Mapping[int, str]) -> list[str | None]:
        out: list[str | None] = []
        for v in range(len(clusterer)):
            try:
                out.append(self.derived(clusterer, human, v))
            except UnknownVertexError:  # a deleted OSC vertex
                out.append(None)
        return out

    def refresh(self, clusterer: Clusterer, human: Mapping[int, str]) -> None:
        """Run label propagation on the current graph and answers."""
        n = len(clusterer)
        self._pending_inserts = 0
        self._names = sorted(set(human.values()))
        if not human:
            self._scores = np.zeros((n, 1))
            return
        index = {name: k for k, name in enumerate(self._names)}
        vertices = np.fromiter(human.keys(), dtype=np.int64, count=len(human))
        classes = np.array([index[human[int(v)]] for v in vertices], dtype=np.int64)
        self._scores = self.lp.fit(self._affinity(clusterer), vertices, classes)

    def predict(self, clusterer: Clusterer, human: Mapping[int, str], x: Any) -> str | None:
        """One Eq. (6) step from the scores of the vertices the vector would be linked to
        (its G_ϑ neighbours with ``graph="threshold"`` on OSC, else the center it would join)."""
        if self._scores is None or self._pending_inserts >= self.refresh_every:
            self.refresh(clusterer, human)
        assert self._scores is not None
        n_run = self._scores.shape[0]
        if isinstance(clusterer, OnlineStarClustering) and self.graph == "threshold":
            xv = clusterer._accept(x)
            alive = np.flatnonzero(~clusterer._deleted[: min(len(clusterer), n_run)])
            if alive.size == 0:
                return None
            s = clusterer.kernel.similarity(xv, clusterer.features(), alive)
            ids, w = alive[s > clusterer.theta], s[s > clusterer.theta]
        else:
            c = clusterer.predict(x)
            if not 0 <= c < n_run:
                return None
            ids, w = np.array([c], dtype=np.int64), np.ones(1)
        if ids.size == 0:
            return None
        w = np.where(np.isfinite(w), w, 1.0)
        return self._pick(w @ self._scores[ids])

    def _pick(self, row: NDArray[np.float64]) -> str | None:
        if not self._names or not np.abs(row).max() > 0.0:
            return None
        return self._names[int(np.argmax(row))]

    def derived(self, clusterer: Clusterer, human: Mapping[int, str], vertex: int) -> str | None:
        if self._scores is None or self._pending_inserts >= self.refresh_every:
            self.refresh(clusterer, human)
        assert self._scores is not None
        if vertex < self._scores.shape[0]:
            return self._pick(self._scores[vertex])
        # Not in the last run: one Eq. (6) step from the neighbours' scores.
        if isinstance(clusterer, OnlineStarClustering) and self.graph == "threshold":
            nb = {
                u: w for u, w in clusterer.neighbours(vertex).items() if u < self._scores.shape[0]
            }
        else:
            c = clusterer.center_of(vertex)
            nb = {c: 1.0} if c != vertex and c < self._scores.shape[0] else {}
        if not nb:
            return None
        ids = np.fromiter(nb.keys(), dtype=np.int64)
        w = np.fromiter(nb.values(), dtype=np.float64)
        w[~np.isfinite(w)] = 1.0
        return self._pick(w @ self._scores[ids])

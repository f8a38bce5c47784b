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

Example
-------
>>> import numpy as np
>>> W = affinity_from_edges(3, np.array([0, 1]), np.array([1, 2]), np.array([1.0, 1.0]))
>>> LabelPropagation().fit_predict(W, np.array([0]), np.array([4])).tolist()
[4, 4, 4]
"""

from __future__ import annotations

import warnings
from typing import Any, ClassVar

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from ._estimator import Estimator
from ._validation import Flag, Options, Param
from .exceptions import ConvergenceWarning, DimensionMismatchError, InvalidInputError

__all__ = ["LabelPropagation", "affinity_from_edges"]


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

"""K-SVD dictionary learning, seeded and reproducible.

Aharon, Elad and Bruckstein (2006), "K-SVD: An algorithm for designing
overcomplete dictionaries for sparse representation", in the form of
Rubinstein's KSVD-Box (``ksvd.m``) that Bo's HMP scripts called
(``ksvd_learn_layer1/2``). Each iteration, for training signals ``X`` (rows)
and a dictionary ``D`` with unit-norm atoms ``d_j``:

1. **Sparse coding**: ``Γ`` = Batch-OMP codes of every signal with at most
   ``n_nonzero`` atoms (:func:`oscl_core.features.omp.sparse_code`).
2. **Atom update**, atoms in a random order, each using the atoms already
   updated in this sweep. With ``ω_j`` the signals whose code uses ``d_j`` and
   ``E_j = X_ω − Σ_{i≠j} d_i Γ_{i,ω}`` their residual without ``d_j`` (the
   paper's ``E_k`` restricted to ω_k), the rank-1 problem
   ``min ‖E_j − d gᵀ‖_F`` with ``‖d‖ = 1`` is solved

   * exactly (``approximate=False``): ``d, g`` = the leading singular pair of
     ``E_j`` (the paper's atom update);
   * approximately (default; the "approximate K-SVD" of Rubinstein et al. 2008): one
     alternating step from the current coefficients ``γ = Γ_{j,ω}``,
     ``d = E_j γ / ‖E_j γ‖``, ``g = E_jᵀ d``. Both products are formed from
     ``X_ω γ``, ``D (Γ_ω γ)`` and ``Dᵀd``, never from ``E_j`` itself.

   An atom that no signal uses is replaced by the worst-represented signal
   among up to 5 000 signals drawn from those not yet used for a replacement.
3. **Clearing**: an atom used by fewer than 4 signals (``|γ| > 1e-7``) or too
   close to another (``|d_iᵀd_j| > 0.99``) is replaced by the worst-represented
   signal not yet used (``cleardict`` in ksvd.m); errors are those after step 2.

With ``remove_dc=True`` every atom is kept in the zero-mean subspace, as HMP's
layer-1 dictionaries are: with ``P = I − 𝟙𝟙ᵀ/m`` and ``Pd = d``,
``‖E − d gᵀ‖² = ‖P E − d gᵀ‖² + ‖(I − P) E‖²``, so the best zero-mean rank-1
fit is that of ``P E``. Each new atom is projected by ``P`` before it is
normalised; in the approximate step ``P (E γ) = (P E) γ`` and ``Eᵀd = (P E)ᵀd``,
so that is the same step taken on ``P E``.

Cost per iteration, N signals of dimension m, K atoms, T nonzeros: one BLAS
``X D`` (N m K), the OMP (N K T²/2) and, for the approximate update, O(N T (m + T)
+ K² m); the working memory is X plus ``N × T`` codes and one chunk of ``X D``.

Example
-------
>>> import numpy as np
>>> X = np.random.default_rng(0).normal(size=(200, 8))
>>> D = learn_dictionary(X, 12, 2, n_iter=3)
>>> D.shape, bool(np.allclose(np.linalg.norm(D, axis=0), 1.0))
((8, 12), True)
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._validation import Flag, Options, Param, as_matrix, validate_params
from ..exceptions import DimensionMismatchError, InvalidInputError, NonFiniteInputError
from .omp import SparseCodes, sparse_code

__all__ = ["KSVDProgress", "learn_dictionary"]

FloatArray = NDArray[np.floating[Any]]

# ksvd.m: an atom needs this many users (|γ| > _USE_EPS) to be kept ...
_USE_THRESH = 4
_USE_EPS = 1e-7
# ... and must not be closer than this to another atom (muthresh).
_MU_THRESH = 0.99
# Signals sampled when an atom is unused during the sweep (ksvd.m's maxsignals).
_MAX_SIGNALS = 5000
# Below this norm an updated or replacement atom has no direction to normalise.
_TINY_NORM = 1e-12
# Rows of X converted to float64 at a time when their norms are needed.
_ROW_CHUNK = 4096

# Reassociation vectorises the length-m dot products; each result is still a
# pure function of its inputs, so a run stays bit-reproducible.
_FASTMATH = {"reassoc", "nsz", "contract"}

_PARAMS: dict[str, Param | Options | Flag] = {
    "n_atoms": Param(int, 1),
    "n_nonzero": Param(int, 1),
    "n_iter": Param(int, 0),
    "seed": Param(int, 0),
    "approximate": Flag(),
    "remove_dc": Flag(),
}


class KSVDProgress(NamedTuple):
    """What the callback of :func:`learn_dictionary` receives after each iteration.

    Attributes
    ----------
    iteration : int
        1 for the first iteration.
    rmse : float
        ``‖X − Γ D‖_F / √(N m)`` after this iteration's atom updates (before
        clearing), the error ksvd.m reports.
    n_replaced : int
        Atoms replaced by training signals in this iteration (unused in the
        sweep, then cleared).
    dictionary : ndarray, shape (m, K)
        A read-only view of the current dictionary; copy it to keep it.
    """

    iteration: int
    rmse: float
    n_replaced: int
    dictionary: NDArray[np.float64]


@numba.njit(fastmath=_FASTMATH, cache=True)
def _approx_target(
    X: Any, support: Any, coef: Any, ent: Any, j: int, r: Any, h: Any
) -> None:  # pragma: no cover - compiled
    # r = X_ω γ and h = Γ_ω γ without the j-th entry, so that E_j γ = r − D h.
    T = support.shape[1]
    r[:] = 0.0
    h[:] = 0.0
    for e in ent:
        s = e // T
        g = coef[s, e % T]
        x = X[s]
        for q in range(x.shape[0]):
            r[q] += g * x[q]
        for t in range(T):
            a = support[s, t]
            if a < 0:
                break
            h[a] += g * coef[s, t]
    h[j] = 0.0


@numba.njit(fastmath=_FASTMATH, cache=True)
def _approx_coefs(
    X: Any, support: Any, coef: Any, ent: Any, d: Any, u: Any
) -> None:  # pragma: no cover - compiled
    # g_s = dᵀ(x_s − Σ_{i≠j} d_i Γ_{i,s}) = dᵀx_s − Σ u_i Γ_{i,s}, where u = Dᵀd, u_j = 0.
    T = support.shape[1]
    for e in ent:
        s = e // T
        x = X[s]
        acc = 0.0
        for q in range(x.shape[0]):
            acc += d[q] * x[q]
        for t in range(T):
            a = support[s, t]
            if a < 0:
                break
            acc -= u[a] * coef[s, t]
        coef[s, e % T] = acc


@numba.njit(fastmath=_FASTMATH, inline="always", cache=True)
def _residual(
    X: Any, Dt: Any, support: Any, coef: Any, s: int, skip: int, row: Any
) -> None:  # pragma: no cover - compiled
    # row = x_s − Σ_{t: atom ≠ skip} Γ_{t,s} d_t  (skip = −1: the whole code)
    x = X[s]
    for q in range(x.shape[0]):
        row[q] = x[q]
    for t in range(support.shape[1]):
        a = support[s, t]
        if a < 0:
            break
        if a != skip:
            g = coef[s, t]
            d = Dt[a]
            for q in range(row.shape[0]):
                row[q] -= g * d[q]


@numba.njit(fastmath=_FASTMATH, cache=True)
def _residual_rows(
    X: Any, Dt: Any, support: Any, coef: Any, ent: Any, skip: int, E: Any
) -> None:  # pragma: no cover - compiled
    # E[i]: the residual without atom ``skip`` of the signal of entry i.
    T = support.shape[1]
    for i in range(ent.shape[0]):
        _residual(X, Dt, support, coef, ent[i] // T, skip, E[i])


@numba.njit(fastmath=_FASTMATH, cache=True)
def _squared_errors(
    X: Any, Dt: Any, support: Any, coef: Any, rows: Any, out: Any
) -> None:  # pragma: no cover - compiled
    res = np.empty(X.shape[1])
    for i in range(rows.shape[0]):
        _residual(X, Dt, support, coef, rows[i], -1, res)
        acc = 0.0
        for q in range(res.shape[0]):
            acc += res[q] * res[q]
        out[i] = acc


def _squared_errors_of(
    X: FloatArray, Dt: NDArray[np.float64], codes: SparseCodes, rows: NDArray[np.int64]
) -> NDArray[np.float64]:
    out = np.empty(rows.shape[0])
    _squared_errors(X, Dt, codes.support, codes.coef, rows, out)
    return out


def _unit_atom(v: NDArray[np.float64], remove_dc: bool) -> NDArray[np.float64] | None:
    """``v`` (projected onto the zero-mean subspace if asked) with unit norm; None if ~0."""
    a = v - v.mean() if remove_dc else v.copy()
    norm = float(np.sqrt(a @ a))
    if not norm > _TINY_NORM:
        return None
    a /= norm
    return a


class _KSVD:
    """The state of one run of :func:`learn_dictionary`."""

    def __init__(
        self,
        X: FloatArray,
        Dt: NDArray[np.float64],
        n_nonzero: int,
        approximate: bool,
        remove_dc: bool,
        rng: np.random.Generator,
    ) -> None:
        self.X = X
        self.Dt = Dt  # (K, m): one atom per row, contiguous
        self.n_nonzero = n_nonzero
        self.approximate = approximate
        self.remove_dc = remove_dc
        self.rng = rng
        self.available = np.ones(X.shape[0], dtype=np.bool_)  # not yet used to replace

    def iterate(self) -> tuple[float, int]:
        X, Dt = self.X, self.Dt
        K = Dt.shape[0]
        codes = sparse_code(Dt.T, X, self.n_nonzero, gram=Dt @ Dt.T)
        flat = codes.support.ravel()
        order = np.argsort(flat, kind="stable")
        ptr = np.searchsorted(flat[order], np.arange(K + 1))
        self.available[:] = True
        replaced = np.zeros(K, dtype=np.bool_)
        r = np.empty(X.shape[1])
        h = np.empty(K)
        for j in self.rng.permutation(K):
            ent = order[ptr[j] : ptr[j + 1]]
            atom = self._update(codes, ent, int(j), r, h) if ent.size else None
            if atom is None:
                replaced[j] = self._replace_unused(codes, ent, int(j))
            else:
                Dt[j] = atom
        rows = np.arange(X.shape[0], dtype=np.int64)
        err = _squared_errors_of(X, Dt, codes, rows)
        rmse = float(np.sqrt(err.sum() / X.size))
        n_cleared = self._clear(codes, err, replaced)
        return rmse, int(replaced.sum()) + n_cleared

    def _update(
        self,
        codes: SparseCodes,
        ent: NDArray[np.int64],
        j: int,
        r: NDArray[np.float64],
        h: NDArray[np.float64],
    ) -> NDArray[np.float64] | None:
        X, Dt = self.X, self.Dt
        support, coef = codes.support, codes.coef
        if self.approximate:
            _approx_target(X, support, coef, ent, j, r, h)
            atom = _unit_atom(r - h @ Dt, self.remove_dc)
            if atom is None:
                return None
            u = Dt @ atom
            u[j] = 0.0
            _approx_coefs(X, support, coef, ent, atom, u)
            return atom
        E = np.empty((ent.shape[0], X.shape[1]))
        _residual_rows(X, Dt, support, coef, ent, j, E)
        if self.remove_dc:
            E -= E.mean(axis=1, keepdims=True)
        # E = U S Vᵀ with signals as rows: the atom is the leading right singular vector.
        U, S, Vt = np.linalg.svd(E, full_matrices=False)
        if not S[0] > _TINY_NORM:
            return None
        top: NDArray[np.float64] = Vt[0] / np.sqrt(Vt[0] @ Vt[0])
        g = S[0] * U[:, 0]
        # The singular pair's sign is arbitrary; keep the atom's orientation.
        if top @ Dt[j] < 0.0:
            top, g = -top, -g
        T = support.shape[1]
        coef[ent // T, ent % T] = g
        return top

    def _replace_unused(self, codes: SparseCodes, ent: NDArray[np.int64], j: int) -> bool:
        # ksvd.m: the worst-represented of up to 5 000 random not-yet-used signals.
        T = codes.support.shape[1]
        codes.coef[ent // T, ent % T] = 0.0
        cand = np.flatnonzero(self.available)
        if cand.size > _MAX_SIGNALS:
            cand = self.rng.choice(cand, _MAX_SIGNALS, replace=False)
        if cand.size == 0:
            return False
        err = _squared_errors_of(self.X, self.Dt, codes, cand.astype(np.int64))
        s = int(cand[int(np.argmax(err))])
        atom = _unit_atom(np.asarray(self.X[s], dtype=np.float64), self.remove_dc)
        self.available[s] = False
        if atom is None:
            return False
        self.Dt[j] = atom
        return True

    def _clear(self, codes: SparseCodes, err: NDArray[np.float64], replaced: NDArray[Any]) -> int:
        Dt = self.Dt
        K = Dt.shape[0]
        used = codes.support[np.abs(codes.coef) > _USE_EPS]
        usecount = np.bincount(used, minlength=K)
        G = Dt @ Dt.T
        np.fill_diagonal(G, 0.0)
        masked = np.where(self.available, err, -np.inf)
        n_cleared = 0
        for j in range(K):
            if replaced[j]:
                continue
            if np.max(np.abs(G[j])) <= _MU_THRESH and usecount[j] >= _USE_THRESH:
                continue
            s = int(np.argmax(masked))
            if masked[s] == -np.inf:
                break
            masked[s] = -np.inf
            self.available[s] = False
            atom = _unit_atom(np.asarray(self.X[s], dtype=np.float64), self.remove_dc)
            if atom is None:
                continue
            Dt[j] = atom
            G[j] = Dt @ atom
            G[j, j] = 0.0
            G[:, j] = G[j]
            n_cleared += 1
        return n_cleared


def _training_signals(X: ArrayLike) -> FloatArray:
    dtype = np.float32 if np.asarray(X).dtype == np.float32 else np.float64
    out: FloatArray = as_matrix(X, dtype, "training signals")
    return out


def _initial_atoms(
    X: FloatArray, init: str | ArrayLike, n_atoms: int, remove_dc: bool, rng: np.random.Generator
) -> NDArray[np.float64]:
    m = X.shape[1]
    if isinstance(init, str):
        Options(("data",)).check("init", init)
        sq = np.empty(X.shape[0])
        for lo in range(0, X.shape[0], _ROW_CHUNK):
            V = X[lo : lo + _ROW_CHUNK].astype(np.float64)
            if remove_dc:
                V -= V.mean(axis=1, keepdims=True)
            sq[lo : lo + _ROW_CHUNK] = np.einsum("ij,ij->i", V, V)
        usable = np.flatnonzero(sq > _TINY_NORM**2)
        if usable.size < n_atoms:
            raise InvalidInputError(
                f"init='data' needs {n_atoms} nonzero training signals, there are {usable.size}"
            )
        start = np.asarray(X[rng.choice(usable, n_atoms, replace=False)], dtype=np.float64)
    else:
        D0 = np.asarray(init, dtype=np.float64)
        if D0.shape != (m, n_atoms):
            raise DimensionMismatchError(
                f"the initial dictionary must be ({m}, {n_atoms}), got {D0.shape}"
            )
        if not np.isfinite(D0).all():
            raise NonFiniteInputError("the initial dictionary holds NaN or infinity")
        start = D0.T
    Dt = np.empty((n_atoms, m))
    for j in range(n_atoms):
        atom = _unit_atom(start[j], remove_dc)
        if atom is None:
            raise InvalidInputError(f"initial atom {j} is zero (after removing its mean)")
        Dt[j] = atom
    return Dt


def learn_dictionary(
    X: ArrayLike,
    n_atoms: int,
    n_nonzero: int,
    *,
    n_iter: int = 10,
    seed: int = 0,
    init: str | ArrayLike = "data",
    approximate: bool = True,
    remove_dc: bool = False,
    callback: Callable[[KSVDProgress], None] | None = None,
) -> NDArray[np.float64]:
    """Learn a dictionary for sparse coding of the rows of ``X`` by K-SVD.

    Parameters
    ----------
    X : array_like, shape (N, m)
        Training signals, one per row (float32 is read without a float64 copy).
    n_atoms : int
        K, the number of atoms (at most N for ``init="data"``).
    n_nonzero : int
        Atoms per training code, ``1 <= n_nonzero <= n_atoms``.
    n_iter : int, default 10
        K-SVD iterations (each: coding, atom sweep, clearing).
    seed : int, default 0
        Seeds the initial atoms, the sweep order and the replacement draws; the
        same seed and inputs give a bit-identical dictionary (on one machine and
        BLAS build).
    init : "data" or array_like of shape (m, n_atoms), default "data"
        ``"data"``: ``n_atoms`` distinct random nonzero training signals,
        normalised; or a starting dictionary (normalised here).
    approximate : bool, default True
        The approximate atom update of Rubinstein et al. (one alternating step);
        False computes the exact rank-1 SVD of each residual, which costs
        O(|ω| m min(|ω|, m)) per atom.
    remove_dc : bool, default False
        Keep every atom zero-mean (HMP's layer-1 dictionaries).
    callback : callable, optional
        Called with a :class:`KSVDProgress` after every iteration.

    Returns
    -------
    ndarray of float64, shape (m, n_atoms)
        The dictionary, one unit-norm atom per column.

    Raises
    ------
    InvalidParameterError
        A parameter of the wrong type or out of range.
    DimensionMismatchError, NonFiniteInputError, InvalidInputError
        Malformed training signals or initial dictionary.
    """
    validate_params(
        _PARAMS,
        {
            "n_atoms": n_atoms,
            "n_nonzero": n_nonzero,
            "n_iter": n_iter,
            "seed": seed,
            "approximate": approximate,
            "remove_dc": remove_dc,
        },
    )
    Param(int, 1, n_atoms).check("n_nonzero", n_nonzero)
    Xa = _training_signals(X)
    if isinstance(init, str):
        Param(int, 1, Xa.shape[0]).check("n_atoms", n_atoms)
    rng = np.random.default_rng(int(seed))
    Dt = _initial_atoms(Xa, init, int(n_atoms), bool(remove_dc), rng)
    state = _KSVD(Xa, Dt, int(n_nonzero), bool(approximate), bool(remove_dc), rng)
    for it in range(int(n_iter)):
        rmse, n_replaced = state.iterate()
        if callback is not None:
            view = Dt.T.view()
            view.flags.writeable = False
            callback(KSVDProgress(it + 1, rmse, n_replaced, view))
    return np.ascontiguousarray(Dt.T)

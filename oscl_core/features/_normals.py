"""The compiled core of the surface normals: a 3 × 3 symmetric eigensolver and the
normal of every pixel of an organised point grid from its neighbours' scatter.

:mod:`.geometry` builds the grids (depth images, LiDAR range images), validates the
parameters and calls :func:`_grid_normals`; this module is only the numba kernels, kept
apart so that geometry reads as the pipeline it is.
"""

from __future__ import annotations

import math
from typing import Any

import numba
import numpy as np

# Cyclic Jacobi on a 3×3 matrix converges quadratically and needs 3–5 sweeps in
# practice; the cap only guards against a pathological input looping forever.
_JACOBI_SWEEPS = 50
# Stop when ‖off-diagonal‖ ≤ 1e-15·‖A‖_F (squared below): a few units of
# rounding above the floor that a rotation leaves behind, so the test is always
# met, and the eigenvector error (≈ ‖off‖ / eigen-gap) stays at rounding level.
_JACOBI_TOL = 1e-30
# A scatter matrix whose middle eigenvalue is this small relative to the largest
# comes from collinear (or coincident) neighbours: no plane, no normal.
_COLLINEAR = 1e-10


# --------------------------------------------------------------------------- compiled core


@numba.njit(cache=True)
def _jacobi3(A: Any, V: Any) -> None:  # pragma: no cover - compiled
    # Diagonalises the symmetric 3×3 A in place; V receives the eigenvectors as
    # columns. Jacobi rather than the closed-form cubic: it stays accurate for
    # repeated and near-zero eigenvalues (planes give λ_min ≈ 0) with no special cases.
    for i in range(3):
        for j in range(3):
            V[i, j] = 1.0 if i == j else 0.0
    scale = 0.0
    for i in range(3):
        for j in range(3):
            scale += A[i, j] * A[i, j]
    if scale == 0.0:
        return
    tol = _JACOBI_TOL * scale
    for _ in range(_JACOBI_SWEEPS):
        if A[0, 1] * A[0, 1] + A[0, 2] * A[0, 2] + A[1, 2] * A[1, 2] <= tol:
            return
        for p in range(2):
            for q in range(p + 1, 3):
                apq = A[p, q]
                if apq == 0.0:
                    continue
                # Rotation angle φ with cot 2φ = θ; t = tan φ is the smaller root of
                # t² + 2θt − 1 = 0 (Numerical Recipes §11.1), so |φ| ≤ π/4.
                theta = (A[q, q] - A[p, p]) / (2.0 * apq)
                t = 1.0 / (abs(theta) + math.sqrt(theta * theta + 1.0))
                if theta < 0.0:
                    t = -t
                c = 1.0 / math.sqrt(t * t + 1.0)
                s = t * c
                for k in range(3):
                    akp = A[k, p]
                    akq = A[k, q]
                    A[k, p] = c * akp - s * akq
                    A[k, q] = s * akp + c * akq
                for k in range(3):
                    apk = A[p, k]
                    aqk = A[q, k]
                    A[p, k] = c * apk - s * aqk
                    A[q, k] = s * apk + c * aqk
                for k in range(3):
                    vkp = V[k, p]
                    vkq = V[k, q]
                    V[k, p] = c * vkp - s * vkq
                    V[k, q] = s * vkp + c * vkq
                A[p, q] = 0.0
                A[q, p] = 0.0


@numba.njit(cache=True)
def _smallest_eigenpair(A: Any, V: Any, out: Any) -> tuple[float, float, float]:  # pragma: no cover
    # Destroys A. Writes the unit eigenvector of the smallest eigenvalue into out
    # and returns (λ_min, λ_mid, λ_max).
    _jacobi3(A, V)
    lo = 0
    hi = 0
    for k in range(1, 3):
        if A[k, k] < A[lo, lo]:
            lo = k
        if A[k, k] > A[hi, hi]:
            hi = k
    mid = 3 - lo - hi if lo != hi else (lo + 1) % 3
    norm = math.sqrt(V[0, lo] ** 2 + V[1, lo] ** 2 + V[2, lo] ** 2)
    for i in range(3):
        out[i] = V[i, lo] / norm
    return A[lo, lo], A[mid, mid], A[hi, hi]


@numba.njit(cache=True)
def _smallest_eigvec(M: Any) -> tuple[float, Any]:  # pragma: no cover - compiled
    # Python-callable form of the solver, for tests and one-off use.
    A = M.astype(np.float64)
    V = np.empty((3, 3))
    v = np.empty(3)
    lam, _, _ = _smallest_eigenpair(A, V, v)
    return lam, v


@numba.njit(cache=True)
def _grid_normals(
    points: Any,
    depth: Any,
    valid: Any,
    radius: int,
    rel_threshold: float,
    min_count: int,
    out: Any,
) -> None:  # pragma: no cover - compiled
    # Local-PCA normals of an organised point grid (REFERENCE §5.4): the window of
    # ``radius`` around (i, j), clipped at the borders, keeps valid pixels with
    # |depth_nb − depth_ij| < rel_threshold·‖p_ij‖ (the centre itself included).
    # ``out`` must be zero on entry; pixels without a normal are left untouched.
    H, W = depth.shape
    A = np.empty((3, 3))
    V = np.empty((3, 3))
    n_vec = np.empty(3)
    for i in range(H):
        a0 = max(i - radius, 0)
        a1 = min(i + radius + 1, H)
        for j in range(W):
            if not valid[i, j]:
                continue
            px = points[i, j, 0]
            py = points[i, j, 1]
            pz = points[i, j, 2]
            rng = math.sqrt(px * px + py * py + pz * pz)
            if rng <= 0.0:
                continue
            d0 = depth[i, j]
            thr = rel_threshold * rng
            b0 = max(j - radius, 0)
            b1 = min(j + radius + 1, W)
            # Sums of the offsets from p_ij, not of the raw points: the scatter
            # Σ(d − d̄)(d − d̄)ᵀ = Σddᵀ − (Σd)(Σd)ᵀ/n then cancels only at the scale
            # of the window (cm), not of the range (m).
            n = 0
            sx = sy = sz = 0.0
            sxx = sxy = sxz = syy = syz = szz = 0.0
            for a in range(a0, a1):
                for b in range(b0, b1):
                    if not valid[a, b] or abs(depth[a, b] - d0) >= thr:
                        continue
                    dx = points[a, b, 0] - px
                    dy = points[a, b, 1] - py
                    dz = points[a, b, 2] - pz
                    n += 1
                    sx += dx
                    sy += dy
                    sz += dz
                    sxx += dx * dx
                    sxy += dx * dy
                    sxz += dx * dz
                    syy += dy * dy
                    syz += dy * dz
                    szz += dz * dz
            if n < min_count:
                continue
            inv = 1.0 / n
            A[0, 0] = sxx - sx * sx * inv
            A[0, 1] = A[1, 0] = sxy - sx * sy * inv
            A[0, 2] = A[2, 0] = sxz - sx * sz * inv
            A[1, 1] = syy - sy * sy * inv
            A[1, 2] = A[2, 1] = syz - sy * sz * inv
            A[2, 2] = szz - sz * sz * inv
            _, lam_mid, lam_max = _smallest_eigenpair(A, V, n_vec)
            if lam_mid <= _COLLINEAR * lam_max:
                continue
            # Towards the sensor at the origin: n·p ≤ 0 (the C++ used n·p ≥ 0).
            sign = -1.0 if n_vec[0] * px + n_vec[1] * py + n_vec[2] * pz > 0.0 else 1.0
            for k in range(3):
                out[i, j, k] = sign * n_vec[k]

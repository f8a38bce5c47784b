"""A deliberately naive transcription of REFERENCE.md §1.3 (Variant A), as a test oracle.

Pair-by-pair Python loops over exact L1 distances (ξ = 0), no vectorisation, no
pruning: slow, but obviously the algorithm. Ties are broken by id like the
library (stable sort), not like the C++ map.
"""

from __future__ import annotations

import math

import numpy as np


def l1(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a.astype(np.float64) - b.astype(np.float64)).sum())


def reference_partitions(X: np.ndarray, omega: int, q: float, tau_w: float, tau_q: float):
    """Yield the center array after each insertion."""
    center: list[int] = []
    stored: list[float] = []
    for i, x in enumerate(X):
        t = i + 1
        if i == 0:
            center.append(0)
            stored.append(0.0)
            yield list(center)
            continue
        centers = sorted(c for c in range(i) if center[c] == c)
        omega_t = math.ceil(omega * (1.0 - math.exp(-tau_w * i) + 1e-52))
        attr = omega_t * len(centers) < t
        dist = {c: l1(x, X[c]) for c in centers}
        ranked = sorted(centers, key=lambda c: dist[c])  # stable: ties by id
        c_max = ranked[0]
        d_min = dist[c_max]
        qf = q * (1.0 - math.exp(-tau_q * i) + 1e-52)
        selected = [c_max] + [c for c in ranked[1:] if dist[c] < d_min / qf]
        marked = []
        for c in selected:
            if d_min == 0.0:
                continue  # r = 0/0 or x/0: Eq. (8) never holds (IEEE NaN/inf, as in the C++)
            r = dist[c] / d_min
            for u in range(i):
                if u != c and center[u] == c and l1(x, X[u]) * r < stored[u]:
                    marked.append(u)
        center.append(-1)
        stored.append(0.0)
        if attr and len(marked) + 1 > omega_t:
            losers = {center[u] for u in marked}
            center[i] = i
            for u in marked:
                center[u] = i
                stored[u] = l1(x, X[u])
            for c in sorted({c for c in selected if c != c_max} | ({c_max} & losers)):
                size = 1 + sum(1 for u in range(t) if u != c and center[u] == c)
                if size < omega_t:
                    remaining = [k for k in range(t) if center[k] == k and k != c]
                    target = min(remaining, key=lambda k: (l1(X[c], X[k]), k))
                    members = [u for u in range(t) if u != c and center[u] == c]
                    center[c] = target
                    stored[c] = l1(X[c], X[target])
                    for u in members:
                        center[u] = target
                        stored[u] = l1(X[u], X[target])
        else:
            center[i] = c_max
            stored[i] = d_min
        yield list(center)

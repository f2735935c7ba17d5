"""Symmetric eigensolvers for the small free-DOF Hessians, compiled.

numba's ``np.linalg.eigh`` calls LAPACK through scipy's bundled OpenBLAS; numpy's own ``np.linalg.eigh`` goes
through numpy's multi-threaded OpenBLAS, which on a 46x46 Hessian on this 2-core machine took 3-8x longer
(600-1500 us against 170 us, measured), the threads contending with the caller for the cores.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True)
def _eigh(H):
    return np.linalg.eigh(H)


@numba.njit(cache=True)
def _eigvalsh(H):
    return np.linalg.eigvalsh(H)


def eigh(H: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues (ascending) and eigenvectors (columns) of the symmetric matrix H."""
    H = np.ascontiguousarray(H, dtype=np.float64)
    if H.shape[0] == 0:
        return np.empty(0), np.empty((0, 0))
    return _eigh(H)


def eigvalsh(H: np.ndarray) -> np.ndarray:
    H = np.ascontiguousarray(H, dtype=np.float64)
    if H.shape[0] == 0:
        return np.empty(0)
    return _eigvalsh(H)


@numba.njit(cache=True)
def _spectral_radius(H, iterations):
    n = H.shape[0]
    v = np.empty(n)
    for i in range(n):
        v[i] = 1.0 + 0.01 * ((i * 7919) % 13)  # fixed, generic start: deterministic and not orthogonal to the top
    v /= np.linalg.norm(v)
    est = 0.0
    for _ in range(iterations):
        w = H @ v
        nrm = np.linalg.norm(w)
        if nrm == 0.0:
            return 0.0
        est = nrm
        v = w / nrm
    return est


def spectral_radius(H: np.ndarray, iterations: int = 60) -> float:
    """max |lambda| of the symmetric matrix H by power iteration (a few microseconds for 46x46; a slight
    underestimate when the top two |lambda| are close, which callers cover with a safety factor)."""
    H = np.ascontiguousarray(H, dtype=np.float64)
    if H.shape[0] == 0:
        return 0.0
    return float(_spectral_radius(H, iterations))


@numba.njit(cache=True)
def _newton_step(H, g):
    """-H^{-1} g on the DOF with a non-zero Hessian row (rattlers without contacts have zero rows and zero
    gradient: left alone), by Cholesky. Returns (step, ok); ok is False when H is not positive definite there."""
    n = H.shape[0]
    keep = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        for j in range(n):
            if H[i, j] != 0.0:
                keep[i] = True
                break
    idx = np.flatnonzero(keep)
    k = idx.shape[0]
    step = np.zeros(n)
    if k == 0:
        return step, True
    A = np.empty((k, k))
    b = np.empty(k)
    for a in range(k):
        b[a] = -g[idx[a]]
        for c in range(k):
            A[a, c] = H[idx[a], idx[c]]
    # Cholesky by hand: numba's np.linalg.cholesky raises on failure, which nopython code cannot catch
    L = np.zeros((k, k))
    for a in range(k):
        acc = A[a, a]
        for c in range(a):
            acc -= L[a, c] * L[a, c]
        if not acc > 0.0:
            return step, False
        L[a, a] = np.sqrt(acc)
        for r in range(a + 1, k):
            acc2 = A[r, a]
            for c in range(a):
                acc2 -= L[r, c] * L[a, c]
            L[r, a] = acc2 / L[a, a]
    y = np.empty(k)
    for a in range(k):
        acc = b[a]
        for c in range(a):
            acc -= L[a, c] * y[c]
        y[a] = acc / L[a, a]
    for a in range(k - 1, -1, -1):
        acc = y[a]
        for c in range(a + 1, k):
            acc -= L[c, a] * step[idx[c]]
        step[idx[a]] = acc / L[a, a]
    return step, True


def newton_step(H: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, bool]:
    """Newton step -H^{-1} g over the DOF with non-zero Hessian rows; (step, positive_definite)."""
    H = np.ascontiguousarray(H, dtype=np.float64)
    if H.shape[0] == 0:
        return np.empty(0), True
    step, ok = _newton_step(H, np.ascontiguousarray(g, dtype=np.float64))
    return step, bool(ok)

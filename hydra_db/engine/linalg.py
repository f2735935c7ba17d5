"""Symmetric eigensolvers for the small free-DOF Hessians, compiled; the stiffness (spectral radius) of dense
and sparse Hessians; and where the engine switches from dense to sparse linear algebra.

numba's ``np.linalg.eigh`` calls LAPACK through scipy's bundled OpenBLAS; numpy's own ``np.linalg.eigh`` goes
through numpy's multi-threaded OpenBLAS, which on a 46x46 Hessian on this 2-core machine took 3-8x longer
(600-1500 us against 170 us, measured), the threads contending with the caller for the cores.

Every compiled wrapper here releases the GIL (nogil): a dense eigendecomposition at N = 1024 takes ~1.5 s, and
the worker's heartbeat thread must keep its lease meanwhile.
"""

from __future__ import annotations

import numba
import numpy as np
from scipy import sparse

from ..potentials.base import Potential

# Free DOF from which verification, refinement and stiffness use the sparse Hessian and sparse factorisations
# instead of dense eigendecompositions: the measured crossover (benchmarks/bench_linalg.py, results/linalg.json).
# 2-D disks, phi = 0.9: at N = 128 (254 DOF) dense verification is faster, at N = 256 (510 DOF) sparse is
# 1.5-3x faster, at N = 1024 18-33x (verify) and 50-100x (Newton refinement), in two runs.
SPARSE_MIN_FREE_DOF = 500


@numba.njit(cache=True, nogil=True)
def _eigh(H):
    return np.linalg.eigh(H)


@numba.njit(cache=True, nogil=True)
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


@numba.njit(cache=True, nogil=True)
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


@numba.njit(cache=True, nogil=True)
def _spectral_radius_csr(indptr, indices, data, iterations):
    """_spectral_radius on a CSR matrix: the same start vector and iterations, so dense and sparse agree to
    rounding; O(nnz) per iteration."""
    n = indptr.shape[0] - 1
    v = np.empty(n)
    for i in range(n):
        v[i] = 1.0 + 0.01 * ((i * 7919) % 13)
    v /= np.linalg.norm(v)
    w = np.empty(n)
    est = 0.0
    for _ in range(iterations):
        for i in range(n):
            acc = 0.0
            for p in range(indptr[i], indptr[i + 1]):
                acc += data[p] * v[indices[p]]
            w[i] = acc
        nrm = np.linalg.norm(w)
        if nrm == 0.0:
            return 0.0
        est = nrm
        for i in range(n):
            v[i] = w[i] / nrm
    return est


def spectral_radius(H, iterations: int = 60) -> float:
    """max |lambda| of the symmetric matrix H (dense array or scipy.sparse) by power iteration: a few
    microseconds for 46x46, 60 sparse products (~5 ms) at N = 4096. Power iteration approaches max |lambda|
    from below, so it is a slight UNDERestimate when the top two |lambda| are close; callers cover that with a
    safety factor (an overestimate, e.g. Gershgorin's bound, would cost RKL stages on every step instead)."""
    if sparse.issparse(H):
        H = sparse.csr_matrix(H, dtype=np.float64)
        if H.shape[0] == 0:
            return 0.0
        return float(_spectral_radius_csr(H.indptr.astype(np.int64), H.indices.astype(np.int64), H.data,
                                          iterations))
    H = np.ascontiguousarray(H, dtype=np.float64)
    if H.shape[0] == 0:
        return 0.0
    return float(_spectral_radius(H, iterations))


def use_sparse(potential) -> bool:
    """True when the free-DOF Hessian of ``potential`` is large enough for sparse linear algebra to pay
    (SPARSE_MIN_FREE_DOF) and the potential builds it natively (the analytic surfaces only convert a dense one)."""
    return potential.nfree >= SPARSE_MIN_FREE_DOF and type(potential).hessian_sparse is not Potential.hessian_sparse


def free_hessian(potential, x):
    """The free-DOF Hessian at x: dense below the crossover, scipy.sparse CSR above it."""
    return potential.hessian_sparse(x) if use_sparse(potential) else potential.hessian(x)


def stiffness(potential, x) -> float:
    """max |lambda| of the free-DOF Hessian at x (power iteration, dense or sparse by size): what limits an
    explicit step."""
    return spectral_radius(free_hessian(potential, x))


@numba.njit(cache=True, nogil=True)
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

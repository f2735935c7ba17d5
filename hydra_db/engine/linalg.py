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

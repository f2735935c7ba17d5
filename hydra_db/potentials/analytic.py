"""Analytic 2-D surfaces: the paper's Figure 2 surface and Mueller-Brown.

Each is a single "particle" in two dimensions with no pinning, so ndof = nfree = 2.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .base import Potential


@numba.njit(cache=True)
def _paper2d_batch(X, E, G, args=()):
    # E = x^2 + y^2 + sin(pi x) + cos(pi y)   (Moakler & Newhall, Fig. 2)
    pi = math.pi
    for k in range(X.shape[0]):
        x = X[k, 0]
        y = X[k, 1]
        E[k] = x * x + y * y + math.sin(pi * x) + math.cos(pi * y)
        G[k, 0] = 2.0 * x + pi * math.cos(pi * x)
        G[k, 1] = 2.0 * y - pi * math.sin(pi * y)


class Paper2D(Potential):
    """E = x^2 + y^2 + sin(pi x) + cos(pi y), the surface of the paper's Figure 2."""

    kind = "paper2d"

    def __init__(self) -> None:
        super().__init__(dim=2, n_particles=1)

    def _energy_gradient_batch(self, X, E, G):
        _paper2d_batch(X, E, G, ())

    def numba_kernel(self):
        return _paper2d_batch, ()

    def hessian(self, x):
        x = np.asarray(x, dtype=np.float64)
        pi2 = math.pi**2
        return np.array([[2.0 - pi2 * math.sin(math.pi * x[0]), 0.0], [0.0, 2.0 - pi2 * math.cos(math.pi * x[1])]])

    def spec(self):
        return {"kind": "paper2d"}


# Mueller & Brown, Theor. Chim. Acta 53, 75 (1979): V = sum_k A_k exp(a_k (x-x0_k)^2 + b_k (x-x0_k)(y-y0_k) + c_k (y-y0_k)^2)
MB_A = np.array([-200.0, -100.0, -170.0, 15.0])
MB_a = np.array([-1.0, -1.0, -6.5, 0.7])
MB_b = np.array([0.0, 0.0, 11.0, 0.6])
MB_c = np.array([-10.0, -10.0, -6.5, 0.7])
MB_x0 = np.array([1.0, 0.0, -0.5, -1.0])
MB_y0 = np.array([0.0, 0.5, 1.5, 1.0])
_MB_ARGS = (MB_A, MB_a, MB_b, MB_c, MB_x0, MB_y0)


@numba.njit(cache=True)
def _muller_brown_batch(X, E, G, args):
    A, a, b, c, x0, y0 = args
    for k in range(X.shape[0]):
        x = X[k, 0]
        y = X[k, 1]
        e = 0.0
        gx = 0.0
        gy = 0.0
        for i in range(4):
            dx = x - x0[i]
            dy = y - y0[i]
            t = A[i] * math.exp(a[i] * dx * dx + b[i] * dx * dy + c[i] * dy * dy)
            e += t
            gx += t * (2.0 * a[i] * dx + b[i] * dy)
            gy += t * (b[i] * dx + 2.0 * c[i] * dy)
        E[k] = e
        G[k, 0] = gx
        G[k, 1] = gy


class MullerBrown(Potential):
    """The Mueller-Brown surface with its published parameters."""

    kind = "muller_brown"

    def __init__(self) -> None:
        super().__init__(dim=2, n_particles=1)

    def _energy_gradient_batch(self, X, E, G):
        _muller_brown_batch(X, E, G, _MB_ARGS)

    def numba_kernel(self):
        return _muller_brown_batch, _MB_ARGS

    def hessian(self, x):
        x = np.asarray(x, dtype=np.float64)
        H = np.zeros((2, 2))
        for A, a, b, c, x0, y0 in zip(MB_A, MB_a, MB_b, MB_c, MB_x0, MB_y0):
            dx, dy = x[0] - x0, x[1] - y0
            t = A * math.exp(a * dx * dx + b * dx * dy + c * dy * dy)
            fx = 2 * a * dx + b * dy
            fy = b * dx + 2 * c * dy
            H[0, 0] += t * (fx * fx + 2 * a)
            H[1, 1] += t * (fy * fy + 2 * c)
            H[0, 1] += t * (fx * fy + b)
        H[1, 0] = H[0, 1]
        return H

    def spec(self):
        return {"kind": "muller_brown"}

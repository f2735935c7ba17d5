"""Second-order refinement on the analytic free-DOF Hessian: P-RFO for saddles, Newton for minima.

Both work in the eigenbasis of the free-DOF Hessian (46x46 for paper24: an eigendecomposition is tens of
microseconds), leave zero modes (rattlers, |lambda| below the scale-aware threshold) alone, and control the
step with a trust radius, so a start outside the quadratic region takes short, safe steps instead of the
bare Newton jumps that ENGINE-NOTES saw land on index-2 points.

References: Baker, J. Comput. Chem. 7, 385 (1986) (partitioned rational function optimisation);
Banerjee, Adams, Simons & Shepard, J. Phys. Chem. 89, 52 (1985).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from .linalg import eigh, newton_step
from .verification import zero_threshold


@dataclass(frozen=True)
class Refinement:
    converged: bool
    x: np.ndarray
    energy: float
    grad_max: float
    iterations: int
    grad_calls: int
    message: str


@numba.njit(cache=True)
def _rfo_f(l, lam, F2):
    acc = l
    for i in range(lam.shape[0]):
        acc -= F2[i] / (l - lam[i])
    return acc


@numba.njit(cache=True)
def _lowest_rfo_shift(lam, F):
    """The root lambda < min(lam) of lambda = sum F_i^2 / (lambda - lam_i) (RFO minimisation shift), by bisection:
    the left side minus the right side increases monotonically on (-inf, min lam)."""
    if lam.shape[0] == 0:
        return 0.0
    F2 = F * F
    lo_bound = lam.min()
    hi = lo_bound - 1e-14 * max(1.0, abs(lo_bound))
    lo = min(lo_bound, 0.0) - 1.0 - math.sqrt(F2.sum())
    while _rfo_f(lo, lam, F2) > 0.0:
        lo = 2.0 * lo - 1.0
    if _rfo_f(hi, lam, F2) < 0.0:  # F on the lowest mode is ~0: the shift sits just below min(lam)
        return min(hi, 0.0)
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if _rfo_f(mid, lam, F2) > 0.0:
            hi = mid
        else:
            lo = mid
        if hi - lo <= 1e-15 * max(1.0, abs(mid)):
            break
    return min(0.5 * (lo + hi), 0.0)


class _LazyEigen:
    """Eigendecomposition of the free-DOF Hessian for a P-RFO iteration that converges quadratically: while the
    gradient falls at least 30x per step the last decomposition is reused (a slightly stale Hessian still
    contracts there) and an eigendecomposition is saved."""

    def __init__(self, potential) -> None:
        self.potential = potential
        self.lam = self.V = None
        self.previous_gmax = np.inf

    def at(self, x, gmax: float):
        fresh = self.lam is None or gmax > self.previous_gmax / 30.0
        if fresh:
            self.lam, self.V = eigh(self.potential.hessian(x))
        self.previous_gmax = gmax
        return self.lam, self.V, fresh


def _free_state(potential, x):
    energy, g = potential.energy_gradient(x)
    gf = g[potential.free_index]
    return energy, gf, (float(np.max(np.abs(gf))) if gf.size else 0.0)


def refine_saddle(potential, x0, tangent, tol: float, trust: float, max_trust: float, max_iter: int = 100,
                  max_distance: float | None = None) -> Refinement:
    """P-RFO with mode following: maximise along the Hessian mode that overlaps most with ``tangent`` (then with
    the previously followed mode), minimise along all others, until max |grad V| over free DOF <= tol."""
    free = potential.free_index
    x = np.array(x0, dtype=np.float64)
    follow = np.asarray(tangent, dtype=np.float64)[free].copy()
    nrm = np.linalg.norm(follow)
    follow = follow / nrm if nrm > 0 else None
    energy, gf, gmax = _free_state(potential, x)
    calls = 1
    hessian = _LazyEigen(potential)
    for it in range(max_iter):
        if not np.isfinite(gmax):
            return Refinement(False, x, energy, gmax, it, calls, "non-finite gradient")
        if gmax <= tol:
            return Refinement(True, x, energy, gmax, it, calls, "converged")
        lam, V, _ = hessian.at(x, gmax)
        F = V.T @ gf
        if follow is None:
            k = 0
        else:
            k = int(np.argmax(np.abs(V.T @ follow)))
        follow = V[:, k] * np.sign(V[:, k] @ follow) if follow is not None else V[:, k]
        zero = np.abs(lam) <= zero_threshold(lam)
        others = np.ones(lam.size, dtype=bool)
        others[k] = False
        active = others & ~zero
        lam_p = 0.5 * lam[k] + 0.5 * np.sqrt(lam[k] ** 2 + 4.0 * F[k] ** 2)
        step_coef = np.zeros(lam.size)
        denom_k = lam[k] - lam_p
        step_coef[k] = -F[k] / denom_k if denom_k != 0.0 else 0.0
        if active.any():
            lam_n = _lowest_rfo_shift(np.ascontiguousarray(lam[active]), np.ascontiguousarray(F[active]))
            step_coef[active] = -F[active] / (lam[active] - lam_n)
        step = V @ step_coef
        length = float(np.linalg.norm(step))
        if length > trust:
            step *= trust / length
            length = trust
        while True:
            x_try = x.copy()
            x_try[free] += step
            e_try, g_try, gmax_try = _free_state(potential, x_try)
            calls += 1
            if np.isfinite(gmax_try) and gmax_try <= 2.0 * gmax:
                break
            trust = 0.25 * length
            step *= 0.25
            length *= 0.25
            if length < 1e-14:
                return Refinement(False, x, energy, gmax, it, calls, "trust radius collapsed")
        if gmax_try < gmax and length >= 0.99 * trust:
            trust = min(2.0 * trust, max_trust)
        elif gmax_try >= gmax:
            trust = max(0.5 * length, 1e-12)
        x, energy, gf, gmax = x_try, e_try, g_try, gmax_try
        if max_distance is not None and np.linalg.norm(potential.displacement(x, x0)) > max_distance:
            return Refinement(False, x, energy, gmax, it + 1, calls, "refinement moved beyond max_distance")
    return Refinement(gmax <= tol, x, energy, gmax, max_iter, calls,
                      "converged" if gmax <= tol else f"max_iter reached, max |grad V| = {gmax:.3g}")


def refine_minimum(potential, x0, tol: float, trust: float, max_iter: int = 50) -> Refinement:
    """Newton steps on the free-DOF Hessian (zero modes left alone) with a trust radius and backtracking, until
    max |grad V| <= tol. Stops (not converged) at a negative curvature, so the caller can keep descending."""
    free = potential.free_index
    x = np.array(x0, dtype=np.float64)
    energy, gf, gmax = _free_state(potential, x)
    calls = 1
    for it in range(max_iter):
        if not np.isfinite(gmax):
            return Refinement(False, x, energy, gmax, it, calls, "non-finite gradient")
        if gmax <= tol:
            return Refinement(True, x, energy, gmax, it, calls, "converged")
        H = potential.hessian(x)
        # Cholesky (rattler rows, all zero, left out) is ~20x cheaper than an eigendecomposition; only when
        # it fails (a negative or a zero mode outside the rattlers) is the spectrum looked at
        step, positive_definite = newton_step(H, gf)
        if not positive_definite:
            lam, V = eigh(H)
            thr = zero_threshold(lam)
            if np.any(lam < -thr):
                return Refinement(False, x, energy, gmax, it, calls, "negative curvature")
            F = V.T @ gf
            pos = lam > thr
            step = V[:, pos] @ (-F[pos] / lam[pos])
        length = float(np.linalg.norm(step))
        if length > trust:
            step *= trust / length
        for _ in range(30):
            x_try = x.copy()
            x_try[free] += step
            e_try, g_try, gmax_try = _free_state(potential, x_try)
            calls += 1
            # accept a step that lowers the gradient (near the minimum the energy change is below rounding)
            if np.isfinite(gmax_try) and (gmax_try < gmax or e_try < energy - 1e-12 * abs(energy)):
                break
            step *= 0.5
        else:
            return Refinement(False, x, energy, gmax, it, calls, "no Newton step reduced the gradient")
        x, energy, gf, gmax = x_try, e_try, g_try, gmax_try
    return Refinement(gmax <= tol, x, energy, gmax, max_iter, calls,
                      "converged" if gmax <= tol else f"max_iter reached, max |grad V| = {gmax:.3g}")

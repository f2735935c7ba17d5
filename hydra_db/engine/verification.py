"""Index of a stationary point from the eigenvalues of the free-DOF Hessian."""

from __future__ import annotations

import numpy as np

from .linalg import eigh, eigvalsh
from .results import Status, Verification

# |lambda| <= ZERO_REL * max(1, max |lambda|) counts as a zero mode: rounding in an analytic Hessian is
# ~1e-16 * lambda_max * sqrt(n); true soft modes of jammed packings are many orders above 1e-9 * lambda_max.
ZERO_REL = 1e-9


def zero_threshold(eigenvalues: np.ndarray) -> float:
    scale = max(1.0, float(np.max(np.abs(eigenvalues)))) if eigenvalues.size else 1.0
    return ZERO_REL * scale


def free_grad_max(potential, g: np.ndarray) -> float:
    return float(np.max(np.abs(g[potential.free_index]))) if potential.nfree else 0.0


def rattler_dof(potential, x: np.ndarray) -> int:
    """Number of free DOF that belong to rattler particles (their Hessian rows are zero: true zero modes)."""
    mask = np.asarray(potential.rattler_mask(x), dtype=bool)
    if not mask.any():
        return 0
    per_dof = np.repeat(mask, potential.dim)
    return int(np.count_nonzero(per_dof[potential.free_index]))


def classify(eigenvalues: np.ndarray) -> tuple[int, int, int, float]:
    tol = zero_threshold(eigenvalues)
    n_neg = int(np.count_nonzero(eigenvalues < -tol))
    n_zero = int(np.count_nonzero(np.abs(eigenvalues) <= tol))
    return n_neg, n_zero, int(eigenvalues.size - n_neg - n_zero), tol


def verify(potential, x, expected_index: int, grad_tol: float | None = None) -> Verification:
    """Eigenvalues of the free-DOF Hessian at x; ``ok`` when exactly ``expected_index`` are negative (and, if
    ``grad_tol`` is given, max |grad V| over free DOF is at most grad_tol). Zero modes (rattlers, flat
    directions) are reported in ``n_zero`` and are neither negative nor positive."""
    x = np.asarray(x, dtype=np.float64)
    energy, g = potential.energy_gradient(x)
    gmax = free_grad_max(potential, g)
    H = potential.hessian(x)
    if not (np.all(np.isfinite(H)) and np.isfinite(energy) and np.isfinite(gmax)):
        return Verification(Status.RUNAWAY, "non-finite energy, gradient or Hessian", expected_index, -1, -1, -1, 0,
                            gmax, float("nan"), np.full(potential.nfree, np.nan))
    mode = None
    if expected_index == 0:  # a minimum needs no eigenvectors (eigvalsh is ~2x cheaper)
        lam = eigvalsh(H)
    else:
        lam, vec = eigh(H)
        mode = np.zeros(potential.ndof)
        if lam.size:
            mode[potential.free_index] = vec[:, 0]
    n_neg, n_zero, n_pos, tol = classify(lam)
    n_rat = rattler_dof(potential, x)
    problems = []
    if n_neg != expected_index:
        problems.append(f"{n_neg} negative Hessian eigenvalues, expected {expected_index}")
    if grad_tol is not None and gmax > grad_tol:
        problems.append(f"max |grad V| = {gmax:.3g} > {grad_tol:.3g}")
    if problems:
        status = Status.INDEX_NOT_ONE if expected_index == 1 and n_neg != 1 else (
            Status.NOT_MINIMUM if expected_index == 0 and n_neg != 0 else Status.NOT_CONVERGED)
        message = "; ".join(problems)
    else:
        status = Status.CONVERGED
        message = f"index {n_neg}, {n_zero} zero modes ({n_rat} rattler DOF), max |grad V| = {gmax:.3g}"
    return Verification(status, message, expected_index, n_neg, n_zero, n_pos, n_rat, gmax, tol, lam, mode)

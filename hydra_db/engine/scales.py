"""The system's own units, from which every engine threshold is derived (nothing is absolute).

- energy: ``potential.energy_scale`` (epsilon for soft particles);
- length: ``potential.length_scale`` (the mean contact distance);
- force (gradient): energy / length;
- stiffness: measured per configuration (largest Hessian eigenvalue, :func:`hydra_db.engine.linalg.stiffness`).

Rescaling epsilon by c multiplies energies, gradients and curvatures by c and divides flow times by c; rescaling
all lengths by s (radii, box, and the length parameters dist_ext, tol, tol_min, tol_sad, tol_diff) multiplies
gradients by 1/s and curvatures by 1/s^2. Thresholds written in these units make the same network come out,
up to those factors (tests/unit/test_scale_invariance.py).
"""

from __future__ import annotations


def force_scale(potential) -> float:
    """energy / length: the unit of |grad V|."""
    return float(potential.energy_scale) / float(potential.length_scale)


def gradient_tolerance(potential, params) -> float:
    """The absolute max |grad V| to which ``fast`` refines minima and saddles: ``params.refine_tol`` is relative
    to the system's force unit (energy_scale / length_scale)."""
    return float(params.refine_tol) * force_scale(potential)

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

from ..params import TABLE1_DT


def force_scale(potential) -> float:
    """energy / length: the unit of |grad V|."""
    return float(potential.energy_scale) / float(potential.length_scale)


def gradient_tolerance(potential, params) -> float:
    """The absolute max |grad V| to which ``fast`` refines minima and saddles: ``params.refine_tol`` is relative
    to the system's force unit (energy_scale / length_scale)."""
    return float(params.refine_tol) * force_scale(potential)


def paper_descent_gradient_tolerance(params) -> float:
    """The max |grad V| below which the ``paper`` descents stop. The authors stop when the scaled gradient
    ``paper_grad_scale * |grad V|`` is below ``tol_diff``: a gradient compared with a length, which holds only in
    Table 1's units. tol_diff / dt is a force in any units (length over flow time: unit mobility), so the rule is
    read as ``|grad V| < tol_diff / paper_grad_scale * TABLE1_DT / dt``: Table 1's rule on paper24 (dt = TABLE1_DT),
    and the same rule, up to the scale factors, for any epsilon and length (HSMParams.for_system scales dt as
    length^2 / energy). Before, an epsilon of 1e-6 stopped paper's descents early: on disks N = 64 a string
    took 2.0 million gradient calls against 3.3 million at epsilon = 1, from the same climb."""
    return float(params.tol_diff) / float(params.paper_grad_scale) * TABLE1_DT / float(params.dt)

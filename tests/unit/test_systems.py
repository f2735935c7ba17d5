"""Named systems, system files and the paper's 24-disk acceptance facts."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.optimize import minimize

from hydra_db.errors import HydraInputError
from hydra_db.systems import get_system, system_from_file, system_from_spec


def test_paper24_start_configuration():
    s = get_system("paper24")
    p = s.potential
    assert (p.n_particles, p.dim, p.nfree, p.pinned, p.boundary) == (24, 2, 46, (0,), "periodic")
    np.testing.assert_allclose(p.radii[:12], 0.13360268, atol=1e-8)  # paper: R_L = 0.1336
    np.testing.assert_allclose(p.radii[12:], 0.09543049, atol=1e-8)  # paper: R_S = 0.0954
    # ENGINE-NOTES: the start is not a minimum, max|grad V| = 3.6e-3 there
    assert np.abs(p.gradient(s.start)).max() == pytest.approx(3.6e-3, abs=5e-5)


def test_paper24_minimum_energy_and_hessian():
    """Acceptance: descending the start reaches E = 0.3776258257 (ENGINE-NOTES, measured), with Hessian
    eigenvalues 1.04 .. 261. The .mat file's erg_min_unique is 0.37764051, 1.5e-5 higher: the authors'
    descent stops early (their tolerance), so we test against the converged value."""
    s = get_system("paper24")
    p = s.potential
    res = minimize(p.energy_gradient, s.start, jac=True, method="L-BFGS-B",
                   options=dict(ftol=1e-16, gtol=1e-12, maxiter=20000, maxcor=30))
    assert res.fun == pytest.approx(0.3776258257, abs=1e-9)
    assert res.fun < 0.37764051  # below the authors' erg_min_unique
    assert np.linalg.norm(p.displacement(res.x, s.start)) == pytest.approx(0.22, abs=0.01)
    eig = np.linalg.eigvalsh(p.hessian(res.x))
    assert eig[0] == pytest.approx(1.04, abs=0.01)
    assert eig[-1] == pytest.approx(261, abs=1)

"""3-D spheres as a named system (issue 10, item 9): derivatives against finite differences, a descent to a
verified minimum and a fast climb to a verified linked saddle on small jammed packings, periodic and walled.

The packings are N = 32 bidisperse spheres at volume fractions 0.68-0.70, above random close packing
(~0.64), so the start descends to a jammed minimum with contacts. The system seed of each case was picked
where the default fast climb of string seed 0 converges; the test asserts what the engine claims (index,
stationarity, link) by independent checks, not the numbers it found."""

from __future__ import annotations

import numpy as np
import pytest
from test_potentials import fd_gradient, fd_hessian

from hydra_db.engine import climb, descend, verify
from hydra_db.identity import state_distance
from hydra_db.params import HSMParams
from hydra_db.systems import get_system

CASES = [dict(boundary="periodic", phi=0.70, seed=1), dict(boundary="walls", phi=0.68, seed=1)]


@pytest.mark.parametrize("alpha", [2.0, 2.5])
@pytest.mark.parametrize("boundary", ["periodic", "walls"])
def test_sphere_derivatives_match_finite_differences(boundary, alpha):
    s = get_system("spheres", n=16, phi=0.7, boundary=boundary, alpha=alpha, seed=3)
    p, x = s.potential, np.asarray(s.start)
    assert p.dim == 3 and p.ndof == 48
    g = p.gradient(x)
    assert np.abs(g).max() > 0  # overlapping spheres: the check is not 0 == 0
    fd = fd_gradient(p, x)
    fd[~p.free_mask] = 0.0  # the gradient protocol: pinned components (periodic: particle 0) are zero
    np.testing.assert_allclose(g, fd, atol=1e-7 * np.abs(fd).max())
    H = p.hessian(x)
    np.testing.assert_allclose(H, fd_hessian(p, x), atol=1e-6 * np.abs(H).max())


def test_spheres_hit_the_volume_fraction_and_name():
    s = get_system("spheres", n=33, phi=0.69, seed=2)
    p = s.potential
    assert (p.dim, p.box.tolist(), p.boundary) == (3, [1.0, 1.0, 1.0], "periodic")
    assert (4 / 3 * np.pi * p.radii**3).sum() == pytest.approx(0.69)
    assert s.name.startswith("spheres(n=33, phi=0.69")
    assert get_system("spheres").potential.n_particles == 32  # the defaults: n 32, phi 0.7
    assert (4 / 3 * np.pi * get_system("spheres").potential.radii**3).sum() == pytest.approx(0.7)


@pytest.mark.parametrize("case", CASES, ids=lambda c: c["boundary"])
def test_sphere_packing_descends_and_climbs_to_verified_states(case):
    s = get_system("spheres", n=32, **case)
    p = s.potential
    params = HSMParams()
    m = descend(p, s.start, params)
    assert m.success, m.message
    energy_scale = p.energy(s.start)  # the start's overlap energy
    assert 0 < m.energy < energy_scale  # jammed: contacts remain, and the descent went down
    check_min = verify(p, m.x, 0)
    assert check_min.status == "converged" and check_min.n_negative == 0, check_min.message

    c = climb(p, m.x, params, 0)
    assert c.success and c.linked, c.message
    check_sad = verify(p, c.saddle, 1)
    assert check_sad.status == "converged" and check_sad.n_negative == 1, check_sad.message
    assert c.energy > m.energy  # a barrier above the minimum it was climbed from
    assert state_distance(p, c.saddle, m.x) > params.tol_sad  # a different state, not the minimum again

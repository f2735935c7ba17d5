"""Contacts at the edge: within 1e-12 of touching (where the harmonic Hessian jumps), rattlers, coincident
particles, positions outside the box.

Pair law (Moakler & Newhall Eq. 2): V = epsilon (1 - r/sigma)^alpha for r < sigma. For alpha = 2 the radial
second derivative jumps from 2 epsilon / sigma^2 (r < sigma) to 0 (r > sigma); the gradient is continuous.
"""

from __future__ import annotations

import numpy as np
import pytest

from hydra_db.engine import Status, climb, descend, verify
from hydra_db.errors import HydraInputError
from hydra_db.params import HSMParams
from hydra_db.potentials.softdisks import SoftDisks, check_positions
from hydra_db.systems import get_system, system_from_spec

from .conftest import assert_climb_sane, assert_finite_result, minimum_of, run_isolated

pytestmark = pytest.mark.stress

R = 0.1  # two disks of radius 0.1 in a unit periodic box: sigma = 0.2, box >= 2 * contact distance
SIGMA = 2 * R


def two_disks(gap_rel: float, alpha: float = 2.0):
    """Two disks along x at r = sigma (1 + gap_rel); nothing pinned."""
    p = SoftDisks([R, R], [1.0, 1.0], alpha=alpha, pinned=[])
    x = np.array([0.3, 0.5, 0.3 + SIGMA * (1 + gap_rel), 0.5])
    return p, x


@pytest.mark.parametrize("alpha", [2.0, 2.5])
@pytest.mark.parametrize("gap_rel", [-1e-12, -1e-15, 0.0, 1e-15, 1e-12])
def test_contact_within_1e12_of_touching_is_finite(alpha, gap_rel):
    p, x = two_disks(gap_rel, alpha)
    e, g = p.energy_gradient(x)
    H = p.hessian(x)
    assert np.isfinite(e) and np.all(np.isfinite(g)) and np.all(np.isfinite(H))
    assert 0.0 <= e <= 1e-20  # (1e-12)^2: far below any tolerance
    assert np.max(np.abs(g)) <= 1e-10
    ver = verify(p, x, 0)
    assert np.all(np.isfinite(ver.eigenvalues)) and ver.n_negative == 0


def test_harmonic_hessian_jumps_at_contact_by_the_analytic_amount():
    # radial stiffness phi''(r) = 2 epsilon / sigma^2 just inside contact, 0 just outside
    inside = two_disks(-1e-12)[0].hessian(two_disks(-1e-12)[1])
    outside = two_disks(+1e-12)[0].hessian(two_disks(+1e-12)[1])
    assert inside[0, 0] == pytest.approx(2.0 / SIGMA**2, rel=1e-9)
    assert np.max(np.abs(outside)) == 0.0


@pytest.mark.timeout(120)
def test_packing_with_a_contact_at_touching_descends_and_climbs(paper24_min):
    # move one disk of the paper24 minimum along one of its bonds until that contact is 1e-12 from touching
    potential, x_min = paper24_min
    i, j = potential.contact_pairs(x_min)[0]
    x = x_min.copy()
    d = potential.displacement(x[2 * j:2 * j + 2], x[2 * i:2 * i + 2])
    r = np.linalg.norm(d)
    sigma = potential.radii[i] + potential.radii[j]
    if potential.free_mask[2 * j]:
        x[2 * j:2 * j + 2] += d / r * (sigma * (1 - 1e-12) - r)
    else:
        x[2 * i:2 * i + 2] -= d / r * (sigma * (1 - 1e-12) - r)
    e, g = potential.energy_gradient(x)
    assert np.isfinite(e) and np.all(np.isfinite(g)) and np.all(np.isfinite(potential.hessian(x)))
    m = descend(potential, x, HSMParams())
    assert m.status in (Status.CONVERGED, Status.NOT_MINIMUM, Status.NOT_CONVERGED) and m.message
    assert_finite_result(m)
    if m.success:
        params = HSMParams(method="fast")
        assert_climb_sane(potential, m.x, climb(potential, m.x, params, 0), params)


RATTLER_PACKING = {"n": 64, "phi": 0.86, "seed": 1}  # its minimum has one rattler (measured)


def test_rattler_packing_minimum_counts_rattler_zero_modes():
    system, m = minimum_of("disks", **RATTLER_PACKING)
    assert m.success, m.message
    rattlers = system.potential.rattler_mask(m.x)
    assert rattlers.sum() >= 1
    ver = m.verification
    # a rattler's free DOF are flat directions: zero modes, never negative
    assert ver.n_rattler_dof == system.potential.dim * int(rattlers.sum())
    assert ver.n_zero >= 1 and ver.n_negative == 0


def _climb_rattler(seed: int, n_step_max: int):
    system, m = minimum_of("disks", **RATTLER_PACKING)
    params = HSMParams(method="fast", n_step_max=n_step_max)
    c = climb(system.potential, m.x, params, seed)
    assert_climb_sane(system.potential, m.x, c, params)  # raises in the child -> reported as a failure
    return c.status, c.n_negative, c.n_zero


@pytest.mark.timeout(120)
@pytest.mark.parametrize("seed", [0, 1])
def test_climb_from_rattler_packing_is_sane(seed):
    status, n_negative, n_zero = run_isolated(_climb_rattler, (seed, 20_000), timeout=90)
    assert status in Status.ALL
    if status == Status.CONVERGED:
        assert n_negative == 1  # rattler zero modes did not count as unstable directions


def coincident(potential, x):
    y = np.array(x, dtype=np.float64)
    y[2:4] = y[4:6]  # particle 1 on top of particle 2
    return y


def test_coincident_particles_are_refused_by_the_system_layer(paper24_min):
    potential, x = paper24_min
    y = coincident(potential, x)
    with pytest.raises(HydraInputError, match="coincide"):
        check_positions(potential, y)
    spec = get_system("paper24").spec()
    spec["positions"] = y.reshape(-1, 2).tolist()
    with pytest.raises(HydraInputError, match="coincide"):
        system_from_spec(spec)


@pytest.mark.parametrize("entry", ["descend", "climb"])
def test_coincident_particles_are_refused_by_the_engine(paper24_min, entry):
    # the force between coincident centres has no direction; a descent that "converges" from there is not a result
    potential, x = paper24_min
    y = coincident(potential, x)
    with pytest.raises(HydraInputError, match="coincide"):
        if entry == "descend":
            descend(potential, y, HSMParams())
        else:
            climb(potential, y, HSMParams(n_step_max=100), 0)


def test_periodic_positions_outside_the_box_wrap(paper24_min):
    potential, x = paper24_min
    rng = np.random.default_rng(0)
    shifted = x + np.repeat(rng.integers(-3, 4, size=potential.n_particles), 2) * 1.0  # whole box lengths
    shifted[1::2] += rng.integers(-2, 3, size=potential.n_particles)
    e0, g0 = potential.energy_gradient(x)
    e1, g1 = potential.energy_gradient(shifted)
    assert e1 == pytest.approx(e0, rel=1e-12, abs=1e-15)
    np.testing.assert_allclose(g1, g0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(potential.hessian(shifted), potential.hessian(x), rtol=0, atol=1e-9)
    np.testing.assert_allclose(potential.wrap(shifted), potential.wrap(x), rtol=0, atol=1e-12)


def test_descent_from_unwrapped_start_reaches_the_same_minimum():
    system = get_system("paper24")
    p = system.potential
    rng = np.random.default_rng(1)
    unwrapped = system.start + np.repeat(rng.integers(-2, 3, size=p.n_particles), 2) * 1.0
    a = descend(p, system.start, HSMParams())
    b = descend(p, unwrapped, HSMParams())
    assert a.success and b.success
    assert np.linalg.norm(p.displacement(a.x, b.x)) <= 1e-8
    assert b.energy == pytest.approx(a.energy, abs=1e-12)


def test_walled_box_refuses_positions_outside():
    p = SoftDisks([0.1] * 4, [1.0, 1.0], boundary="walls")
    x = np.array([0.2, 0.2, 0.8, 0.2, 0.2, 0.8, 1.3, 0.8])
    with pytest.raises(HydraInputError, match="outside the walled box"):
        check_positions(p, x)

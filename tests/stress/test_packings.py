"""Random packings over N x phi: refused boxes, unjammed (flat) packings, jammed minima and climbs from them.

Grid: N in {8, 16, 32, 64, 128} x phi in {0.80, 0.84, 0.90, 1.0, 1.2}, bidisperse (size ratio 1.4), seed 0,
unit periodic box. A periodic box smaller than twice the largest contact distance (4 R_max > 1) is refused
by SoftDisks (the minimum image would miss overlaps with other images): N = 8 at phi = 1.2 is one. phi = 0.80
lies below the 2-D bidisperse jamming density (phi_J ~ 0.84, O'Hern et al., PRE 68, 011306 (2003)), so large
packings there relax to zero energy: the engine must say ``unjammed`` rather than hang or claim a minimum.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from hydra_db.engine import Status, climb, descend
from hydra_db.errors import HydraInputError
from hydra_db.params import HSMParams
from hydra_db.systems import get_system

from .conftest import assert_climb_sane, assert_finite_result, minimum_of, run_isolated

pytestmark = pytest.mark.stress

NS = (8, 16, 32, 64, 128)
PHIS = (0.80, 0.84, 0.90, 1.0, 1.2)
GRID = [(n, phi) for n in NS for phi in PHIS]
SIZE_RATIO = 1.4


def largest_radius(n: int, phi: float) -> float:
    """R_max of get_system("disks", n, phi): radii scaled so that sum(pi R^2) = phi in the unit box."""
    n_large = n // 2
    rel2 = n_large * SIZE_RATIO**2 + (n - n_large)
    return SIZE_RATIO * math.sqrt(phi / (math.pi * rel2))


def refused(n: int, phi: float) -> bool:
    return 4.0 * largest_radius(n, phi) > 1.0


def test_grid_has_refused_and_accepted_cases():
    # the grid exercises both branches; N = 8 at phi = 1.2 is refused (4 R_max = 1.09 > 1)
    assert refused(8, 1.2) and not refused(8, 0.8) and not refused(128, 1.2)


@pytest.mark.parametrize("n,phi", [c for c in GRID if refused(*c)])
def test_small_periodic_box_is_refused_clearly(n, phi):
    with pytest.raises(HydraInputError) as info:
        get_system("disks", n=n, phi=phi, seed=0)
    msg = str(info.value)
    assert "periodic box" in msg and "twice the largest contact distance" in msg
    assert "[1.0, 1.0]" in msg  # names the box it refused
    assert f"{4 * largest_radius(n, phi):.4g}"[:4] in msg  # and the contact range it needed


@pytest.mark.timeout(120)
@pytest.mark.parametrize("n,phi", [c for c in GRID if not refused(*c)])
def test_descent_reports_minimum_or_unjammed(n, phi):
    system, m = minimum_of("disks", n=n, phi=phi, seed=0)
    assert m.status in (Status.CONVERGED, Status.UNJAMMED), f"{m.status}: {m.message}"
    assert_finite_result(m)
    assert np.all(np.isfinite(m.x)) and m.x.shape == (system.potential.ndof,)
    if phi >= 0.9:
        assert m.status == Status.CONVERGED, "phi >= 0.9 is above jamming for every N here"
    if phi == 0.80 and n >= 32:
        assert m.status == Status.UNJAMMED, "phi = 0.80 is below jamming (finite-size jamming only at small N)"
    if m.status == Status.UNJAMMED:
        assert "unjammed" in m.message
        # energy ~0 (per particle <= 1e-10 epsilon) and a Hessian that is not positive definite: a flat region
        assert m.energy <= 1e-10 * n and m.n_zero + m.n_negative > 0
    else:
        assert m.verification.ok and m.n_negative == 0
        assert m.grad_max <= 1e-9
        assert m.energy > 0.0


def _climbs_from_unjammed(n: int, phi: float, n_step_max: int):
    system, m = minimum_of("disks", n=n, phi=phi, seed=0)
    params = HSMParams(method="fast", n_step_max=n_step_max)
    c = climb(system.potential, m.x, params, 0)
    return m.status, c.status, c.message, bool(np.all(np.isfinite(c.saddle)))


@pytest.mark.timeout(120)
@pytest.mark.parametrize("n", [16, 32, 64, 128])
def test_climb_from_unjammed_packing_fails_cleanly_and_returns(n):
    # a flat zero-energy region has no saddle to climb to: the string must give up with a status, quickly
    m_status, status, message, finite = run_isolated(_climbs_from_unjammed, (n, 0.80, 2000), timeout=45)
    assert m_status == Status.UNJAMMED
    assert status != Status.CONVERGED and status in Status.ALL
    assert message and finite


CLIMB_SLOW = {(128, phi) for phi in PHIS} | {(64, 0.84)}  # (64, 0.84): rattlers, measured > 4 min at Table 1


def _climb_case(n, phi):
    return pytest.param(n, phi, marks=[pytest.mark.slow] if (n, phi) in CLIMB_SLOW else [])


@pytest.mark.timeout(600)
@pytest.mark.parametrize("n,phi", [_climb_case(*c) for c in GRID if not refused(*c)])
def test_climb_from_each_jammed_minimum(n, phi):
    system, m = minimum_of("disks", n=n, phi=phi, seed=0)
    if m.status == Status.UNJAMMED:
        assert phi <= 0.84  # covered by the unjammed tests; nothing to climb from
        return
    params = HSMParams(method="fast")
    c = climb(system.potential, m.x, params, 1)
    assert_climb_sane(system.potential, m.x, c, params)


def _climb_rattler_packing(n_step_max: int):
    system, m = minimum_of("disks", n=64, phi=0.84, seed=0)
    c = climb(system.potential, m.x, HSMParams(method="fast", n_step_max=n_step_max), 1)
    return c.status, c.wall_s, c.grad_calls


@pytest.mark.timeout(120)
def test_climb_on_rattler_packing_bounded_by_n_step_max():
    # n_step_max bounds the work of a string: 2000 steps must not cost minutes (Table 1's 1e5 took > 4 min here)
    status, wall, calls = run_isolated(_climb_rattler_packing, (2000,), timeout=90)
    assert status in Status.ALL
    assert wall < 60, f"2000 steps took {wall:.0f} s ({calls} gradient calls)"


def test_phi_080_packings_are_unjammed_at_the_descent_for_large_n():
    # the same statement as above from the packing side: energy zero with many zero modes
    system, m = minimum_of("disks", n=64, phi=0.80, seed=0)
    assert m.status == Status.UNJAMMED
    assert m.n_zero >= system.potential.nfree // 2


def test_descent_from_unjammed_start_does_not_claim_a_minimum_with_paper_method():
    system = get_system("disks", n=32, phi=0.80, seed=0)
    m = descend(system.potential, system.start, HSMParams(method="paper", n_step_max=20_000))
    assert m.status in (Status.UNJAMMED, Status.NOT_CONVERGED), m.status
    assert m.status != Status.CONVERGED
    assert_finite_result(m)

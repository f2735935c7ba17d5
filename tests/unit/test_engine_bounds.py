"""Every engine loop is bounded for any valid input, and degenerate input is refused before any work.

Sources of the cases: issue 10's review findings (a rejected step that never shortened the step hung alpha < 2
descents; a descent from a minimum ran n_step_max * n_images steps; a system with every particle pinned spun)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from hydra_db.engine import Status, climb, descend
from hydra_db.engine.hydra import string_seed
from hydra_db.engine.scales import gradient_tolerance
from hydra_db.errors import HydraInputError
from hydra_db.params import HSMParams
from hydra_db.potentials.softdisks import SoftDisks
from hydra_db.systems import get_system, random_disks


def test_a_descent_that_starts_at_a_minimum_returns_at_once():
    system = get_system("paper24")
    params = HSMParams()
    m = descend(system.potential, system.start, params)
    again = descend(system.potential, m.x, params)
    assert again.status == Status.CONVERGED
    assert again.steps == 0 and again.grad_calls <= 2
    assert np.allclose(system.potential.displacement(again.x, m.x), 0.0)


def test_alpha_1_5_descends_and_climbs_within_bounds():
    # the Hessian diverges at contact for alpha < 2: a rejected step must shorten the step, or the loop stalls
    system = random_disks(n=32, phi=0.9, alpha=1.5, seed=1)
    pot = system.potential
    params = HSMParams.for_system(pot)
    t0 = time.perf_counter()
    m = descend(pot, system.start, params)
    assert m.status == Status.CONVERGED, m.message
    results = [climb(pot, m.x, params, string_seed(3, i)) for i in range(4)]
    assert time.perf_counter() - t0 < 120.0  # a generous hang guard, not a speed target (benchmarks/)
    assert all(r.status in Status.ALL and r.message for r in results)
    assert any(r.success for r in results), [r.message for r in results]


def test_alpha_3_climbs_hand_off_to_verified_linked_saddles():
    # the top of the supported range (issue 10: the hand-off works for alpha from 1.5 to 3): the contact
    # curvature vanishes at contact (phi'' ~ overlap), the softest law the engine supports
    system = random_disks(n=32, phi=0.9, alpha=3.0, seed=1)
    pot = system.potential
    params = HSMParams.for_system(pot)
    m = descend(pot, system.start, params)
    assert m.status == Status.CONVERGED, m.message
    results = [climb(pot, m.x, params, string_seed(3, i)) for i in range(4)]
    linked = [r for r in results if r.success]
    assert len(linked) >= 3, [r.message for r in results]
    tol = gradient_tolerance(pot, params)
    assert all(r.n_negative == 1 and r.linked and r.grad_max <= tol for r in linked), \
        [(r.n_negative, r.grad_max, tol) for r in linked]


def test_no_free_degrees_of_freedom_is_refused():
    with pytest.raises(HydraInputError, match="no free degrees of freedom"):
        SoftDisks([0.1, 0.1], [1.0, 1.0], pinned=[0, 1])


@pytest.mark.parametrize("kwargs,match", [
    ({"alpha": 1.0}, "alpha must be > 1"),
    ({"alpha": 0.5}, "alpha must be > 1"),
    ({"alpha": 1.2}, "allowed alpha >= 1.5"),
    ({"epsilon": 0.0}, "epsilon must be"),
    ({"epsilon": -1.0}, "epsilon must be"),
    ({"box": [0.3, 0.3]}, "minimum-image"),
    ({"pinned": [0, 0]}, "given twice"),
    ({"pinned": [0, 5]}, "out of range"),
])
def test_degenerate_systems_are_refused_up_front(kwargs, match):
    args = {"radii": [0.1, 0.1, 0.1], "box": [1.0, 1.0], **kwargs}
    with pytest.raises(HydraInputError, match=match):
        SoftDisks(**args)


def test_every_free_particle_a_rattler_is_refused_by_climb():
    # three disks far apart: every particle is a rattler, there is no basin and no direction to extend in
    pot = SoftDisks([0.05, 0.05, 0.05], [1.0, 1.0], pinned=[0])
    x = np.array([0.1, 0.1, 0.5, 0.5, 0.8, 0.2])
    r = climb(pot, x, HSMParams(), 0)
    assert r.status == Status.UNJAMMED  # zero energy: refused before any string is built


def test_paper_strings_stopped_short_of_a_saddle_are_not_stationary():
    # issue 10's review: with tol_diff = 1e-6 the paper method came back "converged, linked" at |grad V| = 2e-3
    system = get_system("paper24")
    pot = system.potential
    m = descend(pot, system.start, HSMParams())
    loose = HSMParams(method="paper", tol_diff=1e-6)
    results = [climb(pot, m.x, loose, string_seed(7, i)) for i in range(3)]
    assert any(r.status == Status.NOT_STATIONARY for r in results), [r.message for r in results]
    for r in results:
        if r.status == Status.NOT_STATIONARY:
            assert not r.success and "tighten tol_diff" in r.message
    # the paper's own tol_diff passes the same check on the same strings
    strict = [climb(pot, m.x, HSMParams(method="paper"), string_seed(7, i)) for i in range(1)]
    assert strict[0].status != Status.NOT_STATIONARY, strict[0].message

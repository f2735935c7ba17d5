"""State identity: minimum-image distances, rattler exclusion, contact hashes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hydra_db.errors import HydraInputError
from hydra_db.identity import contact_hash, rattler_mask, state_distance
from hydra_db.potentials.softdisks import SoftDisks
from hydra_db.systems import get_system


def test_distance_uses_the_minimum_image():
    # the authors' code gets this wrong: 0.001 and 0.999 in a unit periodic box are 0.002 apart
    p = SoftDisks([0.1, 0.1], [1.0, 1.0])
    a = np.array([0.5, 0.5, 0.001, 0.3])
    b = np.array([0.5, 0.5, 0.999, 0.3])
    assert state_distance(p, a, b) == pytest.approx(0.002, abs=1e-12)
    # unwrapped by whole boxes: same distance
    assert state_distance(p, a + np.array([0, 0, 5.0, -3.0]), b) == pytest.approx(0.002, abs=1e-12)
    walls = SoftDisks([0.1, 0.1], [1.0, 1.0], boundary="walls")
    assert state_distance(walls, a, b) == pytest.approx(0.998)


def test_exclude_drops_particles_and_is_validated():
    p = SoftDisks([0.1, 0.1, 0.1], [1.0, 1.0])
    a = np.array([0.1, 0.1, 0.5, 0.5, 0.8, 0.8])
    b = a + np.array([0, 0, 0.03, 0.04, 0.3, 0])
    assert state_distance(p, a, b) == pytest.approx(math.hypot(0.05, 0.3))
    assert state_distance(p, a, b, exclude=np.array([False, False, True])) == pytest.approx(0.05)
    with pytest.raises(HydraInputError, match="exclude"):
        state_distance(p, a, b, exclude=np.array([0, 0, 1]))
    with pytest.raises(HydraInputError, match="shape"):
        state_distance(p, a[:4], b)


def test_permutation_invariant_distance_matches_swapped_identical_disks():
    p = SoftDisks([0.1, 0.1, 0.1, 0.15], [1.0, 1.0])  # particle 0 pinned, 1 and 2 identical, 3 different
    a = np.array([0.5, 0.5, 0.2, 0.2, 0.7, 0.9, 0.3, 0.8])
    b = a.copy()
    b[2:4], b[4:6] = a[4:6], a[2:4]  # swap the two identical free disks
    b[5] += 0.01
    assert state_distance(p, a, b) > 0.5
    assert state_distance(p, a, b, permutation_invariant=True) == pytest.approx(0.01, abs=1e-12)
    # the different-sized disk is never relabelled
    c = a.copy()
    c[2:4], c[6:8] = a[6:8], a[2:4]
    assert state_distance(p, a, c, permutation_invariant=True) == pytest.approx(state_distance(p, a, c))
    with pytest.raises(HydraInputError, match="permutation_invariant"):
        state_distance(get_system("paper2d").potential, np.zeros(2), np.ones(2), permutation_invariant=True)


def _jammed_minimum():
    from scipy.optimize import minimize

    s = get_system("paper24")
    res = minimize(s.potential.energy_gradient, s.start, jac=True, method="L-BFGS-B",
                   options=dict(ftol=1e-16, gtol=1e-12, maxiter=20000))
    return s.potential, res.x


def test_contact_hash_invariant_under_wrapping_and_changes_when_a_contact_breaks():
    p, x = _jammed_minimum()
    h = contact_hash(p, x)
    assert len(h) == 16 and int(h, 16) >= 0
    shift = np.tile([3.0, -2.0], p.n_particles)
    assert contact_hash(p, x + shift) == h
    assert contact_hash(p, p.wrap(x)) == h
    # break one contact between non-rattlers: pull particle j away from i along their axis
    rattlers = rattler_mask(p, x)
    pairs = [tuple(q) for q in p.contact_pairs(x) if not rattlers[q[0]] and not rattlers[q[1]]]
    i, j = pairs[0]
    d = p.displacement(x[2 * j:2 * j + 2], x[2 * i:2 * i + 2])
    r = np.linalg.norm(d)
    sigma = p.radii[i] + p.radii[j]
    y = x.copy()
    y[2 * j:2 * j + 2] += d / r * (sigma - r + 1e-6)
    assert (i, j) not in {tuple(q) for q in p.contact_pairs(y)}
    assert contact_hash(p, y) != h


def test_contact_hash_ignores_rattlers():
    # a lone disk far from a jammed corner cluster: moving it does not change the hash
    p = SoftDisks([0.1] * 4, [0.5, 0.5], boundary="walls")
    x = np.array([0.25, 0.09, 0.09, 0.09, 0.41, 0.09, 0.25, 0.45])
    assert rattler_mask(p, x).tolist() == [False, False, False, True]
    y = x.copy()
    y[6] = 0.3
    assert contact_hash(p, y) == contact_hash(p, x)
    z = x.copy()
    z[1] = 0.2  # disk 0 leaves the floor: its wall contact breaks
    assert contact_hash(p, z) != contact_hash(p, x)


def test_analytic_surfaces_hash_to_a_constant():
    s = get_system("muller-brown")
    assert contact_hash(s.potential, s.start) == "none"
    assert not rattler_mask(s.potential, s.start).any()
    assert state_distance(s.potential, np.array([0.0, 0.0]), np.array([3.0, 4.0])) == pytest.approx(5.0)

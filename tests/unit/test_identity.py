"""State identity: minimum-image distances, rattler exclusion, contact hashes, and the identity rule."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hydra_db.errors import HydraInputError
from hydra_db.identity import (CONTACTS, ENERGY, FAR, SAME, CriticalPoint, clear_contact_change, contact_band,
                               contact_hash, energy_tolerance, identity_distance, identity_verdict, rattler_mask,
                               softest_curvature, state_distance, state_distances)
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


def test_batched_distances_are_the_per_pair_distance_with_each_pairs_exclusions():
    """state_distances (the one kernel behind the engine's, the store's and the analyses' identity distance)
    row by row equals state_distance with the union of the two masks; a bad mask or stack names its shape."""
    p = SoftDisks([0.1, 0.1, 0.1], [1.0, 1.0])
    rng = np.random.default_rng(7)
    a = rng.uniform(0, 1, 6)
    others = rng.uniform(0, 1, (5, 6))
    mine = np.array([False, True, False])
    theirs = rng.uniform(size=(5, 3)) < 0.4
    got = state_distances(p, a, others, mine, theirs)
    expected = [state_distance(p, a, b, exclude=mine | t) for b, t in zip(others, theirs)]
    assert got == pytest.approx(expected, rel=1e-14, abs=1e-15)
    assert state_distances(p, a, others) == pytest.approx([state_distance(p, a, b) for b in others], rel=1e-14)
    with pytest.raises(HydraInputError, match=r"exclude_others .*\(5, 3\)"):
        state_distances(p, a, others, mine, theirs[:4])
    with pytest.raises(HydraInputError, match=r"\(k, 6\)"):
        state_distances(p, a, others[:, :4])


def test_identity_distance_leaves_out_the_rattlers_of_either_state():
    # a lone disk (3) far from a jammed corner cluster rattles: moving it in its cage keeps the state
    p = SoftDisks([0.1] * 4, [0.5, 0.5], boundary="walls")
    x = np.array([0.25, 0.09, 0.09, 0.09, 0.41, 0.09, 0.25, 0.45])
    moved = x.copy()
    moved[6] = 0.3
    assert rattler_mask(p, x).tolist() == [False, False, False, True]
    assert identity_distance(p, x, moved) == 0.0
    assert state_distance(p, x, moved) == pytest.approx(0.05)
    # masks given are used as they are (none: the plain minimum-image distance)
    none = np.zeros(4, dtype=bool)
    assert identity_distance(p, x, moved, none, none) == pytest.approx(0.05)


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


# -- the identity rule ------------------------------------------------------------------------------
TOL_SAD = 1e-2  # HSMParams' default tol_sad


def test_softest_curvature_skips_the_zero_modes():
    # a saddle: one negative mode, two (rattler) zero modes of either sign, then the positive ones
    assert softest_curvature([-1.9, -3e-13, 2e-13, 0.21, 1.4], 2) == pytest.approx(0.21)
    assert softest_curvature([-0.05, 0.0, 0.3], 1) == pytest.approx(0.05)  # a soft unstable mode is the softest
    # no stored positive non-zero mode: the softest positive one is not among the lowest stored -> unknown
    assert softest_curvature([-1.9, 1e-13, 2e-13], 2) is None
    assert softest_curvature([1e-13, 2e-13], 2) is None
    assert softest_curvature(None, 0) is None and softest_curvature([0.3], None) is None


def test_the_measured_nearby_saddles_are_two_states_in_fast_and_one_in_paper(twin_saddles):
    pot, _, (a, b) = twin_saddles
    assert max(a.grad_max, b.grad_max) <= 1e-10
    d = state_distance(pot, a.coords, b.coords, exclude=a.rattler_mask(pot) | b.rattler_mask(pot))
    assert 0.5 * TOL_SAD < d < TOL_SAD  # within tol_sad: the distance alone merges them
    gap = abs(a.energy - b.energy)
    assert 1e-5 < gap < 1e-4  # the 2.2e-5
    assert energy_tolerance(pot, a, b) < 1e-6 * gap
    assert identity_verdict(pot, a, b, TOL_SAD, strict=True) == ENERGY
    assert identity_verdict(pot, a, b, TOL_SAD, strict=False) == SAME  # paper: the paper's tolerance
    assert identity_verdict(pot, a, b, 0.5 * d, strict=False) == FAR
    # their contact networks differ as well: one contact moves (a clear change, far outside the band)
    assert contact_hash(pot, a.coords) != contact_hash(pot, b.coords)
    assert clear_contact_change(pot, a.coords, b.coords, contact_band(pot, a, b)) is not None
    same_energy = CriticalPoint(b.coords, a.energy, b.grad_max, b.softest)
    assert identity_verdict(pot, a, same_energy, TOL_SAD, strict=True) == CONTACTS


def test_a_copy_perturbed_within_its_accuracy_is_the_same_state(twin_saddles):
    from hydra_db.engine.verification import free_grad_max

    pot, _, (a, _) = twin_saddles
    rng = np.random.default_rng(11)
    for size in (1e-9, 1e-7, 1e-6):
        u = rng.normal(size=pot.ndof) * pot.free_mask
        y = a.coords + size * u / np.linalg.norm(u)
        energy, g = pot.energy_gradient(y)
        copy = CriticalPoint(y, energy, free_grad_max(pot, g), a.softest)
        assert identity_verdict(pot, a, copy, TOL_SAD, strict=True) == SAME
        if size >= 1e-7:  # the energy moved by more than rounding: the gradient term of the bound is needed
            assert abs(energy - a.energy) > 64 * np.finfo(float).eps * pot.n_particles
        # the same copy claiming the original's accuracy is not a copy: its energy is off by far more
        if size == 1e-6:
            claimed = CriticalPoint(y, energy, a.grad_max, a.softest)
            assert identity_verdict(pot, a, claimed, TOL_SAD, strict=True) == ENERGY


def _marginal_square():
    """Four disks in a 2x2 walled box, the two large ones on a diagonal *touching exactly* (r = sigma): each
    disk is held by two walls and two disks, and the large radius is found (secant on the contact gap of the
    relaxed packing) so that the diagonal pair sits on the contact edge. A minimum with one marginal contact."""
    from hydra_db.engine import descend
    from hydra_db.params import HSMParams

    start = np.array([0.55, 0.55, 1.45, 0.45, 0.45, 1.45, 1.45, 1.45])

    def relaxed(big):
        pot = SoftDisks([big, 0.45, 0.45, big], [2.0, 2.0], boundary="walls")
        x = descend(pot, start, HSMParams()).x
        return np.linalg.norm(x[6:8] - x[0:2]) / 2 - big, pot, x

    r0, r1 = 0.55, 0.65
    f0, f1 = relaxed(r0)[0], relaxed(r1)[0]
    for _ in range(30):
        if f1 == f0:
            break
        r0, f0, r1 = r1, f1, r1 - f1 * (r1 - r0) / (f1 - f0)
        f1, pot, x = relaxed(r1)
        if abs(f1) <= 1e-14:
            break
    return pot, x, f1


def test_a_contact_at_the_edge_does_not_split_a_state():
    pot, x, gap = _marginal_square()
    assert abs(gap) <= 1e-14  # the diagonal pair touches to rounding
    assert not pot.rattler_mask(x).any()
    axis = (x[6:8] - x[0:2]) / np.linalg.norm(x[6:8] - x[0:2])

    def squeezed(s):  # the diagonal pair moved s closer on each side
        y = x.copy()
        y[0:2] += s * axis
        y[6:8] -= s * axis
        return y

    a = CriticalPoint(squeezed(-1e-13), pot.energy(squeezed(-1e-13)), measure=True)  # just apart
    b = CriticalPoint(squeezed(1e-13), pot.energy(squeezed(1e-13)), measure=True)  # just in contact
    assert contact_hash(pot, a.coords) != contact_hash(pot, b.coords)  # the hash alone would split it
    assert identity_verdict(pot, a, b, TOL_SAD, strict=True) == SAME
    # the band follows the accuracy: copies 1e-6 off the edge, at their own (measured) gradient, are one state;
    # claimed converged to 1e-15, the same pair is clearly made in one and clearly broken in the other
    a = CriticalPoint(squeezed(-1e-6), pot.energy(squeezed(-1e-6)), measure=True)
    b = CriticalPoint(squeezed(1e-6), pot.energy(squeezed(1e-6)), measure=True)
    assert identity_verdict(pot, a, b, TOL_SAD, strict=True) == SAME
    assert contact_band(pot, a, b) > 1e-6
    exact_a = CriticalPoint(a.coords, a.energy, 1e-15, a.softest)
    exact_b = CriticalPoint(b.coords, a.energy, 1e-15, b.softest)  # (the energies made equal: contacts alone)
    assert contact_band(pot, exact_a, exact_b) < 1e-12
    assert clear_contact_change(pot, exact_a.coords, exact_b.coords, contact_band(pot, exact_a, exact_b)) == (0, 3)
    assert identity_verdict(pot, exact_a, exact_b, TOL_SAD, strict=True) == CONTACTS


def test_wall_contacts_at_the_edge_and_clearly_changed():
    p = SoftDisks([0.1] * 4, [0.5, 0.5], boundary="walls")
    x = np.array([0.25, 0.09, 0.09, 0.09, 0.41, 0.09, 0.25, 0.45])
    y = x.copy()
    y[1] = 0.1 + 1e-13  # disk 0 just off the floor: inside any band
    assert clear_contact_change(p, x, y, band=1e-12) is None
    y[1] = 0.2  # clearly off the floor (and out of its pair contacts)
    assert clear_contact_change(p, x, y, band=1e-12) is not None


def test_unknown_accuracy_compares_by_distance_only(twin_saddles):
    pot, _, (a, b) = twin_saddles
    bare = CriticalPoint(b.coords, b.energy)  # no gradient, no eigenvalues, not measurable
    assert identity_verdict(pot, a, bare, TOL_SAD, strict=True) == SAME
    measured = CriticalPoint(b.coords, b.energy, measure=True)  # measured on demand: the two states again
    assert identity_verdict(pot, a, measured, TOL_SAD, strict=True) == ENERGY
    assert measured.softest == pytest.approx(b.softest, rel=1e-6)


def test_hydra_step_keeps_the_nearby_saddles_apart(twin_saddles):
    """hydra_step from the twins' minimum, seed 5: its first two strings reach the two saddles (the third
    string the first again); the paper's tolerance alone would have merged them."""
    from hydra_db.engine.hydra import hydra_step
    from hydra_db.params import HSMParams

    pot, x_min, (a, b) = twin_saddles
    step = hydra_step(pot, x_min, HSMParams(method="fast", n_strings=3), seed=5, processes=1)
    energies = sorted(s["energy"] for s in step.saddles)
    assert len(step.saddles) == 2, energies
    assert energies == pytest.approx(sorted([a.energy, b.energy]), abs=1e-9)
    assert sorted(s["n_strings"] for s in step.saddles) == [1, 2]
    assert [r.saddle for r in step.strings] == [0, 1, 0]


def test_a_climb_does_not_stop_into_the_nearby_other_saddle(twin_saddles):
    """match_known_saddle (a fast climb's early stop) uses the same rule: the twin 0.008 away is not a match,
    the saddle itself (its refined copy) is."""
    from hydra_db.engine.climbing import match_known_saddle

    pot, _, (a, b) = twin_saddles
    none = np.zeros(pot.n_particles, dtype=bool)
    assert match_known_saddle(pot, a.coords, [(b.coords, b.energy, none)], TOL_SAD) == -1
    rng = np.random.default_rng(8)
    u = rng.normal(size=pot.ndof) * pot.free_mask
    refined_again = a.coords + 1e-9 * u / np.linalg.norm(u)
    known = [(b.coords, b.energy, none), (a.coords, a.energy, none)]
    assert match_known_saddle(pot, refined_again, known, TOL_SAD) == 1


@pytest.mark.parametrize("energy_unit, length_unit", [(1e-9, 1.0), (1e6, 1.0), (1.0, 0.01), (1.0, 100.0)])
def test_the_rule_is_scale_free(energy_unit, length_unit, twin_saddles):
    """The twins and a copy within accuracy in units rescaled by epsilon and by the box length (tol scaled with
    the lengths): the same verdicts, and the energy tolerance and contact band scale as energy and length.
    Gradients, curvatures and energies are recomputed in the new units."""
    from hydra_db.engine.verification import ZERO_REL, free_grad_max, verify

    pot, _, (a, b) = twin_saddles
    spec = pot.spec()
    scaled = SoftDisks(np.array(spec["radii"]) * length_unit, np.array(spec["box"]) * length_unit,
                       epsilon=spec["epsilon"] * energy_unit, pinned=spec["pinned"])
    rng = np.random.default_rng(3)
    u = rng.normal(size=pot.ndof) * pot.free_mask
    copy = a.coords + 1e-7 * u / np.linalg.norm(u)

    def point(p, x):
        energy, g = p.energy_gradient(x)
        lam = verify(p, x, 0).eigenvalues
        # zero modes counted relative to the largest |eigenvalue| (verification.zero_threshold still floors that
        # scale at 1, which is not scale-free: issue 10, item 1; at epsilon = 1e-9 it counts the soft modes as zero)
        n_zero = int(np.count_nonzero(np.abs(lam) <= ZERO_REL * np.max(np.abs(lam))))
        return CriticalPoint.of(x, energy, free_grad_max(p, g), lam[:6], n_zero)

    pa, pb, pc = (point(scaled, x * length_unit) for x in (a.coords, b.coords, copy))
    assert identity_verdict(scaled, pa, pb, TOL_SAD * length_unit, strict=True) == ENERGY
    assert identity_verdict(scaled, pa, pc, TOL_SAD * length_unit, strict=True) == SAME
    qa, qc = point(pot, a.coords), point(pot, copy)
    assert contact_band(scaled, pa, pc) == pytest.approx(length_unit * contact_band(pot, qa, qc), rel=1e-4)
    # (the rounding term is the only part that scales differently, and it is far below the gradient term here)
    assert energy_tolerance(scaled, pa, pc) == pytest.approx(energy_unit * energy_tolerance(pot, qa, qc), rel=1e-3)


def test_an_unknown_curvature_is_borrowed_from_the_other_state(twin_saddles):
    """Many rattler zero modes can push a state's softest non-zero mode out of its stored lowest eigenvalues;
    the pair's known one stands in (copies share a Hessian), so the rule still tells the twins apart."""
    from hydra_db.identity import pair_curvatures

    pot, _, (a, b) = twin_saddles
    crowded = CriticalPoint.of(b.coords, b.energy, b.grad_max, [-1.9, 0, 0, 0, 0, 0], 5)
    assert crowded.softest is None
    assert pair_curvatures(pot, a, crowded) == (a.softest, a.softest)
    assert identity_verdict(pot, a, crowded, TOL_SAD, strict=True) == ENERGY
    unknown_both = CriticalPoint.of(a.coords, a.energy, a.grad_max, [-1.9, 0, 0, 0, 0, 0], 5)
    assert pair_curvatures(pot, unknown_both, crowded) is None
    assert identity_verdict(pot, unknown_both, crowded, TOL_SAD, strict=True) == SAME  # distance only

"""Potentials: derivatives against finite differences, batching, neighbour lists, geometry, validation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hydra_db.errors import HydraInputError
from hydra_db.potentials.softdisks import SoftDisks, check_positions
from hydra_db.systems import get_system


def fd_gradient(potential, x, h=1e-6):
    g = np.zeros_like(x)
    for q in range(x.size):
        e = np.zeros_like(x)
        e[q] = h
        g[q] = (potential.energy(x + e) - potential.energy(x - e)) / (2 * h)
    return g


def fd_hessian(potential, x, h=1e-6):
    """Central differences of the analytic gradient, restricted to the free DOF."""
    idx = potential.free_index
    H = np.zeros((idx.size, idx.size))
    for col, q in enumerate(idx):
        e = np.zeros_like(x)
        e[q] = h
        H[:, col] = (potential.gradient(x + e)[idx] - potential.gradient(x - e)[idx]) / (2 * h)
    return H


def dense_disks(n=12, boundary="periodic", alpha=2.0, dim=2, seed=3, pinned=None, phi=1.1):
    """A compressed random configuration: many contacts, none at exactly r = sigma."""
    rng = np.random.default_rng(seed)
    radii = np.where(np.arange(n) < n // 2, 1.4, 1.0)
    unit = math.pi if dim == 2 else 4 * math.pi / 3
    side = (unit * np.sum(radii**dim) / phi) ** (1 / dim)
    box = [side] * dim
    p = SoftDisks(radii, box, boundary=boundary, alpha=alpha, pinned=pinned)
    if boundary == "periodic":
        x = rng.uniform(0, side, (n, dim))
    else:
        x = rng.uniform(0.3, side - 0.3, (n, dim))  # some disks overlap the walls
    return p, x.ravel()


SOFT_CASES = [
    dict(boundary="periodic", alpha=2.0),
    dict(boundary="periodic", alpha=2.5),
    dict(boundary="walls", alpha=2.0),
    dict(boundary="walls", alpha=2.5),
    dict(boundary="walls", alpha=2.0, pinned=[1, 4]),
    dict(boundary="periodic", alpha=2.0, dim=3, n=40),
    dict(boundary="walls", alpha=2.5, dim=3, n=16),
]


@pytest.mark.parametrize("case", SOFT_CASES, ids=lambda c: "-".join(f"{k}{v}" for k, v in c.items()))
def test_soft_disk_gradient_matches_finite_differences(case):
    p, x = dense_disks(**case)
    g = p.gradient(x)
    fd = fd_gradient(p, x)
    fd[~p.free_mask] = 0.0  # protocol: pinned components are zero
    assert p.energy(x) > 0.0
    np.testing.assert_allclose(g, fd, atol=1e-7 * max(1.0, np.abs(fd).max()))
    assert np.all(g[~p.free_mask] == 0.0)


@pytest.mark.parametrize("case", SOFT_CASES, ids=lambda c: "-".join(f"{k}{v}" for k, v in c.items()))
def test_soft_disk_hessian_matches_finite_differences(case):
    p, x = dense_disks(**case)
    H = p.hessian(x)
    assert H.shape == (p.nfree, p.nfree)
    np.testing.assert_allclose(H, H.T, atol=1e-12)
    np.testing.assert_allclose(H, fd_hessian(p, x), atol=1e-6 * max(1.0, np.abs(H).max()))


def test_gradient_across_the_periodic_boundary():
    # two disks touching through the x boundary: 0.02 and 0.98 are 0.04 apart, sigma = 0.1
    p = SoftDisks([0.05, 0.05], [1.0, 1.0], pinned=[])
    x = np.array([0.02, 0.5, 0.98, 0.5])
    e, g = p.energy_gradient(x)
    assert e == pytest.approx((1 - 0.04 / 0.1) ** 2)
    # disk 0 is pushed to +x (away from its image neighbour at -0.02)
    assert g[0] < 0 and g[2] > 0
    np.testing.assert_allclose(g, fd_gradient(p, x), atol=1e-8)
    # unwrapped by whole boxes: same energy and gradient
    shifted = x + np.array([3.0, -2.0, -5.0, 7.0])
    e2, g2 = p.energy_gradient(shifted)
    assert e2 == pytest.approx(e, rel=1e-12)
    np.testing.assert_allclose(g2, g, atol=1e-12)


def test_wall_energy_is_the_papers_law():
    p = SoftDisks([0.1], [1.0, 1.0], boundary="walls")
    x = np.array([0.04, 0.5])  # 0.04 from the wall at x = 0
    e, g = p.energy_gradient(x)
    assert e == pytest.approx((1 - 0.04 / 0.1) ** 2)
    assert g[0] == pytest.approx(-2 * (1 - 0.4) / 0.1)  # pushed to +x: -dV/dx > 0
    assert g[1] == 0.0


@pytest.mark.parametrize("name", ["paper2d", "muller-brown"])
def test_analytic_gradients_and_hessians(name):
    p = get_system(name).potential
    rng = np.random.default_rng(1)
    for x in rng.uniform(-1.0, 1.0, (5, 2)):
        np.testing.assert_allclose(p.gradient(x), fd_gradient(p, x), rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(p.hessian(x), fd_hessian(p, x), rtol=1e-5, atol=1e-5)


def test_batched_equals_looped():
    p, x = dense_disks(n=20, boundary="walls", alpha=2.5)
    rng = np.random.default_rng(7)
    X = x + rng.normal(0, 0.2, (6, x.size))
    E, G = p.energy_gradient_batch(X)
    for k in range(6):
        e, g = p.energy_gradient(X[k])
        assert E[k] == e
        np.testing.assert_array_equal(G[k], g)
    # out= buffers are filled in place
    out = (np.empty(6), np.empty_like(X))
    res = p.energy_gradient_batch(X, out=out)
    assert res[0] is out[0] and res[1] is out[1]
    np.testing.assert_array_equal(out[0], E)


@pytest.mark.parametrize("boundary", ["periodic", "walls"])
@pytest.mark.parametrize("dim", [2, 3])
def test_cell_list_equals_all_pairs(boundary, dim):
    n = 300 if dim == 2 else 400
    system = get_system("disks", n=n, phi=0.85 if dim == 2 else 0.6, boundary=boundary, seed=5, dim=dim)
    cells = system.potential
    assert cells.uses_cells
    pairs = SoftDisks(cells.radii, cells.box, boundary=boundary, neighbor="all_pairs")
    rng = np.random.default_rng(2)
    X = system.start + rng.normal(0, 0.01, (3, system.start.size))
    if boundary == "periodic":
        X[1] += 1.0  # unwrapped copies
    else:
        X = np.clip(X, 0, 1)
    E1, G1 = cells.energy_gradient_batch(X)
    E2, G2 = pairs.energy_gradient_batch(X)
    np.testing.assert_allclose(E1, E2, rtol=1e-12)
    np.testing.assert_allclose(G1, G2, atol=1e-12)
    np.testing.assert_array_equal(cells.contact_pairs(X[0]), pairs.contact_pairs(X[0]))
    assert cells.contact_pairs(X[0]).shape[0] > n  # a dense packing, the comparison is not vacuous


def test_small_periodic_box_falls_back_to_all_pairs():
    # a box of 2 cells per side cannot use the half-shell cell search
    p = SoftDisks([0.2] * 150, [1.0, 1.0], neighbor="cells", pinned=[])
    assert not p.uses_cells
    assert SoftDisks([0.01] * 150, [1.0, 1.0]).uses_cells
    assert not SoftDisks([0.01] * 150, [1.0, 1.0], neighbor="all_pairs").uses_cells


# -- geometry --------------------------------------------------------------------------------------
def test_displacement_and_wrap():
    p = SoftDisks([0.1, 0.1], [1.0, 2.0])
    a = np.array([0.001, 1.999, 0.5, 0.5])
    b = np.array([0.999, 0.001, 0.5, 2.5])
    np.testing.assert_allclose(p.displacement(a, b), [0.002, -0.002, 0.0, 0.0], atol=1e-12)
    stacked = p.displacement(np.stack([a, a]), b)
    assert stacked.shape == (2, 4)
    w = p.wrap(np.array([-0.25, 4.5, 1.0, -1e-18]))
    np.testing.assert_allclose(w, [0.75, 0.5, 0.0, 0.0], atol=1e-15)
    assert np.all((w >= 0) & (w < np.tile(p.box, 2)))
    walls = SoftDisks([0.1, 0.1], [1.0, 1.0], boundary="walls")
    np.testing.assert_allclose(walls.displacement(a[:4], b[:4]), a - b)


def test_contacts_and_recursive_rattlers():
    # a triangle of mutually touching disks 0,1,2, plus disk 3 touching only 0 and 1 (2 contacts: rattler),
    # plus disk 4 touching nothing. In 2-D a non-rattler needs 3 contacts, so after removing 3 the
    # triangle members each have 2 contacts and are removed too.
    radii = [0.1] * 5
    p = SoftDisks(radii, [3.0, 3.0], pinned=[])
    s = 0.19  # centre spacing < sigma = 0.2
    tri = [(1.0, 1.0), (1.0 + s, 1.0), (1.0 + s / 2, 1.0 + s * math.sqrt(3) / 2)]
    x = np.array(tri + [(1.0 + s / 2, 1.0 - s * math.sqrt(3) / 2), (2.5, 2.5)]).ravel()
    pairs = p.contact_pairs(x)
    np.testing.assert_array_equal(pairs, [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3]])
    np.testing.assert_array_equal(p.rattler_mask(x), [True] * 5)
    # walls count as contacts: a disk in a corner has two
    q = SoftDisks([0.1, 0.1], [1.0, 1.0], boundary="walls")
    y = np.array([0.09, 0.09, 0.27, 0.09])  # disk 0 in the corner, disk 1 on the floor touching disk 0
    assert q.wall_contacts(y).tolist() == [[0, 0, 0], [0, 1, 0], [1, 1, 0]]
    # disk 0: 2 walls + disk 1 = 3 contacts; disk 1: floor + disk 0 = 2 -> rattler; then disk 0 has 2
    np.testing.assert_array_equal(q.rattler_mask(y), [True, True])
    z = np.array([0.09, 0.09, 0.27, 0.09, 0.09, 0.27])
    q3 = SoftDisks([0.1] * 3, [1.0, 1.0], boundary="walls")
    # disk 0: 2 walls + 2 disks = 4; disks 1, 2: 1 wall + 1 disk = 2 -> rattlers; disk 0 then has 2
    np.testing.assert_array_equal(q3.rattler_mask(z), [True, True, True])


def test_non_rattler_survives():
    # disks 1 and 2 sit in the two bottom corners (2 walls each), disk 0 between them on the floor:
    # each has exactly 3 contacts, so none is a rattler; disk 3 touches only the top wall
    q = SoftDisks([0.1] * 4, [0.5, 0.5], boundary="walls")
    x = np.array([0.25, 0.09, 0.09, 0.09, 0.41, 0.09, 0.25, 0.45])
    np.testing.assert_array_equal(q.contact_pairs(x), [[0, 1], [0, 2]])
    np.testing.assert_array_equal(q.rattler_mask(x), [False, False, False, True])


def test_marginal_rattlers_touch_their_neighbours_while_gates_are_pressed():
    # a chain 0 - 1 - 2 along x with overlaps 1 - r/sigma = 0.05 (disk 1 squeezed between two contacts at the
    # packing's force: a gate), and disks 3 - 4 touching at an overlap 1e-4 of it. Every disk has fewer than 3
    # contacts, so all are rattlers; only 3 and 4 (overlap far below the median, 0.05) only touch.
    p = SoftDisks([0.1] * 5, [4.0, 4.0], pinned=[])
    d = 0.2 * (1 - 0.05)
    x = np.array([(1.0, 1.0), (1.0 + d, 1.0), (1.0 + 2 * d, 1.0), (3.0, 3.0), (3.0 + 0.2 * (1 - 5e-6), 3.0)]).ravel()
    np.testing.assert_array_equal(p.rattler_mask(x), [True] * 5)
    np.testing.assert_array_equal(p.marginal_rattlers(x, 0.05), [False, False, False, True, True])
    # the caller's rattler mask stands in for the contact search; a mask with none gives none
    np.testing.assert_array_equal(p.marginal_rattlers(x, 0.05, p.rattler_mask(x)), [False, False, False, True, True])
    assert not p.marginal_rattlers(x, 0.05, np.zeros(5, dtype=bool)).any()
    # a rattler touching a wall is never marginal (a wall's overlap is not among the pair overlaps); one that
    # touches nothing is
    q = SoftDisks([0.1] * 2, [1.0, 1.0], boundary="walls")
    y = np.array([0.5, 0.0999999, 0.5, 0.6])
    assert q.wall_contacts(y).tolist() == [[0, 1, 0]] and q.contact_pairs(y).size == 0
    assert q.rattler_mask(y).tolist() == [True, True]
    assert q.marginal_rattlers(y, 0.05).tolist() == [False, True]


# -- validation ------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs, word",
    [
        (dict(radii=[0.1, -0.1], box=[1, 1]), "radii"),
        (dict(radii=[0.1, float("nan")], box=[1, 1]), "radii"),
        (dict(radii=[], box=[1, 1]), "radii"),
        (dict(radii=[[0.1]], box=[1, 1]), "radii"),
        (dict(radii=[0.1, 0.1], box=[1, 0]), "box"),
        (dict(radii=[0.1, 0.1], box=[1]), "box"),
        (dict(radii=[0.1, 0.1], box=[1, float("inf")]), "box"),
        (dict(radii=[0.6, 0.1], box=[1, 1]), "box"),
        (dict(radii=[0.6, 0.1], box=[1, 1], boundary="walls"), "box"),
        (dict(radii=[0.1, 0.1], box=[1, 1], boundary="open"), "boundary"),
        (dict(radii=[0.1, 0.1], box=[1, 1], alpha=1.0), "alpha"),
        (dict(radii=[0.1, 0.1], box=[1, 1], alpha="x"), "alpha"),
        (dict(radii=[0.1, 0.1], box=[1, 1], epsilon=0.0), "epsilon"),
        (dict(radii=[0.1, 0.1], box=[1, 1], pinned=[2]), "pinned"),
        (dict(radii=[0.1, 0.1], box=[1, 1], pinned=[0.5]), "pinned"),
        (dict(radii=[0.1, 0.1], box=[1, 1], pinned=[0, 0]), "pinned"),
        (dict(radii=[0.1, 0.1], box=[1, 1], neighbor="verlet"), "neighbor"),
    ],
)
def test_constructor_validation_names_the_parameter(kwargs, word):
    with pytest.raises(HydraInputError, match=word):
        SoftDisks(**kwargs)


def test_pinning_defaults():
    assert SoftDisks([0.1, 0.1], [1, 1]).pinned == (0,)
    assert SoftDisks([0.1, 0.1], [1, 1], boundary="walls").pinned == ()
    p = SoftDisks([0.1, 0.1, 0.1], [1, 1, 1], pinned=[2])
    assert p.dim == 3 and p.nfree == 6
    np.testing.assert_array_equal(p.free_mask, [True] * 6 + [False] * 3)


def test_check_positions():
    p = SoftDisks([0.1, 0.1], [1.0, 1.0])
    np.testing.assert_array_equal(check_positions(p, [[0.2, 0.2], [1.5, -0.3]]), [0.2, 0.2, 1.5, -0.3])
    with pytest.raises(HydraInputError, match="shape"):
        check_positions(p, [0.1, 0.2, 0.3])
    with pytest.raises(HydraInputError, match="finite"):
        check_positions(p, [0.1, np.nan, 0.3, 0.4])
    with pytest.raises(HydraInputError, match="coincide"):
        check_positions(p, [0.0, 0.5, 1.0, 0.5])  # same point through the boundary
    walls = SoftDisks([0.1, 0.1], [1.0, 1.0], boundary="walls")
    with pytest.raises(HydraInputError, match="outside"):
        check_positions(walls, [0.2, 0.2, 1.5, 0.3])
    check_positions(get_system("paper2d").potential, [0.3, 0.4])


def test_spec_lists_the_parameters():
    p = SoftDisks([0.1, 0.2], [1.0, 2.0], boundary="walls", alpha=2.5, epsilon=3.0, pinned=[1])
    assert p.spec() == {"kind": "soft_disks", "radii": [0.1, 0.2], "box": [1.0, 2.0], "boundary": "walls",
                        "alpha": 2.5, "epsilon": 3.0, "pinned": [1]}


# -- properties ------------------------------------------------------------------------------------
coords = st.lists(st.floats(-3.0, 3.0, allow_nan=False), min_size=16, max_size=16)


@settings(max_examples=40, deadline=None)
@given(coords, st.floats(-5, 5), st.floats(-5, 5), st.sampled_from([2.0, 2.5]))
def test_periodic_energy_translation_invariant_and_forces_balance(xs, tx, ty, alpha):
    p = SoftDisks([0.3, 0.3, 0.2, 0.2, 0.25, 0.3, 0.2, 0.25], [1.5, 1.5], alpha=alpha, pinned=[])
    x = np.array(xs)
    e, g = p.energy_gradient(x)
    assert e >= 0.0
    e2 = p.energy(x + np.tile([tx, ty], 8))
    assert e2 == pytest.approx(e, rel=1e-9, abs=1e-12)
    # Newton's third law: with nothing pinned, the net force vanishes
    np.testing.assert_allclose(g.reshape(8, 2).sum(axis=0), 0.0, atol=1e-9 * max(1.0, np.abs(g).max()))


@settings(max_examples=30, deadline=None)
@given(st.lists(st.floats(0.0, 1.0, allow_nan=False), min_size=12, max_size=12))
def test_walled_energy_nonnegative_and_zero_iff_no_contact(xs):
    p = SoftDisks([0.1] * 6, [1.0, 1.0], boundary="walls")
    x = np.array(xs)
    e = p.energy(x)
    assert e >= 0.0
    touching = p.contact_pairs(x).shape[0] + p.wall_contacts(x).shape[0]
    assert (e > 0.0) == (touching > 0)


def test_numba_kernel_callable_from_nopython_code():
    import numba

    @numba.njit
    def call(fn, X, args):
        E = np.empty(X.shape[0])
        G = np.empty_like(X)
        fn(X, E, G, args)
        return E, G

    for neighbor in ("all_pairs", "cells"):
        system = get_system("disks", n=120, phi=0.8, seed=1)
        p = SoftDisks(system.potential.radii, system.potential.box, neighbor=neighbor)
        X = np.stack([system.start, system.start + 0.01])
        fn, args = p.numba_kernel()
        E, G = call(fn, X, args)
        E2, G2 = p.energy_gradient_batch(X)
        np.testing.assert_array_equal(E, E2)
        np.testing.assert_array_equal(G, G2)
        assert E[0] > 0


def test_periodic_box_too_small_for_the_minimum_image_is_refused():
    # Two disks of radius 0.3 in a unit box: sigma = 0.6 > L/2, so a disk overlaps two images of the other
    # and the minimum-image energy would be wrong. The error names the box and the bound.
    with pytest.raises(HydraInputError, match="periodic box sides must be at least twice"):
        SoftDisks([0.3, 0.3], [1.0, 1.0])
    # The same disks between walls are a valid system.
    SoftDisks([0.3, 0.3], [1.0, 1.0], boundary="walls")

"""Neighbour searches of the soft-disk kernel: the cell list and the Verlet lists against the all-pairs loop.

The Verlet lists visit the contacts in the all-pairs order, so they must agree with it bit for bit, whatever the
history of the lists; the cell list sums in cell order and agrees to rounding (1e-12 relative).
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from hydra_db.potentials import kernels
from hydra_db.potentials.softdisks import VERLET_SLOTS, SoftDisks
from hydra_db.systems import get_system


def _with(p, neighbor):
    return SoftDisks(p.radii, p.box, boundary=p.boundary, alpha=p.alpha, epsilon=p.epsilon, pinned=list(p.pinned),
                     neighbor=neighbor)


def _verlet_counters(p):
    # kernels.verlet_state: [lists built, rows evaluated, rows that overflowed to the cell path]
    return p.numba_kernel()[1][-1][6].copy()


def _assert_close_to(reference, p, X):
    E0, G0 = reference.energy_gradient_batch(X)
    E, G = p.energy_gradient_batch(X)
    assert np.all(E0 > 0)  # overlapping packings: the comparison is not vacuous
    np.testing.assert_allclose(E, E0, rtol=1e-12)
    np.testing.assert_allclose(G, G0, rtol=0, atol=1e-12 * np.abs(G0).max())


def _edge_string(system, m, rng):
    """m images of the packing, a few particles put exactly on cell edges, on 0 and on the box side (periodic
    coordinates equal to 0 and L are the same point), and for periodic boxes rows shifted by whole boxes."""
    p = system.potential
    X = system.start + 0.01 * p.radii.min() * rng.standard_normal((m, p.ndof))
    pts = X.reshape(m, p.n_particles, p.dim)
    cell = p.box / p._n_cells
    pts[:, 1, 0] = cell[0]  # on the first cell edge
    pts[:, 2, 1] = 2 * cell[1]
    if p.periodic:
        pts[:, 3, 0] = 0.0
        pts[:, 4, 0] = p.box[0]
        X[1] += np.tile(p.box, p.n_particles)  # a whole string shifted by one box: the same energies
        X[2, : p.dim] -= 3 * p.box  # one particle three boxes away
    else:
        pts[:, 3, 0] = 0.0  # on the walls
        pts[:, 4, 1] = p.box[1]
    return X


CASES = [
    dict(dim=2, n=24, boundary="periodic"),
    dict(dim=2, n=300, boundary="periodic"),
    dict(dim=2, n=300, boundary="walls"),
    dict(dim=3, n=200, boundary="periodic"),
    dict(dim=3, n=200, boundary="walls"),
]


@pytest.mark.parametrize("case", CASES, ids=lambda c: f"{c['dim']}d-{c['n']}-{c['boundary']}")
def test_cells_and_verlet_agree_with_all_pairs_on_edges_and_shifted_images(case):
    system = get_system("disks", n=case["n"], phi=1.0 if case["dim"] == 2 else 0.75, boundary=case["boundary"],
                        dim=case["dim"], seed=4)
    reference = _with(system.potential, "all_pairs")
    X = _edge_string(system, 6, np.random.default_rng(0))
    cells, verlet = _with(system.potential, "cells"), _with(system.potential, "verlet_lists")
    assert verlet.method == "verlet_lists"
    _assert_close_to(reference, cells, X)
    E0, G0 = reference.energy_gradient_batch(X)
    E, G = verlet.energy_gradient_batch(X)
    np.testing.assert_array_equal(E, E0)
    np.testing.assert_array_equal(G, G0)


@pytest.mark.parametrize("boundary", ["periodic", "walls"])
@pytest.mark.parametrize("dim", [2, 3])
def test_verlet_lists_reused_and_rebuilt_stay_equal_to_all_pairs(boundary, dim):
    # a string drifting by small random steps: most calls reuse the lists, some rows move past skin/2 and rebuild;
    # every call must equal all pairs exactly
    system = get_system("disks", n=400 if dim == 2 else 300, phi=0.95 if dim == 2 else 0.7, boundary=boundary,
                        dim=dim, seed=2)
    reference = _with(system.potential, "all_pairs")
    verlet = _with(system.potential, "verlet_lists")
    rng = np.random.default_rng(1)
    X = system.start + np.zeros((5, system.potential.ndof))
    step = 0.05 * verlet._skin
    for _ in range(40):
        X += step * rng.standard_normal(X.shape)
        E0, G0 = reference.energy_gradient_batch(X)
        E, G = verlet.energy_gradient_batch(X)
        np.testing.assert_array_equal(E, E0)
        np.testing.assert_array_equal(G, G0)
    built, rows, overflowed = _verlet_counters(verlet)
    assert rows == 40 * 5
    assert 5 < built < rows  # both paths were exercised
    assert overflowed == 0


def test_periodic_string_crossing_the_box_edge_is_continuous():
    # images of a string that carries a particle across x = L (unwrapped coordinates): the energy along it
    # equals all pairs at every image, through list reuse across the crossing
    system = get_system("disks", n=256, phi=0.9, seed=0)
    p = system.potential
    verlet, reference = _with(p, "verlet_lists"), _with(p, "all_pairs")
    x = system.start.copy()
    x[2] = p.box[0] - 0.1 * verlet._skin  # particle 1 just inside the right edge
    X = np.repeat(x[None], 8, axis=0)
    X[:, 2] += np.linspace(0.0, 0.2 * verlet._skin, 8)  # ... and out past it
    for shift in (0.0, 0.05 * verlet._skin):
        Y = X + shift
        np.testing.assert_array_equal(verlet.energy_gradient_batch(Y)[0], reference.energy_gradient_batch(Y)[0])
    assert np.any(X[:, 2] > p.box[0]) and np.any(X[:, 2] < p.box[0])


def test_more_rows_than_slots_share_lists_with_the_same_result():
    system = get_system("disks", n=200, phi=0.9, seed=3)
    verlet = _with(system.potential, "verlet_lists")
    m = VERLET_SLOTS + 5
    X = system.start + 0.01 * system.potential.radii.min() * np.random.default_rng(2).standard_normal((m, 400))
    E, G = verlet.energy_gradient_batch(X)
    for k in (0, VERLET_SLOTS, m - 1):  # rows sharing a slot, evaluated one at a time
        e, g = verlet.energy_gradient(X[k])
        assert e == E[k]
        np.testing.assert_array_equal(g, G[k])


def test_a_configuration_too_dense_for_the_lists_falls_back_to_the_cell_path():
    # every particle squeezed into one corner of the box: far more pairs within reach than a list holds
    system = get_system("disks", n=300, phi=0.9, seed=5)
    p = system.potential
    verlet, reference = _with(p, "verlet_lists"), _with(p, "all_pairs")
    x = (system.start.reshape(300, 2) * 0.25).ravel()
    _assert_close_to(reference, verlet, x[None])
    assert _verlet_counters(verlet)[2] == 1


def test_large_packing_agrees_with_all_pairs():
    system = get_system("disks", n=4096, phi=0.9, seed=0)
    reference = _with(system.potential, "all_pairs")
    X = system.start + 0.05 * system.potential.radii.min() * np.random.default_rng(3).standard_normal((2, 8192))
    E0, G0 = reference.energy_gradient_batch(X)
    assert system.potential.method == "verlet_lists"  # the auto choice at this size
    E, G = system.potential.energy_gradient_batch(X)
    np.testing.assert_array_equal(E, E0)
    np.testing.assert_array_equal(G, G0)
    _assert_close_to(reference, _with(system.potential, "cells"), X)


@pytest.mark.parametrize("periodic", [True, False])
@pytest.mark.parametrize("n_cells", [(3, 4), (5, 3), (3, 3, 4)])
def test_neighbour_cell_table_lists_each_adjacent_pair_of_cells_once(n_cells, periodic):
    n_cells = np.array(n_cells)
    table = kernels.neighbour_cell_table(n_cells, periodic)
    coords = list(itertools.product(*[range(c) for c in n_cells]))  # row-major order, as the flat index
    expected = set()
    for a, b in itertools.combinations(range(len(coords)), 2):
        diff = np.array(coords[a]) - np.array(coords[b])
        if periodic:
            diff = (diff + 1) % n_cells - 1  # at least 3 cells per side: each offset in {-1, 0, 1} is unique
        if np.all(np.abs(diff) <= 1):
            expected.add((a, b))
    listed = [(min(c, o), max(c, o)) for c in range(table.shape[0]) for o in table[c] if o >= 0]
    assert len(listed) == len(set(listed))  # no pair of cells twice
    assert set(listed) == expected
    assert periodic == bool(np.all(table >= 0))


def test_neighbour_methods_are_named_in_the_error():
    with pytest.raises(Exception, match="verlet_lists"):
        SoftDisks([0.1] * 4, [1.0, 1.0], neighbor="kd_tree")


def test_contact_pairs_come_in_lexicographic_order_from_any_search_order():
    """kernels._sorted_pairs replaced np.lexsort in contact_pairs (the Hessian sums its triplets in this order):
    a shuffled list comes back in np.lexsort's order, and a sorted one is returned as it is."""
    system = get_system("disks", n=64, phi=0.9, seed=0)
    pairs = system.potential.contact_pairs(system.start)
    assert pairs.shape[0] > 50
    shuffled = pairs[np.random.default_rng(0).permutation(pairs.shape[0])]
    expected = shuffled[np.lexsort((shuffled[:, 1], shuffled[:, 0]))]
    np.testing.assert_array_equal(kernels._sorted_pairs(shuffled, 64), expected)
    np.testing.assert_array_equal(pairs, expected)
    assert np.shares_memory(kernels._sorted_pairs(pairs, 64), pairs)  # no copy, no sort

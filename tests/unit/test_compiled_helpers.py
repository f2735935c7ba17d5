"""The compiled helpers that replace chains of small numpy calls on the engine's hot paths give the numpy
chains' results bit for bit (the reference implementations below are those chains)."""

from __future__ import annotations

import numpy as np
import pytest

from hydra_db.engine import climbing, descend, refine
from hydra_db.engine.linalg import eigh, stiffness
from hydra_db.engine.verification import compiled_zero_threshold, zero_threshold
from hydra_db.errors import HydraInputError
from hydra_db.params import HSMParams
from hydra_db.potentials import kernels
from hydra_db.potentials.softdisks import SoftDisks, check_positions
from hydra_db.systems import get_system


@pytest.fixture(scope="module")
def paper24_minimum():
    system = get_system("paper24")
    start = descend(system.potential, system.start, HSMParams())
    assert start.status == "converged"
    return system.potential, start.x


def _prfo_coefficients_numpy(lam, F, k):
    """The P-RFO step coefficients as _PRFOStep._step computed them in numpy (eighth session)."""
    zero = np.abs(lam) <= zero_threshold(lam)
    others = np.ones(lam.size, dtype=bool)
    others[k] = False
    active = others & ~zero
    lam_p = 0.5 * lam[k] + 0.5 * np.sqrt(lam[k] ** 2 + 4.0 * F[k] ** 2)
    coef = np.zeros(lam.size)
    denom_k = lam[k] - lam_p
    coef[k] = -F[k] / denom_k if denom_k != 0.0 else 0.0
    if active.any():
        lam_n = refine._lowest_rfo_shift(np.ascontiguousarray(lam[active]), np.ascontiguousarray(F[active]))
        coef[active] = -F[active] / (lam[active] - lam_n)
    return coef


@pytest.mark.parametrize("seed", range(6))
def test_prfo_coefficients_equal_the_numpy_chain_bit_for_bit(seed):
    rng = np.random.default_rng(seed)
    n = 12 + 7 * seed
    lam = np.sort(rng.normal(size=n) * 10.0 ** rng.uniform(-3, 3, n))
    lam[rng.choice(n, 2, replace=False)] = rng.normal(size=2) * 1e-13 * np.abs(lam).max()  # two zero modes
    F = rng.normal(size=n)
    for k in (0, 1, n - 1):
        np.testing.assert_array_equal(refine._prfo_coefficients(lam, F, k), _prfo_coefficients_numpy(lam, F, k))
    assert refine._count_negative(lam) == int(np.count_nonzero(lam < -zero_threshold(lam)))
    assert compiled_zero_threshold(lam) == zero_threshold(lam)


def test_a_prfo_step_at_paper24s_hand_off_point_equals_the_numpy_chain(paper24_minimum):
    pot, x = paper24_minimum
    x = x + np.random.default_rng(4).normal(0, 2e-3, x.size)
    lam, V = eigh(pot.hessian(x))
    gf = pot.gradient(x)[pot.free_index]
    follow = V[:, 3] + 0.1 * V[:, 5]
    step, followed = refine._PRFOStep(pot)._step(lam, V, gf, follow)
    k = int(np.argmax(np.abs(V.T @ follow)))
    assert k == 3
    np.testing.assert_array_equal(step, V @ _prfo_coefficients_numpy(lam, V.T @ gf, k))
    np.testing.assert_array_equal(followed, V[:, 3])


def _systems():
    yield get_system("paper24").potential, get_system("paper24").start
    for boundary, dim, n, phi in (("walls", 2, 19, 0.86), ("periodic", 3, 64, 0.68), ("periodic", 2, 300, 0.9)):
        system = get_system("disks", n=n, phi=phi, boundary=boundary, dim=dim, seed=1)
        yield system.potential, system.start


@pytest.mark.parametrize("case", range(4))
def test_dense_hessian_and_rattlers_in_one_call_equal_the_chain_of_calls(case):
    pot, x = list(_systems())[case]
    rng = np.random.default_rng(case)
    for trial in range(3):
        y = x + rng.normal(0, 0.02 * pot.length_scale, x.size)
        if not pot.periodic:
            y = np.clip(y, 1e-3, pot.box[0] - 1e-3)
        np.testing.assert_array_equal(pot.hessian(y), kernels._dense_from_coo(*pot._hessian_triplets(y), pot.nfree))
        walls = pot.wall_contacts(y)[:, 0].copy()
        np.testing.assert_array_equal(pot.rattler_mask(y),
                                      kernels._rattlers(pot.n_particles, pot.dim, pot._pairs(y), walls))
    assert case != 3 or pot.uses_cells  # the cell search is among the cases


def test_the_compiled_coincidence_check_finds_a_pair_through_the_boundary_and_names_it():
    p = SoftDisks([0.1, 0.1, 0.1], [1.0, 1.0])
    x = np.array([0.0, 0.5, 0.3, 0.3, 1.0, 0.5])  # particles 0 and 2 coincide through the boundary
    assert kernels._first_coincident(x, p._pairs(x), p.radii, p.box, p.periodic, 1e-12) >= 0
    with pytest.raises(HydraInputError, match="particles 0 and 2 coincide"):
        check_positions(p, x)
    x[4] = 1.0 - 1e-9 * 0.2  # 1e-9 sigma apart: close, not coincident
    assert kernels._first_coincident(x, p._pairs(x), p.radii, p.box, p.periodic, 1e-12) == -1
    check_positions(p, x)


def test_the_minimums_stiffness_is_remembered_per_potential_and_minimum(paper24_minimum, monkeypatch):
    pot, x = paper24_minimum
    calls = []
    monkeypatch.setattr(climbing, "stiffness", lambda p, y: calls.append(p) or stiffness(p, y))
    monkeypatch.setattr(climbing, "_last_minimum_stiffness", (None, b"", 0.0))
    assert climbing._stiffness_at_minimum(pot, x) == stiffness(pot, x)
    assert climbing._stiffness_at_minimum(pot, x.copy()) == stiffness(pot, x)
    assert len(calls) == 1  # the same minimum again: remembered
    y = x + np.random.default_rng(0).normal(0, 1e-3, x.size)  # not a translation: another stiffness
    assert climbing._stiffness_at_minimum(pot, y) == stiffness(pot, y) != stiffness(pot, x)
    twin = get_system("paper24").potential  # an equal potential, another object: computed afresh
    assert climbing._stiffness_at_minimum(twin, y) == stiffness(twin, y)
    assert calls == [pot, pot, twin]


@pytest.mark.parametrize("boundary", ["periodic", "walls"])
def test_a_one_cell_contact_search_finds_every_contact_in_lexicographic_order(boundary):
    system = get_system("disks", n=20, phi=0.9, boundary=boundary, seed=3)
    pot, x = system.potential, system.start
    assert not pot.uses_cells and pot._cell_table.shape[0] == 1  # the one-cell path
    P = x.reshape(-1, 2)
    d = P[:, None, :] - P[None, :, :]
    if pot.periodic:
        d -= pot.box * np.round(d / pot.box)
    r = np.linalg.norm(d, axis=2)
    i, j = np.nonzero(np.triu(r < pot.radii[:, None] + pot.radii[None, :], k=1))  # row-major: lexicographic
    pairs = pot._pairs(x)
    assert pairs.shape[0] > 20  # a jammed packing: the comparison is not vacuous
    np.testing.assert_array_equal(pairs, np.stack([i, j], axis=1))


def test_a_step_move_is_the_minimum_image_move_bit_for_bit():
    from hydra_db.engine.strings import max_move, max_step_move

    rng = np.random.default_rng(7)
    period = np.array([1.0, 1.0, 0.0, 2.0] * 6)
    X0 = rng.uniform(-1.0, 3.0, (5, period.size))
    for scale in (1e-6, 0.1, 0.3, 0.6):  # below and beyond a quarter period, and through the wrap
        X = X0 + rng.normal(0, scale, X0.shape)
        assert max_step_move(X, X0, period) == max_move(X, X0, period, np.empty(period.size))


def test_the_displacement_of_two_configurations_equals_the_stacked_numpy_path_bit_for_bit():
    pot = get_system("paper24").potential
    rng = np.random.default_rng(11)
    a, b = rng.uniform(-2.0, 3.0, (2, pot.ndof))
    one = pot.displacement(a, b)  # the compiled path
    stacked = pot.displacement(np.stack([a, a]), b)  # the numpy path
    np.testing.assert_array_equal(one, stacked[0])
    assert np.all(np.abs(one) <= 0.5 * np.tile(pot.box, pot.n_particles))


@pytest.mark.parametrize("case", range(4))
def test_the_refinement_state_in_one_call_equals_the_protocol_methods(case):
    from hydra_db.potentials.base import Potential

    pot, x = list(_systems())[case]
    y = x + np.random.default_rng(case).normal(0, 0.01 * pot.length_scale, x.size)
    if not pot.periodic:
        y = np.clip(y, 1e-3, pot.box[0] - 1e-3)
    energy, gf, gmax, rattlers = pot.free_state(y)
    e_ref, gf_ref, gmax_ref, rattlers_ref = Potential.free_state(pot, y)  # the base class's composition
    assert energy == e_ref and gmax == gmax_ref
    np.testing.assert_array_equal(gf, gf_ref)
    np.testing.assert_array_equal(rattlers, rattlers_ref)
    assert gf.size == pot.nfree


def test_a_non_finite_coordinate_gives_the_same_refinement_state_both_ways():
    from hydra_db.potentials.base import Potential

    pot = get_system("paper24").potential
    x = get_system("paper24").start.copy()
    x[5] = np.nan  # refused by check_positions at the door; inside the engine both paths must agree
    with pytest.raises(HydraInputError):
        check_positions(pot, x)
    one, ref = pot.free_state(x), Potential.free_state(pot, x)
    assert (one[0] == ref[0] or np.isnan(one[0]) and np.isnan(ref[0])) and one[2] == ref[2]
    np.testing.assert_array_equal(one[1], ref[1])

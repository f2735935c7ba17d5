"""The solves on networks whose answers are known in closed form, detailed balance on every explored network,
and KMC against the linear solve on paper24."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hydra_db.kinetics import MinimumData, SaddleData, build_network, compute_kinetics, run_kmc, solve

from .conftest import read


def chain(energies, saddle_energies, lnp=0.0):
    """Minima 1..n in a line, saddle k joining minima k and k+1; every state with the same ln_prod_eig."""
    minima = [MinimumData(i + 1, e, lnp, 0) for i, e in enumerate(energies)]
    saddles = [SaddleData(k + 1, e, lnp, -1.0, 0, (k + 1, k + 2)) for k, e in enumerate(saddle_energies)]
    return minima, saddles


def test_mfpt_of_a_three_state_chain_matches_the_closed_form():
    """1 <-> 2 <-> 3, target 3. With k_ij the rates, first-step analysis gives
    tau_2 = (1 + k_21 tau_1') ... solved by hand: tau_1 = 1/k_12 + tau_2, tau_2 = (1 + k_21/k_12) / k_23."""
    minima, saddles = chain([0.0, 0.3, -0.2], [1.0, 0.8])
    T = 0.25
    net = build_network(minima, saddles, T, [1], [3])
    k = {(i, j): math.exp(ln) for _, a, b, lab, lba in net.crossings for (i, j, ln) in ((a, b, lab), (b, a, lba))}
    k12, k21, k23 = k[(0, 1)], k[(1, 0)], k[(1, 2)]
    tau2 = (1 + k21 / k12) / k23
    sol = solve(net)
    assert sol.mfpt == pytest.approx(1 / k12 + tau2, rel=1e-12)
    # committor of the middle state: the chance to hop to 3 before 1
    assert sol.committor.tolist() == pytest.approx([0.0, k23 / (k21 + k23), 1.0], rel=1e-12)
    assert sol.path_minima == [1, 2, 3] and sol.path_saddles == [1, 2]


def test_population_weighted_start_and_parallel_saddles():
    minima = [MinimumData(1, 0.0, 1.0, 0), MinimumData(2, 0.1, 2.0, 0), MinimumData(3, 0.05, 1.5, 0)]
    saddles = [SaddleData(10, 1.0, 0.5, -2.0, 0, (1, 3)), SaddleData(11, 0.9, 0.7, -3.0, 0, (2, 3)),
               SaddleData(12, 1.2, 0.2, -1.0, 0, (1, 3)), SaddleData(13, 0.5, 0.2, -1.0, 0, (1, 2))]
    T = 0.2
    net = build_network(minima, saddles, T, [1, 2], [3], "overdamped")
    sol = solve(net)
    p = np.exp(net.ln_pop[net.source])
    assert sol.mfpt == pytest.approx(float(np.sum(p * sol.tau[net.source]) / p.sum()), rel=1e-12)
    # the two saddles joining 1 and 3 add their rates
    k13 = sum(math.exp(lab) for sid, a, b, lab, _ in net.crossings if sid in (10, 12))
    assert net.rate[0, 2] * math.exp(net.ln_rate_scale) == pytest.approx(k13, rel=1e-12)
    # of the two parallel saddles the dominant path takes the one with more flux (the lower one, 10)
    assert sol.path_saddles[-1] in (10, 11) and 12 not in sol.path_saddles


def test_dominant_path_takes_the_route_of_largest_bottleneck_flux():
    """Two routes from 1 to 4: over 2 (saddles 0.9, 0.9) and over 3 (saddles 0.7, 1.1): the second has the
    lower first saddle but the higher highest one, so the flux goes over 2."""
    minima = [MinimumData(i, 0.0, 0.0, 0) for i in (1, 2, 3, 4)]
    saddles = [SaddleData(1, 0.9, 0.0, -1.0, 0, (1, 2)), SaddleData(2, 0.9, 0.0, -1.0, 0, (2, 4)),
               SaddleData(3, 0.7, 0.0, -1.0, 0, (1, 3)), SaddleData(4, 1.1, 0.0, -1.0, 0, (3, 4))]
    sol = solve(build_network(minima, saddles, 0.1, [1], [4]))
    assert sol.path_minima == [1, 2, 4] and sol.path_saddles == [1, 2]
    flux = {sid: math.exp(f) for sid, f in sol.saddle_flux.items()}
    # flux is conserved at the intermediate minima and adds up to the total out of A
    assert flux[1] == pytest.approx(flux[2], rel=1e-9) and flux[3] == pytest.approx(flux[4], rel=1e-9)
    assert flux[1] + flux[3] == pytest.approx(math.exp(sol.ln_total_flux), rel=1e-9)


def _detailed_balance(net) -> float:
    """max over saddles of |p_i k_ij - p_j k_ji| / (p_i k_ij), from the matrix itself."""
    K = net.rate.toarray() * math.exp(net.ln_rate_scale)
    p = np.exp(net.ln_pop)
    flux = p[:, None] * K
    mask = K > 0
    return float(np.max(np.abs(flux - flux.T)[mask] / flux[mask]))


@pytest.mark.parametrize("model", ["htst", "overdamped"])
def test_detailed_balance_on_every_explored_network(mb_db, p24_db, model):
    for url, temperatures in ((mb_db, (5.0, 20.0)), (p24_db, (0.005, 0.02))):
        _, minima, saddles = read(url)
        order = sorted(minima, key=lambda m: m.energy)
        for T in temperatures:
            net = build_network(minima, saddles, T, [order[0].id], [order[-1].id], model)
            assert net.n == len(minima)  # every stored minimum is joined to the rest
            assert _detailed_balance(net) < 1e-12


def test_kmc_agrees_with_the_linear_solve_on_paper24(p24_db):
    run_id, minima, saddles = read(p24_db)
    assert len(minima) >= 20
    order = sorted(minima, key=lambda m: m.energy)
    checks = [([order[0].id], [order[-1].id], "htst", 0.01),
              ([order[0].id, order[1].id], [order[-1].id, order[-2].id], "overdamped", 0.02)]
    for source, sink, model, T in checks:
        out = compute_kinetics(minima, saddles, temperature=T, source=source, sink=sink, model=model, kmc=2000,
                               seed=7, run_id=run_id)
        k = out["kmc"]
        assert k["completed"] == 2000 and k["mean_hops"] > 10  # a real walk through the network, not one hop
        assert abs(k["mfpt"] - out["mfpt"]) < 3 * k["stderr"], (out["mfpt"], k)
        assert out["residual"] < 1e-10


def test_kmc_is_seeded_and_bounded():
    minima, saddles = chain([0.0, 0.1, 0.0], [0.5, 0.5])
    net = build_network(minima, saddles, 0.2, [1], [3])
    first, again = run_kmc(net, 50, seed=3), run_kmc(net, 50, seed=3)
    assert first == again and run_kmc(net, 50, seed=4).mfpt != first.mfpt
    short = run_kmc(net, 50, seed=3, max_hops=20)  # the budget runs out: reported, not hidden
    assert short.completed < 50


def test_a_saddle_with_other_zero_modes_than_its_minimum_is_flagged():
    """A rattler caged in the saddle but not in a minimum: the rate mixes dimensions and says so."""
    minima = [MinimumData(1, 0.0, 1.0, 2), MinimumData(2, 0.1, 1.0, 2), MinimumData(3, 0.2, 1.0, 2)]
    saddles = [SaddleData(7, 0.5, 0.5, -1.0, 4, (1, 2)), SaddleData(8, 0.6, 0.5, -1.0, 2, (2, 3))]
    out = compute_kinetics(minima, saddles, temperature=0.1, source=[1], sink=[3])
    assert out["dimension_mismatch"] == [7]

"""Pure analysis functions on synthetic data whose answer is known by construction."""

from __future__ import annotations

import math

import networkx as nx
import numpy as np
import pytest

from hydra_db.analysis.basin import analyze_basin_curves
from hydra_db.analysis.disconnectivity import disconnectivity_tree, merge_energies
from hydra_db.analysis.distances import find_gap, log_histogram, pairwise_distances, suggest_tol
from hydra_db.analysis.knee import find_knee
from hydra_db.analysis.saddle_counts import (MinimumAttempts, analyze_saddle_counts, barrier_curve,
                                             expected_unique_counts, plateau_strings, suggest_n_strings,
                                             unique_counts)
from hydra_db.errors import HydraInputError


# ---------------------------------------------------------------- pairwise distances and tol
def two_populations(rng, lo=(-9.5, -8.5), hi=(-1.5, 0.0), n_lo=40, n_hi=400):
    return np.concatenate([10 ** rng.uniform(*lo, n_lo), 10 ** rng.uniform(*hi, n_hi)])


def test_gap_between_two_populations_is_found_and_tol_is_inside():
    rng = np.random.default_rng(1)
    d = two_populations(rng)
    gap = find_gap(d)
    log_d = np.log10(d)
    assert gap.lower == pytest.approx(log_d[log_d < -5].max())
    assert gap.upper == pytest.approx(log_d[log_d > -5].min())
    assert gap.n_below == 40 and gap.n_above == 400
    s = suggest_tol(d)
    assert gap.lower < math.log10(s.tol) < gap.upper
    # half a decade below the closest distinct pair (the gap is wider than one decade)
    assert math.log10(s.tol) == pytest.approx(gap.upper - 0.5)


def test_paper_gap_gives_the_paper_tol():
    # The paper's Fig. 4: degenerate saddles up to 10^-2.5, distinct from 10^-1.5; it chose tol = 1e-2.
    rng = np.random.default_rng(2)
    d = np.concatenate([[10**-2.5, 10**-1.5], two_populations(rng, lo=(-8, -2.5), hi=(-1.5, 0))])
    assert suggest_tol(d).tol == pytest.approx(1e-2)


def test_narrow_gap_suggests_its_geometric_middle():
    d = np.concatenate([np.full(10, 1e-3), np.full(50, 10**-2.4)])
    s = suggest_tol(d)
    assert s.tol == pytest.approx(10**-2.7)


def test_a_few_stray_pairs_inside_the_gap_do_not_hide_it():
    rng = np.random.default_rng(3)
    d = np.concatenate([two_populations(rng, n_lo=200, n_hi=3000), [1e-5]])  # one stray pair at 1e-5
    plain = find_gap(d, noise_fraction=0)  # without a noise allowance the stray pair splits the gap
    assert -5.0 in (plain.lower, plain.upper)
    gap = find_gap(d, noise_fraction=1e-3)
    assert gap.n_inside >= 1 and gap.lower < -8.4 and gap.upper >= -1.5


def test_single_population_has_no_gap_and_tol_is_below_closest_pair():
    rng = np.random.default_rng(4)
    d = 10 ** rng.uniform(-1.5, 0.0, 500)
    s = suggest_tol(d)
    assert s.gap is None
    assert s.tol < d.min()


def test_zero_distances_are_degenerate_copies():
    d = np.concatenate([np.zeros(5), np.full(20, 0.1)])
    s = suggest_tol(d)
    assert s.gap is not None and 0 < s.tol < 0.1


def test_pairwise_distances_condensed_order():
    pts = np.array([[0.0, 0.0], [3.0, 4.0], [6.0, 8.0]])
    d = pairwise_distances(pts, lambda a, b: float(np.linalg.norm(a - b)))
    assert d.tolist() == [5.0, 10.0, 5.0]


def test_log_histogram_counts_everything():
    d = 10.0 ** np.array([-3.05, -3.01, -1.0, 0.2])
    edges, counts = log_histogram(d, 0.1)
    assert counts.sum() == 4 and edges[0] <= -3.05 and edges[-1] > 0.2


# ---------------------------------------------------------------- knee / basin radius
def test_knee_of_a_step_like_curve_is_at_the_step():
    deltas = np.linspace(0.02, 0.4, 20)
    true_radius = deltas[7]
    frac = np.where(deltas <= true_radius, 1.0, np.exp(-(deltas - true_radius) / 0.03))
    assert deltas[find_knee(deltas, frac)] == pytest.approx(true_radius)


def test_knee_of_a_logistic_curve_is_near_its_shoulder():
    deltas = np.linspace(0.01, 0.5, 50)
    frac = 1.0 / (1.0 + np.exp((deltas - 0.2) / 0.015))
    knee = deltas[find_knee(deltas, frac)]
    # the shoulder of the logistic lies before its midpoint (0.2) and after the fall has started
    assert 0.14 < knee < 0.2


def test_flat_curve_has_no_knee():
    assert find_knee([0.1, 0.2, 0.3], [1.0, 1.0, 1.0]) is None


def test_basin_curves_mean_and_suggestion():
    deltas = np.linspace(0.02, 0.4, 20)
    rows = [np.where(deltas <= r, 1.0, 0.1) for r in (deltas[5], deltas[7], deltas[9])]
    a = analyze_basin_curves(deltas, rows)
    assert a.mean.tolist() == pytest.approx(np.mean(rows, axis=0).tolist())
    assert a.knees == pytest.approx([deltas[5], deltas[7], deltas[9]])
    assert deltas[5] - 1e-12 <= a.dist_ext <= deltas[9] + 1e-12
    assert a.to_dict()["suggested"] == {"dist_ext": a.dist_ext}


@pytest.mark.parametrize("grid", [[], [0.1], [0.2, 0.1, 0.3], [0.1, 0.1, 0.2], [-0.1, 0.1, 0.2]])
def test_bad_delta_grid_is_refused(grid):
    with pytest.raises(HydraInputError, match="grid"):
        analyze_basin_curves(grid, np.ones((1, len(grid))))


# ---------------------------------------------------------------- saddle counts
def test_unique_and_expected_counts_on_a_known_attempt_list():
    keys = ["A", "A", "B", None, "C"]
    assert unique_counts(keys).tolist() == [1, 1, 2, 2, 3]
    exp = expected_unique_counts(keys)
    # K=1: P(string is not the failure) = 4/5; K=5: all three saddles; K=2 by enumeration of the 10 pairs:
    # pairs with A: 1 + 2*3 ... counted directly below
    import itertools

    pairs = list(itertools.combinations(range(5), 2))
    k2 = np.mean([len({keys[i] for i in p} - {None}) for p in pairs])
    assert exp[0] == pytest.approx(4 / 5)
    assert exp[1] == pytest.approx(k2)
    assert exp[4] == pytest.approx(3.0)


def test_barrier_curve_averages_distinct_saddles_only():
    a = MinimumAttempts("m", 1.0, [None, "A", "A", "B"], {"A": 3.0, "B": 5.0})
    curve = barrier_curve(a)
    assert np.isnan(curve[0])
    assert curve[1:].tolist() == [2.0, 2.0, 3.0]


def test_efficiency_and_half_maximum_on_known_lists():
    # minimum 1 finds a new saddle with each of its first 4 strings, then only repeats;
    # minimum 2 likewise with its first 2 strings.
    m1 = MinimumAttempts(1, 0.0, list("abcd") + ["a"] * 6, dict(zip("abcd", [1.0, 2.0, 3.0, 4.0])))
    m2 = MinimumAttempts(2, 0.0, list("xy") + ["x"] * 8, {"x": 1.0, "y": 3.0})
    a = analyze_saddle_counts([m1, m2], grid=[2, 4, 6, 8, 10])
    K = np.arange(1, 11)
    expected = (np.minimum(K, 4) / K + np.minimum(K, 2) / K) / 2
    assert a.efficiency == pytest.approx(expected)
    assert a.n_unique.tolist() == [[2, 4, 4, 4, 4], [2, 2, 2, 2, 2]]
    # sequential: max efficiency 1 at K<=2; 0.5 is crossed between K=4 (0.75) and K=6 (0.5 exactly at K=6)
    assert a.sequential_n_strings == pytest.approx(6.0)
    # expectation over orderings, by hand: m1 (a x7, b, c, d): E[n] = 1 - C(3,K)/C(10,K) + 3K/10;
    # m2 (x x9, y): E[n] = 1 - C(1,K)/C(10,K) + K/10. Mean efficiency: K=1: 1; K=3: (1.891667/3 + 1.3/3)/2
    # = 0.531944; K=4: (2.2/4 + 1.4/4)/2 = 0.45; half max 0.5 crossed at K = 3 + 0.031944/0.081944.
    assert a.efficiency_expected[0] == pytest.approx(1.0)
    assert a.efficiency_expected[2] == pytest.approx((1 - 1 / 120 + 0.9 + 1.3) / 6)
    assert a.suggested_n_strings == pytest.approx(3 + (0.531944444 - 0.5) / (0.531944444 - 0.45), rel=1e-6)
    assert a.suggested() == {"n_strings": 4}
    assert a.mean_barrier[-1] == pytest.approx((2.5 + 2.0) / 2)
    assert a.success_fraction == 1.0


def test_half_maximum_interpolates_between_grid_points():
    k, msg = suggest_n_strings([1, 2, 3], [1.0, 0.6, 0.4])
    assert k == pytest.approx(2.5)


def test_fifty_percent_is_half_the_ideal_maximum_not_the_observed_one():
    # 20% of strings fail, so the observed maximum is 0.8: the paper's 50% is crossed at K=2.5, half the
    # observed maximum (0.4) only at K=3.
    K, eff = [1, 2, 3, 4], [0.8, 0.6, 0.4, 0.3]
    assert suggest_n_strings(K, eff)[0] == pytest.approx(2.5)
    assert suggest_n_strings(K, eff, level=None)[0] == pytest.approx(3.0)


def test_efficiency_that_never_halves_gives_no_suggestion():
    k, msg = suggest_n_strings([1, 2, 3], [1.0, 0.9, 0.8])
    assert k is None and "more strings" in msg


def test_plateau_of_a_levelling_curve():
    K = np.arange(1, 11)
    curve = np.array([1.0, 1.5, 1.8, 1.95, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0])
    assert plateau_strings(K, curve, rel_tol=0.05) == 4  # |1.95 - 2| <= 0.1, |1.8 - 2| > 0.1
    assert plateau_strings(K, curve) == 3  # default 10%: |1.8 - 2| <= 0.2, |1.5 - 2| > 0.2


def test_saddle_counts_need_enough_minima_with_enough_strings():
    m1 = MinimumAttempts(1, 0.0, ["a"] * 5, {"a": 1.0})
    with pytest.raises(HydraInputError, match="at least 2 minima with 10 string attempts"):
        analyze_saddle_counts([m1, m1], grid=[5, 10])
    with pytest.raises(HydraInputError, match="strictly increasing"):
        analyze_saddle_counts([m1, m1], grid=[5, 3])
    with pytest.raises(HydraInputError, match="at least 2"):
        analyze_saddle_counts([m1, m1], grid=[])


# ---------------------------------------------------------------- disconnectivity
def hand_graph():
    """Minima A(0), B(1), C(0.5), D(2); saddles A-C at 2, A-B at 3, C-D at 5; E isolated at 0.2."""
    g = nx.Graph()
    for m, e in dict(A=0.0, B=1.0, C=0.5, D=2.0, E=0.2).items():
        g.add_node(m, kind="minimum", energy=e)
    for s, e, ends in (("s1", 3.0, "AB"), ("s2", 2.0, "AC"), ("s3", 5.0, "CD"), ("s4", 6.0, "AA")):
        g.add_node(s, kind="saddle", energy=e)
        for m in ends:
            g.add_edge(s, m)
    return g


def test_merge_energies_are_minimax_saddles():
    m = merge_energies(hand_graph())
    assert m[frozenset("AC")] == 2.0
    assert m[frozenset("AB")] == 3.0 and m[frozenset("BC")] == 3.0  # B-C through A over s1
    assert m[frozenset("AD")] == 5.0 and m[frozenset("BD")] == 5.0
    assert frozenset("AE") not in m  # never connected


def test_disconnectivity_tree_superbasins_at_each_level():
    levels = [1.5, 2.5, 3.5, 4.5, 5.5]
    t = disconnectivity_tree(hand_graph(), levels)
    assert set(t.basins_at(0)) == {frozenset("A"), frozenset("B"), frozenset("C"), frozenset("E")}
    assert set(t.basins_at(1)) == {frozenset("AC"), frozenset("B"), frozenset("D"), frozenset("E")}
    assert set(t.basins_at(2)) == {frozenset("ABC"), frozenset("D"), frozenset("E")}
    assert set(t.basins_at(4)) == {frozenset("ABCD"), frozenset("E")}
    nodes = {n["id"]: n for n in t.nodes}
    leaf = {n["minima"][0]: n for n in t.nodes if n["leaf"]}
    # D (E=2.0) first appears at level 2.5; A hangs from level 1.5
    assert nodes[leaf["D"]["parent"]]["energy"] == 2.5
    assert nodes[leaf["A"]["parent"]]["energy"] == 1.5
    # a basin sits over the mean x of its leaves, and leaves take distinct x positions
    assert len({n["x"] for n in leaf.values()}) == 5
    top = next(n for n in t.nodes if n["level"] == 4 and len(n["minima"]) == 4)
    assert top["x"] == pytest.approx(np.mean([leaf[m]["x"] for m in "ABCD"]))
    assert t.to_dict()["n_minima"] == 5


def test_disconnectivity_default_levels_merge_everything_connected():
    t = disconnectivity_tree(hand_graph(), 10)
    top = len(t.levels) - 1
    assert set(t.basins_at(top)) == {frozenset("ABCD"), frozenset("E")}
    assert 5.0 < t.levels[-1] < 6.0  # above the highest saddle joining two minima (s4 joins A to itself)


def test_disconnectivity_bad_levels():
    with pytest.raises(HydraInputError, match="levels"):
        disconnectivity_tree(hand_graph(), [2.0, 1.0])
    with pytest.raises(HydraInputError, match="no minima"):
        disconnectivity_tree(nx.Graph(), 5)


# ---------------------------------------------------------------- vectorised identity distances
def test_vectorised_pairwise_distances_equal_the_identity_distance_with_rattlers():
    from hydra_db.analysis.distances import state_pairwise_distances
    from hydra_db.identity import identity_distance
    from hydra_db.systems import get_system

    # a loose periodic packing: some disks have too few contacts (rattlers), and disks cross the boundary
    system = get_system("disks", n=16, phi=0.55, seed=3)
    pot = system.potential
    rng = np.random.default_rng(0)
    pts = [pot.wrap(system.start + rng.normal(0, 0.02, pot.ndof) * pot.free_mask) for _ in range(6)]
    assert any(pot.rattler_mask(p).any() for p in pts)
    d = state_pairwise_distances(pot, pts)
    expected = pairwise_distances(pts, lambda a, b: identity_distance(pot, a, b))
    assert d == pytest.approx(expected, rel=1e-12, abs=1e-15)


@pytest.mark.parametrize("mode", ["random", "particle"])
def test_perturbations_are_unit_and_leave_pinned_particles_alone(mode):
    from hydra_db.analysis.basin import perturbation_directions
    from hydra_db.systems import get_system

    system = get_system("paper24")  # particle 0 pinned
    pot = system.potential
    u = perturbation_directions(pot, system.start, 200, np.random.default_rng(1), mode)
    assert np.allclose(np.linalg.norm(u, axis=1), 1.0)
    assert np.all(u[:, ~pot.free_mask] == 0.0)
    moved = (u.reshape(200, pot.n_particles, pot.dim) != 0).any(axis=2).sum(axis=1)
    if mode == "particle":
        assert np.all(moved == 1)  # one disk per perturbation, as the authors' string extension
        assert len(np.unique(np.flatnonzero(u)[::1] // pot.dim)) > 10  # and not always the same one
    else:
        assert np.all(moved == pot.n_particles - 1)

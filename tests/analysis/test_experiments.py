"""The experiments on the paper's Fig. 2 surface, checked against its analytic critical points.

E = x^2 + y^2 + sin(pi x) + cos(pi y) is separable, so its critical points are the products of the roots of
2x + pi cos(pi x) = 0 and 2y - pi sin(pi y) = 0, and the basin of a minimum (under the gradient flow) is the
rectangle between the neighbouring 1-D maxima. The largest disk inside that rectangle touches it at the
nearest saddle, so every perturbation shorter than the distance to the nearest saddle returns.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from hydra_db.analysis.basin import basin_radius_analysis
from hydra_db.analysis.experiments import pairwise_experiment
from hydra_db.analysis.sampling import climb_from_minima
from hydra_db.params import HSMParams
from hydra_db.systems import get_system

from .conftest import PAPER2D_PARAMS


def roots(f, lo=-3.0, hi=3.0, n=6000):
    xs = np.linspace(lo, hi, n + 1) + 1e-7  # offset so no root sits on a grid point (y = 0 is one)
    v = np.array([f(x) for x in xs])
    return [brentq(f, xs[i], xs[i + 1]) for i in range(n) if v[i] * v[i + 1] < 0]


X_ROOTS = roots(lambda x: 2 * x + math.pi * math.cos(math.pi * x))  # min, max, min
Y_ROOTS = roots(lambda y: 2 * y - math.pi * math.sin(math.pi * y))  # min, max (y=0), min


def is_min_x(x):
    return 2 - math.pi**2 * math.sin(math.pi * x) > 0


def is_min_y(y):
    return 2 - math.pi**2 * math.cos(math.pi * y) > 0


def basin_saddles(xm, ym):
    """Analytic index-1 saddles on the boundary of the basin of the minimum (xm, ym)."""
    out = []
    for xs in X_ROOTS:
        if not is_min_x(xs) and not any(not is_min_x(r) and min(xm, xs) < r < max(xm, xs) for r in X_ROOTS if r != xs):
            out.append(np.array([xs, ym]))
    for ys in Y_ROOTS:
        if not is_min_y(ys) and not any(not is_min_y(r) and min(ym, ys) < r < max(ym, ys) for r in Y_ROOTS if r != ys):
            out.append(np.array([xm, ys]))
    return out


@pytest.fixture(scope="module")
def system():
    return get_system("paper2d")


def test_analytic_roots_are_what_the_test_assumes():
    assert len(X_ROOTS) == 3 and len(Y_ROOTS) == 3
    assert Y_ROOTS[1] == pytest.approx(0.0, abs=1e-9)


@dataclass
class FlowResult:
    x: np.ndarray
    success: bool


def exact_flow_descent(potential, x0, params):
    """Reference steepest-descent flow dx/dt = -grad V (RK45, tight tolerances): the basin's definition."""
    sol = solve_ivp(lambda t, x: -potential.gradient(x), (0.0, 20.0), np.asarray(x0, dtype=float), rtol=1e-10,
                    atol=1e-12)
    return FlowResult(sol.y[:, -1], bool(sol.success))


def nearest_saddles(minima):
    return [min(np.linalg.norm(s - m) for s in basin_saddles(*m)) for m in minima]


def farthest_saddles(minima):
    return [max(np.linalg.norm(s - m) for s in basin_saddles(*m)) for m in minima]


BASIN_MINIMA = [np.array([X_ROOTS[0], Y_ROOTS[2]]), np.array([X_ROOTS[2], Y_ROOTS[2]])]
BASIN_DELTAS = np.linspace(0.05, 1.5, 24)


def test_basin_radius_of_the_exact_flow_is_the_nearest_saddle_distance(system):
    nearest = nearest_saddles(BASIN_MINIMA)
    # (-0.415, 0.824): nearest saddle (-0.415, 0) at 0.824; (1.218, 0.824): (0.632, 0.824) at 0.586
    assert nearest == pytest.approx([Y_ROOTS[2], X_ROOTS[2] - X_ROOTS[1]])
    deltas = BASIN_DELTAS
    h = deltas[1] - deltas[0]
    farthest = farthest_saddles(BASIN_MINIMA)
    a = basin_radius_analysis(system.potential, BASIN_MINIMA, deltas, 12, HSMParams(**PAPER2D_PARAMS), seed=3,
                              descend=exact_flow_descent)
    for row, r in zip(a.fraction, nearest):
        assert np.all(row[deltas < r] == 1.0)  # inside the inscribed disk everything returns
        assert row[deltas > r + 2 * h].max() < 1.0  # beyond it some directions leave the basin
    # The curve is flat at 1 up to the nearest saddle, so the knee cannot come earlier; it falls fast once
    # the ball reaches the basin's other saddle (a rectangle's second side), so the knee comes no later.
    for knee, r, r_far in zip(a.knees, nearest, farthest):
        assert r - h <= knee <= r_far + h
    assert min(nearest) - h <= a.dist_ext <= max(farthest) + h


def test_basin_radius_with_the_engine_descent_is_bounded_by_the_nearest_saddle(system):
    # The engine's fast descent must land where the flow does: everything inside the inscribed disk returns
    # (an early version took one large Euler step across the ridge from 0.7 out), and the knee is bounded by
    # the basin's saddles as for the exact flow.
    nearest = nearest_saddles(BASIN_MINIMA)
    deltas = BASIN_DELTAS
    h = deltas[1] - deltas[0]
    a = basin_radius_analysis(system.potential, BASIN_MINIMA, deltas, 24, HSMParams(**PAPER2D_PARAMS), seed=3,
                              processes=1)
    for row, r in zip(a.fraction, nearest):
        assert np.all(row[deltas < r] == 1.0)
    for knee, r, r_far in zip(a.knees, nearest, farthest_saddles(BASIN_MINIMA)):
        assert r - h <= knee <= r_far + h
    assert a.n_failed.sum() == 0


def test_basin_radius_is_independent_of_the_number_of_processes(system):
    minima = [np.array([X_ROOTS[0], Y_ROOTS[2]]), np.array([X_ROOTS[2], Y_ROOTS[0]])]
    deltas = np.linspace(0.1, 1.2, 6)
    p = HSMParams(**PAPER2D_PARAMS)
    serial = basin_radius_analysis(system.potential, minima, deltas, 6, p, seed=11, processes=1)
    pooled = basin_radius_analysis(system.potential, minima, deltas, 6, p, seed=11, processes=2)
    assert np.array_equal(serial.fraction, pooled.fraction)


def test_climbs_find_the_analytic_basin_saddles_and_their_barriers(system):
    m = np.array([X_ROOTS[0], Y_ROOTS[2]])
    expected = basin_saddles(*m)
    assert len(expected) == 2
    sample = climb_from_minima(system.potential, [m], 12, HSMParams(**PAPER2D_PARAMS), seed=5, processes=1)
    att = sample.attempts[0]
    found = set(k for k in att.keys if k is not None)
    assert 1 <= len(found) <= len(expected)
    e_min = system.potential.energy(m)
    analytic_barriers = sorted(system.potential.energy(s) - e_min for s in expected)
    for k in found:
        barrier = att.saddle_energies[k] - att.energy
        assert min(abs(barrier - b) for b in analytic_barriers) < 1e-9
    # the raw saddles of strings that reached one saddle are copies, far closer than tol
    for c in (c for c in sample.climbs[0] if c.success):
        assert min(np.linalg.norm(c.saddle - s) for s in expected) < 1e-6


def test_pairwise_tol_separates_copies_from_distinct_saddles(system):
    minima = [np.array([X_ROOTS[0], Y_ROOTS[2]]), np.array([X_ROOTS[0], Y_ROOTS[0]]),
              np.array([X_ROOTS[2], Y_ROOTS[2]])]
    sample = climb_from_minima(system.potential, minima, 12, HSMParams(**PAPER2D_PARAMS), seed=9, processes=1)
    raw = sample.raw_saddles()
    data = pairwise_experiment(system.potential, minima + [minima[0] + 1e-10], raw)
    sad = next(s for s in data["sets"] if s["kind"] == "saddles")
    gap = sad["suggestion"]["gap"]
    tol = data["suggested"]["tol_sad"]
    # copies of one saddle (refined to |grad| <= 1e-10) lie below 1e-6; distinct saddles of paper2d are >= 0.4 apart
    assert gap["lower"] < -6 and gap["upper"] > math.log10(0.4)
    assert gap["lower"] < math.log10(tol) < gap["upper"]
    d = 10 ** np.array(sad["log10_distances"])
    assert np.all((d < tol) | (d > 0.4))
    assert data["suggested"]["tol"] == min(data["suggested"]["tol_min"], tol)

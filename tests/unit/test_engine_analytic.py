"""The engine on analytic surfaces: Mueller-Brown (published critical points) and the paper's Fig. 2 surface
(critical points from the analytic equations, solved here with brentq)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from hydra_db.engine.scales import gradient_tolerance
from hydra_db.engine import Status, climb, descend, descend_from_saddle, hydra_step, verify
from hydra_db.params import HSMParams
from hydra_db.potentials.analytic import MullerBrown, Paper2D

# Mueller & Brown, Theor. Chim. Acta 53, 75 (1979), critical points as commonly tabulated (3 decimals), e.g.
# in the NEB/string-method literature (E, Ren & Vanden-Eijnden, PRB 66, 052301 (2002)).
MB_MINIMA = {"A": (-0.558, 1.442), "B": (0.623, 0.028), "C": (-0.050, 0.467)}
MB_SADDLES = {"S1": (-0.822, 0.624), "S2": (0.212, 0.293)}
# which published saddles bound each minimum's basin
MB_ADJACENT = {"A": {"S1"}, "B": {"S2"}, "C": {"S1", "S2"}}
PUBLISHED_TOL = 1.5e-3  # the tabulated coordinates are rounded to 3 decimals

# MB curvatures reach ~4e3, so the paper's dt = 1e-3 (tuned for paper24) would be unstable here
MB_PAPER = HSMParams(method="paper", extend="random", dist_ext=0.1, dt=2e-5, n_step_max=200_000, energy_cap=300.0)
MB_FAST = MB_PAPER.replace(method="fast")


def nearest(table, x):
    name = min(table, key=lambda k: math.dist(table[k], x))
    return name, math.dist(table[name], x)


@pytest.fixture(scope="module")
def mb():
    return MullerBrown()


@pytest.fixture(scope="module")
def mb_minima(mb):
    return {k: descend(mb, v, MB_FAST) for k, v in MB_MINIMA.items()}


def test_mb_minima_match_published(mb, mb_minima):
    for name, res in mb_minima.items():
        assert res.status == Status.CONVERGED, res.message
        assert math.dist(res.x, MB_MINIMA[name]) < PUBLISHED_TOL
        assert res.grad_max <= gradient_tolerance(mb, MB_FAST)
        assert np.max(np.abs(mb.gradient(res.x))) <= gradient_tolerance(mb, MB_FAST)  # against the analytic gradient
        assert res.verification.n_negative == 0


@pytest.mark.parametrize("minimum", sorted(MB_MINIMA))
def test_mb_fast_strings_find_published_adjacent_saddles(mb, mb_minima, minimum):
    x_min = mb_minima[minimum].x
    found = set()
    for seed in range(8):
        c = climb(mb, x_min, MB_FAST, seed)
        if c.status == Status.RUNAWAY:
            continue  # MB rises without bound in some directions: those strings never meet a saddle
        assert c.status == Status.CONVERGED, c.message
        name, dist = nearest(MB_SADDLES, c.saddle)
        assert dist < PUBLISHED_TOL, (name, c.saddle)
        assert np.max(np.abs(mb.gradient(c.saddle))) <= gradient_tolerance(mb, MB_FAST)
        assert c.n_negative == 1 and c.linked
        found.add(name)
    assert found == MB_ADJACENT[minimum]


def test_mb_paper_method_climbs_to_published_saddle(mb, mb_minima):
    results = [climb(mb, mb_minima["A"].x, MB_PAPER, seed) for seed in range(3)]
    ok = [c for c in results if c.status == Status.CONVERGED]
    assert ok, [c.message for c in results]
    for c in ok:
        name, dist = nearest(MB_SADDLES, c.saddle)
        assert name == "S1" and dist < PUBLISHED_TOL
        # the paper's stopping rule (tol_diff on the motion) leaves a small but non-zero gradient
        assert c.grad_max < 1e-2


def test_mb_descent_from_s1_reaches_the_other_minimum(mb, mb_minima):
    c = climb(mb, mb_minima["A"].x, MB_FAST, 0)
    assert c.status == Status.CONVERGED
    d = descend_from_saddle(mb, c.saddle, mb_minima["A"].x, MB_FAST, c.unstable_mode)
    assert d.status == Status.CONVERGED, d.message
    assert nearest(MB_MINIMA, d.minimum) == ("C", pytest.approx(0.0, abs=PUBLISHED_TOL))
    assert d.path.shape == (MB_FAST.mep_images, 2)
    assert np.allclose(d.path[0], c.saddle) and np.allclose(d.path[-1], d.minimum)
    assert np.all(np.diff(d.path_energies) < 1e-9)  # a descent path goes downhill
    seg = np.linalg.norm(np.diff(d.path, axis=0), axis=1)
    assert np.ptp(seg) < 0.05 * seg.mean()  # equally spaced in arclength


# -- the paper's Fig. 2 surface E = x^2 + y^2 + sin(pi x) + cos(pi y) ------------------------------------------

def _roots(f, lo=-3.0, hi=3.0, n=6000):  # n even: the grid avoids the exact root at 0
    grid = np.linspace(lo, hi, n)
    vals = f(grid)
    return [brentq(f, a, b, xtol=1e-15) for a, b, fa, fb in zip(grid[:-1], grid[1:], vals[:-1], vals[1:]) if fa * fb < 0]


def _paper2d_critical_points():
    # dE/dx = 2x + pi cos(pi x) = 0 and dE/dy = 2y - pi sin(pi y) = 0 separate: critical points are pairs of roots
    xs = _roots(lambda x: 2 * x + np.pi * np.cos(np.pi * x))
    ys = _roots(lambda y: 2 * y - np.pi * np.sin(np.pi * y))
    xcurv = {x: 2 - np.pi**2 * np.sin(np.pi * x) for x in xs}
    ycurv = {y: 2 - np.pi**2 * np.cos(np.pi * y) for y in ys}
    minima = [(x, y) for x in xs for y in ys if xcurv[x] > 0 and ycurv[y] > 0]
    saddles = [(x, y) for x in xs for y in ys if (xcurv[x] > 0) != (ycurv[y] > 0)]
    return xs, ys, minima, saddles


def _adjacent_saddles(xs, ys, minimum, saddles):
    """Saddles next to a minimum of the separable surface: one coordinate shared, the other the neighbouring
    root (a 1-D maximum) on either side."""
    out = set()
    for k, (coords, other) in enumerate(((xs, 1), (ys, 0))):
        i = coords.index(minimum[k])
        for j in (i - 1, i + 1):
            if 0 <= j < len(coords):
                cand = [s for s in saddles if s[k] == coords[j] and s[1 - k] == minimum[1 - k]]
                out.update(cand)
    return out


@pytest.mark.parametrize("method", ["fast", "paper"])
def test_paper2d_strings_find_adjacent_saddles(method):
    pot = Paper2D()
    xs, ys, minima, saddles = _paper2d_critical_points()
    assert len(minima) >= 2 and len(saddles) >= 4
    params = HSMParams(method=method, extend="random", dist_ext=0.3, n_strings=10 if method == "fast" else 6)
    for m in minima:
        step = hydra_step(pot, m, params, seed=7, processes=1)
        assert step.minima[0]["coords"] == pytest.approx(m, abs=1e-12)
        allowed = _adjacent_saddles(xs, ys, m, saddles)
        assert step.saddles, step.message
        tol = 1e-9 if method == "fast" else 1e-3
        for s in step.saddles:
            target = min(allowed, key=lambda a: math.dist(a, s["coords"]))
            assert math.dist(target, s["coords"]) < tol, (m, s["coords"], allowed)
            assert s["n_negative"] == 1 and s["linked"]
        # every descent lands on an analytic minimum
        for mm in step.minima[1:]:
            assert min(math.dist(mm["coords"], q) for q in minima) < tol


def test_paper2d_verify_counts_index():
    pot = Paper2D()
    _, _, minima, saddles = _paper2d_critical_points()
    assert verify(pot, minima[0], 0).ok
    v = verify(pot, saddles[0], 1)
    assert v.ok and v.n_negative == 1 and v.n_zero == 0 and v.grad_max < 1e-12
    assert not verify(pot, saddles[0], 0).ok
    assert np.all(np.diff(v.eigenvalues) >= 0)

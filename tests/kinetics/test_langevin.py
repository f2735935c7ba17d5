"""Overdamped MFPT on Mueller-Brown against a brute-force overdamped Langevin simulation.

At T = 1.06 every barrier of the surface is >= 8 T (the lowest, from the shallow minimum over the saddle near
(0.21, 0.29) to the minimum near (0.62, 0.03), is 8.52 = 8.04 T). The walkers start in the shallow minimum and stop on
reaching a ball of radius 0.15 around either other minimum (past its saddle: committed). The target is both
other minima because the MFPT to the nearer one alone is, exactly, dominated by the e^-32-rare trajectories
that fall into the deep minimum first and wait ~e^100 there -- physics no finite simulation samples.

Euler-Maruyama for dx = -grad V dt + sqrt(2 T dt) xi (friction 1, k_B = 1), dt = 4e-5: dt * lambda_max is 0.05
at the start and the saddle (the stiffest mode there, ~1300), so the time-step bias is a few per cent, inside
the 25 % the check allows with Kramers' own O(T/dE) ~ 12 % correction and the ~9 % standard error of 120
walkers. Seeded; each walk is bounded. ~30 s on one core.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import pytest

from hydra_db.kinetics import compute_kinetics

from .conftest import read
from .test_rates import A, X0, Y0, a, b, c, coords_of

PARAMS = np.array([A, a, b, c, X0, Y0], dtype=np.float64)
T = 1.06
DT = 4e-5
RADIUS = 0.15
N_WALKERS = 120
MAX_STEPS = 30_000_000  # per walker: ~40x the mean passage time; never reached at T = 1.06 (asserted)


@numba.njit(cache=True)
def _first_passages(start, targets, radius, T, dt, n, max_steps, seed, p):
    np.random.seed(seed)
    times = np.full(n, -1.0)
    noise = math.sqrt(2.0 * T * dt)
    r2 = radius * radius
    for w in range(n):
        x, y = start[0], start[1]
        for step in range(max_steps):
            gx = 0.0
            gy = 0.0
            for k in range(4):
                dx = x - p[4, k]
                dy = y - p[5, k]
                t = p[0, k] * math.exp(p[1, k] * dx * dx + p[2, k] * dx * dy + p[3, k] * dy * dy)
                gx += t * (2.0 * p[1, k] * dx + p[2, k] * dy)
                gy += t * (p[2, k] * dx + 2.0 * p[3, k] * dy)
            x += -gx * dt + noise * np.random.normal()
            y += -gy * dt + noise * np.random.normal()
            hit = False
            for j in range(targets.shape[0]):
                if (x - targets[j, 0]) ** 2 + (y - targets[j, 1]) ** 2 < r2:
                    hit = True
            if hit:
                times[w] = (step + 1) * dt
                break
    return times


@pytest.mark.slow
def test_overdamped_mfpt_matches_langevin_within_25_percent(mb_db):
    run_id, minima, saddles = read(mb_db)
    xm, _ = coords_of(mb_db, run_id)
    order = sorted(minima, key=lambda m: m.energy)
    shallow, others = order[-1], [order[0], order[1]]
    for s in saddles:  # the condition of the check: every barrier of the network is >= 8 T
        for mid in s.minima:
            assert s.energy - next(m.energy for m in minima if m.id == mid) >= 8 * T
    out = compute_kinetics(minima, saddles, temperature=T, source=[shallow.id], sink=[m.id for m in others],
                           model="overdamped", run_id=run_id)
    times = _first_passages(xm[shallow.id], np.array([xm[m.id] for m in others]), RADIUS, T, DT, N_WALKERS,
                            MAX_STEPS, 20261216, PARAMS)
    assert np.all(times > 0), "a walker ran out of steps"
    mean, stderr = float(times.mean()), float(times.std(ddof=1) / math.sqrt(times.size))
    print(f"overdamped MFPT: Langer/Kramers {out['mfpt']:.4g}, Langevin {mean:.4g} +- {stderr:.2g} "
          f"({N_WALKERS} walkers), ratio {mean / out['mfpt']:.3f}")
    assert abs(mean - out["mfpt"]) <= 0.25 * out["mfpt"]

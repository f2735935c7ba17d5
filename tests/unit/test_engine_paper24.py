"""paper24: the fast method reaches the paper method's saddle from the same initial strings; hydra_step links."""

from __future__ import annotations

import numpy as np
import pytest

from hydra_db.engine import Status, climb, descend, hydra_step
from hydra_db.engine.scales import gradient_tolerance
from hydra_db.params import HSMParams
from hydra_db.systems import get_system

SAME_SADDLE = 1e-2  # tol_sad of Table 1


@pytest.fixture(scope="module")
def start():
    system = get_system("paper24")
    res = descend(system.potential, system.start, HSMParams())
    assert res.status == Status.CONVERGED
    # docs/engine.md: descending the paper's configuration gives E = 0.3776258257
    assert res.energy == pytest.approx(0.3776258257, abs=1e-9)
    assert res.grad_max <= 1e-10 and res.verification.n_negative == 0
    return system.potential, res.x


def _agreement(pot, x_min, seeds):
    fast, paper = HSMParams(method="fast"), HSMParams(method="paper")
    compared = agree = 0
    for seed in seeds:
        p = climb(pot, x_min, paper, seed)
        f = climb(pot, x_min, fast, seed)
        if f.status == Status.CONVERGED:
            assert f.grad_max <= gradient_tolerance(pot, fast) and f.n_negative == 1 and f.linked
        if p.status != Status.CONVERGED:
            continue  # the paper string itself did not give a linked index-1 saddle: nothing to agree with
        compared += 1
        agree += f.status == Status.CONVERGED and np.linalg.norm(pot.displacement(f.saddle, p.saddle)) < SAME_SADDLE
    return compared, agree


def test_fast_reaches_the_paper_saddle_small(start):
    pot, x_min = start
    compared, agree = _agreement(pot, x_min, range(4))
    assert compared >= 3
    assert agree >= 0.9 * compared


@pytest.mark.slow
def test_fast_reaches_the_paper_saddle_20_strings(start):
    pot, x_min = start
    compared, agree = _agreement(pot, x_min, range(100, 120))
    assert compared >= 15
    assert agree >= 0.9 * compared


def test_hydra_step_on_paper24_links_minima(start):
    pot, x_min = start
    params = HSMParams(n_strings=6)
    step = hydra_step(pot, x_min, params, seed=2, processes=1)
    assert step.minima[0]["coords"] == pytest.approx(pot.wrap(x_min))
    assert step.saddles
    for s in step.saddles:
        assert s["n_negative"] == 1 and s["linked"] and s["grad_max"] <= gradient_tolerance(pot, params)
        j = s["minima"][1]
        assert s["minima"][0] == 0 and j is not None and 0 < j < len(step.minima)
        assert s["energy"] > step.minima[0]["energy"] and s["energy"] > step.minima[j]["energy"]
        # climb half starts at the start minimum and ends at the saddle; descent half runs saddle -> minimum j
        assert np.linalg.norm(pot.displacement(s["climb_path"][0], x_min)) < 1e-12
        assert np.linalg.norm(pot.displacement(s["descent_path"][-1], step.minima[j]["coords"])) < 1e-9
        assert np.linalg.norm(pot.displacement(s["descent_path"][0], s["coords"])) < 1e-9
    # unique saddles are further apart than tol_sad
    for a in range(len(step.saddles)):
        for b in range(a):
            assert np.linalg.norm(pot.displacement(step.saddles[a]["coords"], step.saddles[b]["coords"])) > params.tol_sad
    assert sum(r.saddle is not None for r in step.strings) == sum(s["n_strings"] for s in step.saddles)

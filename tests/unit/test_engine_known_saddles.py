"""Early stop of a fast climb heading into a saddle the caller already knows (engine.climb's known_saddles)."""

from __future__ import annotations

import numpy as np
import pytest

from hydra_db.engine import Status, climb, descend
from hydra_db.engine.climbing import match_known_saddle
from hydra_db.errors import HydraInputError
from hydra_db.params import HSMParams
from hydra_db.systems import get_system

FAST = HSMParams(method="fast")


@pytest.fixture(scope="module")
def paper24_first_saddle():
    system = get_system("paper24")
    pot = system.potential
    x_min = descend(pot, system.start, FAST).x
    full = climb(pot, x_min, FAST, 3)
    assert full.status == Status.CONVERGED and full.linked and full.n_negative == 1
    return pot, x_min, full


def test_a_repeated_string_stops_as_the_known_saddle_and_saves_work(paper24_first_saddle):
    pot, x_min, full = paper24_first_saddle
    decoy = pot.wrap(full.saddle + 0.3)  # far from everything: must not match
    again = climb(pot, x_min, FAST, 3, known_saddles=[(decoy, full.energy + 1.0), (full.saddle, full.energy)])
    assert again.status == Status.KNOWN_SADDLE and not again.success
    assert again.known_saddle == 1
    assert np.linalg.norm(pot.displacement(again.saddle, full.saddle)) <= FAST.tol_sad
    # it skipped the link check (its descent from the refined saddle)
    assert again.grad_calls < full.grad_calls - full.link_grad_calls + 1
    assert again.n_negative == -1  # not re-verified: the known saddle was


def test_unrelated_known_saddles_change_nothing(paper24_first_saddle):
    pot, x_min, full = paper24_first_saddle
    other = climb(pot, x_min, FAST, 3, known_saddles=[(pot.wrap(full.saddle + 0.3), full.energy)])
    assert other.status == Status.CONVERGED
    assert other.grad_calls == full.grad_calls
    assert np.array_equal(other.saddle, full.saddle)


def test_the_energy_must_fit_as_well_as_the_distance(paper24_first_saddle):
    pot, x_min, full = paper24_first_saddle
    known = [(full.saddle, full.energy, np.zeros(pot.n_particles, bool))]
    assert match_known_saddle(pot, full.saddle, known, FAST.tol_sad) == 0
    shifted = [(full.saddle, full.energy + 1e-3, np.zeros(pot.n_particles, bool))]
    # the same coordinates but an energy no point within d = 0 of a stationary point can have
    assert match_known_saddle(pot, full.saddle, shifted, FAST.tol_sad) == -1


def test_paper_method_ignores_known_saddles():
    system = get_system("paper2d")
    pot = system.potential
    params = HSMParams(method="paper")
    x_min = descend(pot, system.start, params).x
    seed, first = next((s, r) for s in range(20) if (r := climb(pot, x_min, params, s)).status == Status.CONVERGED)
    again = climb(pot, x_min, params, seed, known_saddles=[(first.saddle, first.energy)])
    assert again.status == Status.CONVERGED and np.array_equal(again.saddle, first.saddle)


@pytest.mark.parametrize("bad, what", [([(np.zeros(3), 0.0)], "known_saddles[0]"),
                                       ([(np.zeros(48), float("nan"))], "energy must be finite"),
                                       ([np.zeros(48)], "(coords, energy) pair")])
def test_bad_known_saddles_are_refused(paper24_first_saddle, bad, what):
    pot, x_min, _ = paper24_first_saddle
    with pytest.raises(HydraInputError, match=re_escape(what)):
        climb(pot, x_min, FAST, 3, known_saddles=bad)


def re_escape(text: str) -> str:
    import re

    return re.escape(text)

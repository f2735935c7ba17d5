"""The engine's knobs beyond Table 1 are HSMParams fields (issue 12, "Constants that change results"): validated,
stored with the run (to_dict / from_dict), and honoured by the engine."""

from __future__ import annotations

import numpy as np
import pytest

from hydra_db.engine import Status, climb, descend
from hydra_db.engine.hydra import string_seed
from hydra_db.engine.refine import Stop, refine_saddle
from hydra_db.errors import HydraInputError
from hydra_db.params import HSMParams
from hydra_db.systems import get_system

KNOBS = ("runaway_length", "paper_stationary_rel", "fast_integrator", "move_cap", "h_cap_stiff", "stop_time_stiff",
         "fast_max_steps", "handoff_rel", "handoff_attempts", "handoff_radius", "handoff_max_negative",
         "refine_max_iter", "refine_trust", "refine_max_trust", "descent_handoff_rel", "descent_handoff_force_rel")


@pytest.fixture(scope="module")
def paper24_minimum():
    system = get_system("paper24")
    params = HSMParams()
    start = descend(system.potential, system.start, params)
    assert start.status == Status.CONVERGED
    return system.potential, start.x


def test_every_knob_is_recorded_and_read_back():
    changed = HSMParams(h_cap_stiff=100.0, fast_max_steps=777, fast_integrator="euler", handoff_attempts=2)
    stored = changed.to_dict()
    assert set(KNOBS) <= set(stored)
    assert HSMParams.from_dict(stored) == changed
    assert HSMParams.from_dict(stored) != HSMParams()


@pytest.mark.parametrize("change, match", [
    ({"fast_integrator": "leapfrog"}, "fast_integrator must be one of rkl, euler"),
    ({"handoff_attempts": -1}, "handoff_attempts must be an integer >= 0"),
    ({"fast_max_steps": 0}, "fast_max_steps must be an integer >= 1"),
    ({"h_cap_stiff": 0.0}, "h_cap_stiff must be a finite number > 0"),
    ({"move_cap": float("nan")}, "move_cap must be a finite number > 0"),
    ({"refine_trust": 0.2, "refine_max_trust": 0.1}, "refine_max_trust must be >= refine_trust"),
])
def test_bad_knobs_are_refused_with_their_name(change, match):
    with pytest.raises(HydraInputError, match=match):
        HSMParams(**change)


def test_the_step_budget_knob_bounds_a_fast_climb(paper24_minimum):
    pot, x_min = paper24_minimum
    tight = HSMParams(fast_max_steps=5)
    result = climb(pot, x_min, tight, string_seed(1, 0))
    assert result.status == Status.NOT_CONVERGED
    assert result.climb_steps <= 5
    assert "fast_max_steps = 5" in result.message
    assert climb(pot, x_min, HSMParams(), string_seed(1, 0)).climb_steps > 5  # the default budget is not binding


def test_a_refinement_stopped_by_max_distance_says_so_in_its_stop_reason(paper24_minimum):
    pot, x_min = paper24_minimum
    # from the minimum along a random direction, a saddle search must walk further than a 1e-6 leash allows
    direction = np.random.default_rng(0).standard_normal(pot.ndof)
    ref = refine_saddle(pot, x_min + 1e-3 * direction, direction, 1e-10, trust=1e-2, max_trust=1e-2,
                        max_distance=1e-6)
    assert not ref.converged
    assert ref.stop == Stop.MAX_DISTANCE


def test_a_run_stored_before_the_knobs_existed_continues_with_their_defaults():
    from hydra_db.store.models import Run
    from hydra_db.store.runs import check_compatible

    system = get_system("paper24")
    params = HSMParams()
    old = {k: v for k, v in params.to_dict().items() if k not in KNOBS}  # as a run of the last release stored it
    run = Run(id=1, system_name=system.name, system_spec=system.spec(), params=old, seed=0)
    check_compatible(run, system, params, 0)  # no error: the missing knobs ran at their defaults
    with pytest.raises(HydraInputError, match="h_cap_stiff: stored 261.0, given 100.0"):
        check_compatible(run, system, params.replace(h_cap_stiff=100.0), 0)

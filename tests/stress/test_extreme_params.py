"""Extreme HSM parameters on paper24: the engine finishes with a status and a reason, never NaN, never a false
saddle.

Stability limit of explicit Euler on the full gradient: 2 / lambda_max, lambda_max = 261 at the paper24 minimum
(docs/engine.md; recomputed here from the analytic Hessian). The paper method steps ``dt * paper_grad_scale`` on
grad V (its MATLAB dV is grad V / 2), so its limit is at dt = 4 / lambda_max = 1.53e-2.
"""

from __future__ import annotations

import numpy as np
import pytest

from hydra_db.engine import Status, climb, descend
from hydra_db.errors import HydraInputError
from hydra_db.params import HSMParams

from .conftest import assert_climb_sane, assert_finite_result

pytestmark = pytest.mark.stress

# the paper method costs ~0.5-1 s per climb at Table 1 n_step_max; capped where the case cannot converge anyway
PAPER_CAP = 20_000


def lambda_max(potential, x) -> float:
    return float(np.linalg.eigvalsh(potential.hessian(x))[-1])


def test_stability_limit_matches_engine_notes(paper24_min):
    potential, x = paper24_min
    # docs/engine.md: lambda_max = 261 at the minimum, so 2 / lambda_max = 7.7e-3
    assert lambda_max(potential, x) == pytest.approx(261, rel=0.01)


CASES = [
    ("fast", {"n_images": 3}),
    ("paper", {"n_images": 3, "n_step_max": PAPER_CAP}),
    ("fast", {"dist_ext": 0.5}),  # half the unit box
    ("paper", {"dist_ext": 0.5, "n_step_max": PAPER_CAP}),
    ("fast", {"tol_diff": 1e-14}),
    ("paper", {"tol_diff": 1e-14, "n_step_max": PAPER_CAP}),
    ("fast", {"nu": 1.0001}),
    ("paper", {"nu": 1.0001, "n_step_max": 30_000}),
    ("fast", {"dt": 0.03}),
    ("fast", {"dt": 0.1}),
    ("paper", {"dt": 0.03, "n_step_max": PAPER_CAP}),  # effective step 1.5e-2: twice the stability limit
    ("paper", {"dt": 0.1, "n_step_max": PAPER_CAP}),  # 6.5x beyond it
]


@pytest.mark.timeout(120)
@pytest.mark.parametrize("method,changes", CASES, ids=[f"{m}-{'-'.join(f'{k}={v:g}' for k, v in c.items())}" for m, c in CASES])
@pytest.mark.parametrize("seed", [0, 1])
def test_extreme_parameters_finish_cleanly(paper24_min, method, changes, seed):
    potential, x_min = paper24_min
    params = HSMParams(method=method, **changes)
    c = climb(potential, x_min, params, seed)
    assert_climb_sane(potential, x_min, c, params)
    assert c.steps <= params.n_step_max * (1 + 4)  # n_step_max bounds the climb (fast: a few hand-off resumes)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("factor", [1.0, 1.05])
def test_paper_dt_at_and_just_beyond_the_stability_limit(paper24_min, factor):
    potential, x_min = paper24_min
    dt = factor * 4.0 / lambda_max(potential, x_min)  # effective step = factor * 2 / lambda_max
    params = HSMParams(method="paper", dt=dt, n_step_max=PAPER_CAP)
    for seed in (0, 1):
        c = climb(potential, x_min, params, seed)
        assert_climb_sane(potential, x_min, c, params)


@pytest.mark.timeout(60)
def test_unstable_dt_is_reported_not_hidden(paper24_min):
    # far beyond the limit explicit Euler blows up at once: the status must say so
    potential, x_min = paper24_min
    c = climb(potential, x_min, HSMParams(method="paper", dt=0.1, n_step_max=PAPER_CAP), 0)
    assert c.status in (Status.RUNAWAY, Status.NOT_CONVERGED, Status.COLLAPSED)
    assert not c.success and c.message


@pytest.mark.timeout(60)
@pytest.mark.parametrize("method", ["fast", "paper"])
def test_descent_with_tiny_tol_diff_and_huge_dt(paper24_min, method):
    potential, _ = paper24_min
    from hydra_db.systems import get_system

    start = get_system("paper24").start
    for changes in ({"tol_diff": 1e-14, "n_step_max": 2000}, {"dt": 0.1, "n_step_max": 2000}):
        m = descend(potential, start, HSMParams(method=method, **changes))
        assert m.status in Status.ALL and m.message
        assert_finite_result(m)
        if m.success:
            assert m.verification.n_negative == 0


@pytest.mark.parametrize("bad", [{"nu": 1.0}, {"nu": 0.5}, {"n_images": 2}, {"dt": 0.0}, {"tol_diff": -1e-8},
                                 {"dt": float("nan")}, {"n_step_max": 0}, {"dist_ext": float("inf")}])
def test_out_of_range_parameters_are_input_errors_naming_the_parameter(bad):
    with pytest.raises(HydraInputError) as info:
        HSMParams(**bad)
    assert next(iter(bad)) in str(info.value)

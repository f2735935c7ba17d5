"""The engine has no absolute threshold: the paper's 24 disks with epsilon rescaled by 1e-9 and 1e6, and with
every length (radii, box, positions) rescaled by 0.01 and 100, give the same minimum and the same saddles from
the same strings, up to the scale factors (energies x epsilon, coordinates x length).

Parameters are Table 1 in the system's units (HSMParams.for_system), so the lengths dist_ext, tol, tol_diff
scale with the system; fast's step caps and stop rules are relative to the measured stiffness, the system's
force unit and dist_ext (hydra_db.engine.scales)."""

from __future__ import annotations

import numpy as np
import pytest

from hydra_db.engine import climb, descend
from hydra_db.engine.hydra import string_seed
from hydra_db.params import HSMParams
from hydra_db.systems import get_system, system_from_spec

SEEDS = [string_seed(5, i) for i in range(3)]


def _scaled(energy: float, length: float):
    spec = get_system("paper24").spec()
    spec["epsilon"] = spec.get("epsilon", 1.0) * energy
    spec["radii"] = [r * length for r in spec["radii"]]
    spec["box"] = [b * length for b in spec["box"]]
    spec["positions"] = (np.asarray(spec["positions"]) * length).tolist()
    return system_from_spec(spec)


def _network(energy: float, length: float):
    system = _scaled(energy, length)
    pot = system.potential
    params = HSMParams.for_system(pot, method="fast")
    m = descend(pot, system.start, params)
    assert m.status == "converged", m.message
    climbs = [climb(pot, m.x, params, seed) for seed in SEEDS]
    return pot, m, climbs


@pytest.fixture(scope="module")
def reference():
    return _network(1.0, 1.0)


@pytest.mark.parametrize("energy,length", [(1e-9, 1.0), (1e6, 1.0), (1.0, 0.01), (1.0, 100.0)])
def test_same_network_up_to_the_scale_factors(reference, energy, length):
    ref_pot, ref_min, ref_climbs = reference
    pot, m, climbs = _network(energy, length)
    assert m.energy / energy == pytest.approx(ref_min.energy, rel=1e-9)
    gap = pot.displacement(m.x, ref_min.x * length) / length
    assert np.max(np.abs(gap)) < 1e-7
    assert [c.status for c in climbs] == [c.status for c in ref_climbs]
    assert any(c.success for c in ref_climbs)  # the comparison is about saddles, not only failures
    for c, r in zip(climbs, ref_climbs):
        if not r.success:
            continue
        assert c.energy / energy == pytest.approx(r.energy, rel=1e-9)
        assert c.n_negative == r.n_negative == 1 and c.n_zero == r.n_zero
        assert np.max(np.abs(pot.displacement(c.saddle, r.saddle * length) / length)) < 1e-6


@pytest.mark.parametrize("energy,length", [(1e-6, 1.0), (1e3, 1.0), (1.0, 0.01)])
def test_paper_descents_stop_at_the_same_point_up_to_the_scale_factors(energy, length):
    """The paper method's descents stop on the authors' scaled-gradient rule read in the system's units
    (scales.paper_descent_gradient_tolerance): the same number of steps for any epsilon and length. Before, the
    rule compared |grad V| with a length, and any epsilon or length other than Table 1's changed the step counts."""
    from hydra_db.engine.descent import descend_from_saddle

    results = []
    for e, s in ((1.0, 1.0), (energy, length)):
        system = _scaled(e, s)
        pot = system.potential
        params = HSMParams.for_system(pot, method="paper")
        m = descend(pot, system.start, params)
        assert m.status == "converged", m.message
        c = climb(pot, m.x, HSMParams.for_system(pot, method="fast"), SEEDS[0])
        assert c.success, c.message
        d = descend_from_saddle(pot, c.saddle, m.x, params, c.unstable_mode)
        results.append((m, d))
    (m_ref, d_ref), (m, d) = results
    assert m.steps == m_ref.steps and m.energy / energy == pytest.approx(m_ref.energy, rel=1e-9)
    assert d.steps == d_ref.steps and d.status == d_ref.status

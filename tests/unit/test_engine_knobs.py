"""The engine's knobs beyond Table 1 are HSMParams fields (issue 12, "Constants that change results"): validated,
stored with the run (to_dict / from_dict), and honoured by the engine."""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest

from hydra_db.engine import Status, climb, descend
from hydra_db.engine.hydra import string_seed
from hydra_db.engine.refine import HANDOVER_REL, Refinement, Stop, refine_saddle, relax_to_saddle
from hydra_db.errors import HydraInputError
from hydra_db.params import HSMParams
from hydra_db.systems import get_system

KNOBS = ("runaway_length", "paper_stationary_rel", "fast_integrator", "move_cap", "h_cap_stiff", "stop_time_stiff",
         "fast_max_steps", "handoff_rel", "handoff_attempts", "handoff_radius", "handoff_max_negative",
         "refine_max_iter", "refine_stall_trust", "refine_trust", "refine_max_trust", "descent_handoff_rel", "descent_handoff_force_rel",
         "bridge_unlinked", "refine_relax_rattlers", "creep_rescue_radius",
         "creep_handoff_steps", "tangent_rescue_radius")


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
    ({"fast_integrator": "leapfrog"}, "fast_integrator must be one of rkl, rkl2, euler"),
    ({"handoff_attempts": -1}, "handoff_attempts must be an integer >= 0"),
    ({"fast_max_steps": 0}, "fast_max_steps must be an integer >= 1"),
    ({"h_cap_stiff": 0.0}, "h_cap_stiff must be a finite number > 0"),
    ({"move_cap": float("nan")}, "move_cap must be a finite number > 0"),
    ({"refine_trust": 0.2, "refine_max_trust": 0.1}, "refine_max_trust must be >= refine_trust"),
    ({"creep_rescue_radius": -1.0}, "creep_rescue_radius must be a finite number >= 0"),
    ({"creep_rescue_radius": float("inf")}, "creep_rescue_radius must be a finite number >= 0"),
    ({"tangent_rescue_radius": -0.5}, "tangent_rescue_radius must be a finite number >= 0"),
    ({"tangent_rescue_radius": float("nan")}, "tangent_rescue_radius must be a finite number >= 0"),
    ({"creep_handoff_steps": -1}, "creep_handoff_steps must be an integer >= 0"),
    ({"creep_handoff_steps": 10.5}, "creep_handoff_steps must be an integer >= 0"),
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


def test_a_climb_out_of_step_budget_gets_one_last_refinement(paper24_minimum):
    """paper24 string 0 (string_seed(1, 0)) hands off successfully after ~150 steps with the default budget. Cut
    at 120 steps, after one hand-off whose refinement failed, its climbing image lies 5e-3 from that saddle: the
    last refinement (creep_rescue_radius) converges onto the same saddle, verified and linked. Without it the
    tangent-space relaxation from the failed hand-off (tangent_rescue_radius) finds it too; without either the
    climb ends not_converged. (The strings it is for creep: disks N = 1024, phi 0.95, string 1, and disks
    N = 64, phi 0.95, string 6, results/scenes_fast_only.json.)"""
    pot, x_min = paper24_minimum
    full = climb(pot, x_min, HSMParams(), string_seed(1, 0))
    cut = HSMParams(fast_max_steps=120)
    plain = climb(pot, x_min, cut.replace(creep_rescue_radius=0.0, tangent_rescue_radius=0.0), string_seed(1, 0))
    rescued = climb(pot, x_min, cut, string_seed(1, 0))
    relaxed = climb(pot, x_min, cut.replace(creep_rescue_radius=0.0), string_seed(1, 0))
    assert full.success and full.climb_steps > 120
    assert plain.status == Status.NOT_CONVERGED and not plain.linked
    assert rescued.success and rescued.linked and rescued.n_negative == 1
    assert "creep_rescue_radius" in rescued.message
    assert np.abs(pot.displacement(rescued.saddle, full.saddle)).max() < 1e-6
    assert relaxed.success and relaxed.linked and relaxed.n_negative == 1
    assert "tangent-space relaxation" in relaxed.message
    assert np.abs(pot.displacement(relaxed.saddle, full.saddle)).max() < 1e-6


def test_a_string_still_climbing_after_creep_handoff_steps_is_refined_from_its_climbing_image(paper24_minimum):
    """With the hand-off threshold and the stop rule out of reach (handoff_rel 1e-12, tol_diff 1e-300), paper24
    string 0 first hands off after 315 steps, when its climbing image's gradient is ~1e-11. With
    creep_handoff_steps = 200 the refinement from its climbing image at step 200 converges onto the same saddle,
    linked, and the climb ends there."""
    pot, x_min = paper24_minimum
    unreachable = HSMParams(handoff_rel=1e-12, tol_diff=1e-300)
    waits = climb(pot, x_min, unreachable.replace(creep_handoff_steps=0), string_seed(1, 0))
    creeps = climb(pot, x_min, unreachable.replace(creep_handoff_steps=200), string_seed(1, 0))
    assert waits.success and waits.climb_steps > 200
    assert creeps.success and creeps.linked and creeps.climb_steps == 200
    assert "crept for 200 steps" in creeps.message
    assert np.abs(pot.displacement(creeps.saddle, waits.saddle)).max() < 1e-6


def test_a_string_creeping_past_a_failed_creep_rescue_gets_the_tangent_space_rescue_there(paper24_minimum):
    """paper24 string 0: its first hand-off's refinement stalls ~100 steps in; the second hand-off, at step 149,
    converges. With creep_handoff_steps = 20 and a creep rescue that cannot converge (creep_rescue_radius 1e-9
    dist_ext: the refinement stops at once beyond it), the first creep rescue after the failed hand-off fails,
    and the tangent-space rescue from that hand-off runs there instead of only after the step budget or the
    hand-offs are spent: the climb ends before step 149, on the same saddle, linked. With tangent_rescue_radius
    = 0 it creeps on to the second hand-off, as the default climb does. (disks N = 4096, phi 0.9, string 8 crept
    4253 steps more before the rescue from the same hand-off points converged in 1.7 s.)"""
    pot, x_min = paper24_minimum
    full = climb(pot, x_min, HSMParams(), string_seed(1, 0))
    creeping = HSMParams(creep_handoff_steps=20, creep_rescue_radius=1e-9)
    rescued = climb(pot, x_min, creeping, string_seed(1, 0))
    waits = climb(pot, x_min, creeping.replace(tangent_rescue_radius=0.0), string_seed(1, 0))
    assert full.success and full.linked
    assert rescued.success and rescued.linked and rescued.n_negative == 1
    assert "tangent-space relaxation" in rescued.message
    assert rescued.climb_steps < full.climb_steps
    assert np.abs(pot.displacement(rescued.saddle, full.saddle)).max() < 1e-6
    assert waits.success and waits.climb_steps == full.climb_steps
    assert "tangent-space relaxation" not in waits.message


def test_the_tangent_space_rescue_does_not_repeat_from_the_same_hand_off_points(paper24_minimum, monkeypatch):
    """As above, but every tangent-space relaxation fails: the creep rescues after the failed hand-off (steps
    ~120 and ~140) and the end of the climb would each start it from the same failed hand-off, with the same
    result. It runs once; the climb goes on to its second hand-off and converges there."""
    from hydra_db.engine import climbing

    pot, x_min = paper24_minimum
    starts = []

    def fails(potential, x0, tangent, **kwargs):
        starts.append(np.array(x0))
        x = np.array(x0, dtype=np.float64)
        return Refinement(False, x, float(potential.energy(x)), 1.0, 1, 1, "forced to fail", stop=Stop.MAX_ITER)

    monkeypatch.setattr(climbing, "relax_to_saddle", fails)
    result = climb(pot, x_min, HSMParams(creep_handoff_steps=20, creep_rescue_radius=1e-9), string_seed(1, 0))
    assert len(starts) == 1
    assert result.success and result.linked
    assert "tangent-space relaxation" not in result.message


def test_a_refinement_stopped_by_max_distance_says_so_in_its_stop_reason(paper24_minimum):
    pot, x_min = paper24_minimum
    # from the minimum along a random direction, a saddle search must walk further than a 1e-6 leash allows
    direction = np.random.default_rng(0).standard_normal(pot.ndof)
    ref = refine_saddle(pot, x_min + 1e-3 * direction, direction, 1e-10, trust=1e-2, max_trust=1e-2,
                        max_distance=1e-6)
    assert not ref.converged
    assert ref.stop == Stop.MAX_DISTANCE


def _record_refinements(monkeypatch):
    """Record the (args, kwargs) of every saddle refinement a climb starts: (calls, the unpatched function)."""
    from hydra_db.engine import climbing

    calls = []
    original = climbing.refine_saddle

    def record(*args, **kwargs):
        calls.append((args, kwargs))
        return original(*args, **kwargs)

    monkeypatch.setattr(climbing, "refine_saddle", record)
    return calls, original


def test_a_refinement_next_to_an_index_two_point_stops_when_its_trust_radius_has_collapsed(paper24_minimum,
                                                                                        monkeypatch):
    """paper24 string 1 (seed string_seed(1, 1)) first hands off next to a point with two negative modes, where
    P-RFO's steps only raise max |grad V| and halve the trust radius (docs/engine.md): with the stall rule the
    refinement gives up early; without it, it runs to max_iter. The climb ends on the same saddle either way.
    The hand-off point is RKL1's (``fast_integrator="rkl"``): RKL2's path on this string hands off where P-RFO
    converges."""
    pot, x_min = paper24_minimum
    rkl1 = HSMParams(fast_integrator="rkl")
    calls, original = _record_refinements(monkeypatch)
    without = climb(pot, x_min, rkl1.replace(refine_stall_trust=0.0), string_seed(1, 1))
    args, kwargs = calls[0]
    kwargs = {k: v for k, v in kwargs.items() if k != "stall_trust"}
    stuck = original(*args, **kwargs)
    assert stuck.stop == Stop.MAX_ITER and stuck.iterations == HSMParams().refine_max_iter
    lam = np.linalg.eigvalsh(pot.hessian(stuck.x))
    assert np.count_nonzero(lam < -1e-9 * np.abs(lam).max()) == 2
    stalled = original(*args, stall_trust=1e-3, **kwargs)
    assert stalled.stop == Stop.STALLED and not stalled.converged
    assert stalled.iterations < stuck.iterations // 2
    calls.clear()
    with_rule = climb(pot, x_min, rkl1, string_seed(1, 1))
    assert calls[0][1]["stall_trust"] == HSMParams().refine_stall_trust
    assert with_rule.success and without.success
    assert np.abs(pot.displacement(with_rule.saddle, without.saddle)).max() < 1e-6


def test_a_refinement_walking_away_from_where_it_converged_stops_before_its_trust_radius_collapses(
        paper24_minimum, monkeypatch):
    """paper24 string 0 (seed string_seed(1, 0)): its first refinement approaches a point (max |grad V| from
    1.0e-2 to 7.6e-3), then every step raises max |grad V| and halves the trust radius (to 3.3e-2 in 22
    iterations, stopped by stall_trust). Once its trust radius is below 10 stall_trust and max |grad V| twice its
    lowest it stops, stalled, three iterations earlier; the climb then goes on exactly as before."""
    from hydra_db.engine import refine

    pot, x_min = paper24_minimum
    params = HSMParams()
    calls, original = _record_refinements(monkeypatch)
    early = climb(pot, x_min, params, string_seed(1, 0))
    args, kwargs = calls[0]
    first = original(*args, **kwargs)
    assert first.stop == Stop.STALLED and "its lowest" in first.message
    monkeypatch.setattr(refine, "WALK_AWAY_RISE", np.inf)  # the trust-radius rule alone
    late = original(*args, **kwargs)
    assert late.stop == Stop.STALLED and "its lowest" not in late.message
    assert first.iterations < late.iterations and late.grad_max > first.grad_max
    calls.clear()
    before = climb(pot, x_min, params, string_seed(1, 0))
    assert early.success and before.success and early.energy == before.energy
    np.testing.assert_array_equal(early.saddle, before.saddle)
    assert early.climb_steps == before.climb_steps and early.refine_steps < before.refine_steps


def test_the_stall_rule_is_off_where_the_contact_curvature_diverges(monkeypatch):
    # alpha = 1.5 (benchmarks' alpha1.5-disks64 scene, string 1): the last hand-off's refinement dips below the
    # stall threshold while it crosses contact edges; with the rule it stopped there and the string ended
    # not_converged, without it the refinement converges and the saddle links
    from hydra_db.engine import climbing, descend_from_saddle

    system = get_system("disks", n=64, phi=0.9, alpha=1.5, seed=0)
    pot = system.potential
    assert not pot.bounded_curvature
    params = HSMParams.for_system(pot, method="fast")
    x_min = descend(pot, system.start, params).x
    original = climbing.refine_saddle
    passed = []

    def record(*args, **kwargs):
        passed.append(kwargs["stall_trust"])
        return original(*args, **kwargs)

    monkeypatch.setattr(climbing, "refine_saddle", record)
    c = climb(pot, x_min, params, string_seed(1, 1))
    assert passed and all(s is None for s in passed)
    assert c.success, c.message
    d = descend_from_saddle(pot, c.saddle, x_min, params, c.unstable_mode)
    assert d.status == Status.CONVERGED
    monkeypatch.setattr(climbing, "refine_saddle",
                        lambda *a, **k: original(*a, **{**k, "stall_trust": params.refine_stall_trust}))
    with_rule = climb(pot, x_min, params.replace(tangent_rescue_radius=0.0), string_seed(1, 1))
    assert not with_rule.success and "stalled" in with_rule.message
    # the tangent-space rescue (on by default) takes the stalled climb to a verified saddle all the same
    rescued = climb(pot, x_min, params, string_seed(1, 1))
    assert rescued.success and "tangent-space relaxation" in rescued.message, rescued.message


def test_a_refinement_relaxes_rattlers_that_only_touch_and_reaches_papers_saddle():
    # spheres N = 64, phi = 0.68 (benchmarks' spheres64-phi0.68 scene), string 2: at every hand-off the backbone
    # pressed on a rattler at overlaps 1e-7 to 7e-3 of the packing's median, and P-RFO, descending along its
    # tiny negative curvature, stalled; paper reached the saddle at E = 0.0484733 (benchmarks/results/
    # scenes.json, paper, string 2)
    system = get_system("disks", n=64, phi=0.68, dim=3, seed=0)
    pot = system.potential
    params = HSMParams.for_system(pot, method="fast")
    x_min = descend(pot, system.start, params).x
    relaxed = climb(pot, x_min, params, string_seed(1, 2))
    assert relaxed.success, relaxed.message
    assert relaxed.energy == pytest.approx(0.0484733, rel=1e-5)
    plain = climb(pot, x_min, params.replace(refine_relax_rattlers=False, tangent_rescue_radius=0.0), string_seed(1, 2))
    assert not plain.success and "refinement" in plain.message


def test_a_descent_relaxes_rattlers_that_only_touch_and_reaches_a_minimum():
    # disks N = 1024, phi = 0.9 (benchmarks' disks1024-phi0.9 scene), string 2: the descent from its verified
    # saddle met the negative curvature of a rattler that only touches at every Newton attempt and ended
    # unconverged (before: not_minimum, two negative modes); relaxing such rattlers it reaches a minimum. The
    # saddle is stored (tests/data/README.md): later changes to the climb may end the string elsewhere
    from pathlib import Path

    from hydra_db.engine import descend_from_saddle
    from hydra_db.engine.verification import verify

    system = get_system("disks", n=1024, phi=0.9, seed=0)
    pot = system.potential
    params = HSMParams.for_system(pot, method="fast")
    stored = np.load(Path(__file__).parents[1] / "data" / "disks1024_phi0.9_string2_saddle.npz")
    saddle, mode, x_min = stored["saddle"], stored["unstable_mode"], stored["x_min"]
    assert verify(pot, saddle, 1).ok
    relaxed = descend_from_saddle(pot, saddle, x_min, params, mode)
    assert relaxed.status == Status.CONVERGED, relaxed.message
    assert relaxed.n_negative == 0
    plain = descend_from_saddle(pot, saddle, x_min, params.replace(refine_relax_rattlers=False), mode)
    assert plain.status != Status.CONVERGED


def test_refine_relax_rattlers_is_validated():
    with pytest.raises(HydraInputError, match="refine_relax_rattlers must be true or false"):
        HSMParams(refine_relax_rattlers=1)


def test_refine_stall_trust_outside_its_range_is_refused():
    for bad in (-0.1, 1.0, "x", True):
        with pytest.raises(HydraInputError, match="refine_stall_trust must be a number in \\[0, 1\\)"):
            HSMParams(refine_stall_trust=bad)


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


def test_negative_modes_dense_and_sparse_agree_at_a_saddle(paper24_minimum):
    from hydra_db.engine.refine import negative_modes

    pot, x_min = paper24_minimum
    c = climb(pot, x_min, HSMParams(), string_seed(1, 0))
    assert c.success
    lam_d, V_d = negative_modes(pot, c.saddle, sparse=False)
    lam_s, V_s = negative_modes(pot, c.saddle, sparse=True)
    assert lam_d.size == lam_s.size == 1  # an index-1 saddle (verified by climb)
    assert lam_s[0] == pytest.approx(lam_d[0], rel=1e-8)
    assert abs(float(V_d[:, 0] @ V_s[:, 0])) == pytest.approx(1.0, abs=1e-8)


def test_a_hand_off_point_on_ridges_is_kicked_downhill_and_the_string_stays_consistent(monkeypatch):
    """disks N = 256: early hand-off points there have 4-6 negative modes (measured); each kick must lower the
    climbing image's energy, move it by at most a tenth of an image spacing per extra mode, and leave the
    string's energies and gradients those of its images."""
    from hydra_db.engine import climbing

    system = get_system("disks", n=256, phi=0.9, seed=0)
    pot = system.potential
    params = HSMParams.for_system(pot)
    x_min = descend(pot, system.start, params).x
    kicks = []
    real = climbing._kick_off_ridges

    def watched(potential, string, tau):
        before = string.X[-1].copy()
        e_before = float(potential.energy(before))
        calls = real(potential, string, tau)
        kicks.append((before, e_before, string.X[-1].copy(), string.E.copy(), string.G.copy(), string.X.copy(),
                      calls))
        return calls

    monkeypatch.setattr(climbing, "_kick_off_ridges", watched)
    for i in range(4):
        climb(pot, x_min, params, string_seed(1, i))
        if kicks:
            break
    assert kicks, "no hand-off met more than handoff_max_negative negative modes in 4 strings"
    spacing = params.dist_ext / (params.n_images - 1)
    for before, e_before, after, E, G, X, calls in kicks:
        if calls == 0:
            continue  # fewer than two negative modes: nothing to kick
        assert float(pot.energy(after)) < e_before
        n_extra = pot.nfree  # bound: a tenth of a spacing per mode stepped along
        assert np.linalg.norm(pot.displacement(after, before)) <= 0.1 * spacing * np.sqrt(n_extra) + 1e-15
        E_ref, G_ref = pot.energy_gradient_batch(X)
        np.testing.assert_allclose(E, E_ref, rtol=1e-12, atol=0)
        np.testing.assert_allclose(G, G_ref, rtol=1e-10, atol=1e-14)


def test_a_climb_closing_in_on_a_verified_unlinked_saddle_again_ends_with_that_verdict():
    """spheres N = 64, phi = 0.68 (system seed 0), string string_seed(1, 9): the third hand-off refines to a
    verified index-1 saddle whose descent reaches another minimum; the fourth hand-off, within tol_sad of it,
    stalls. The climb used to run on to fast_max_steps and end not_converged."""
    system = get_system("disks", n=64, phi=0.68, dim=3, seed=0)
    pot = system.potential
    params = HSMParams.for_system(pot, method="fast")
    x_min = descend(pot, system.start, params).x
    c = climb(pot, x_min, dataclasses.replace(params, bridge_unlinked=False), string_seed(1, 9))
    assert c.status == Status.NOT_LINKED, c.message
    assert c.climb_steps < params.fast_max_steps // 5


def test_a_sparse_eigensolver_failure_at_a_ridge_kick_does_not_end_the_climb(monkeypatch):
    """At disks N = 4096, phi = 0.86 Lanczos once found 23 of the 27 negative modes the inertia counted at a
    hand-off point, and the SpectralError ended the whole climb (a task failure in a worker). The kick is an
    optimisation: without its modes the climb goes on. disks N = 64, phi = 0.86, string string_seed(1, 3) hands
    off first at a point with 5 negative modes, so it kicks."""
    from hydra_db.engine import climbing
    from hydra_db.engine.spectral import SpectralError

    system = get_system("disks", n=64, phi=0.86, seed=0)
    pot = system.potential
    params = HSMParams.for_system(pot, method="fast")
    x_min = descend(pot, system.start, params).x
    asked = []

    def failing(*args, **kwargs):
        asked.append(1)
        raise SpectralError("Lanczos below the spectrum found 23 eigenvalues below -zero_tol, the inertia counts 27")

    monkeypatch.setattr(climbing, "negative_modes", failing)
    c = climb(pot, x_min, params, string_seed(1, 3))
    assert asked, "the climb never tried a ridge kick: the test lost its point"
    assert c.status in Status.ALL and c.climb_steps > 0


def test_a_not_linked_saddle_is_bridged_to_the_saddle_on_the_ridge_next_to_x_min():
    """disks N = 64, phi = 0.95 (system seed 0), string string_seed(1, 2): both methods reach the index-1 saddle at
    E = 0.40612 whose descent towards the origin ends in another minimum 0.0287 from x_min (README scene table,
    third session). Its string crossed the ridge between x_min's basin and that minimum's. bridge_unlinked climbs
    a second string from x_min aimed at that minimum, onto that ridge: a verified index-1 saddle linked to x_min."""
    from hydra_db.engine import descend_from_saddle, verify
    from hydra_db.identity import identity_distance

    system = get_system("disks", n=64, phi=0.95, seed=0)
    pot = system.potential
    params = HSMParams.for_system(pot, method="fast")
    x_min = descend(pot, system.start, params).x
    plain = climb(pot, x_min, dataclasses.replace(params, bridge_unlinked=False), string_seed(1, 2))
    assert plain.status == Status.NOT_LINKED and plain.unlinked_saddle is None, plain.message
    c = climb(pot, x_min, params, string_seed(1, 2))
    assert c.status == Status.CONVERGED and c.linked, c.message
    assert "bridged" in c.message
    # the first saddle is the one the plain climb reported; the bridged one is another, lower, verified saddle
    assert identity_distance(pot, c.unlinked_saddle, plain.saddle) <= params.tol_sad
    assert identity_distance(pot, c.saddle, plain.saddle) > params.tol_sad
    assert verify(pot, c.saddle, 1).ok and verify(pot, c.unlinked_saddle, 1).ok
    assert c.energy < plain.energy
    assert c.grad_calls > plain.grad_calls  # the first string's work is counted with the bridge's
    assert descend_from_saddle(pot, c.saddle, x_min, params, c.unstable_mode) is not None


def test_bridge_unlinked_is_validated():
    with pytest.raises(HydraInputError, match="bridge_unlinked must be true or false"):
        HSMParams(bridge_unlinked="yes")


def test_a_bridge_that_misses_the_ridge_aims_at_where_the_first_string_left_the_basin(monkeypatch):
    """Hertzian walls, N = 19, phi 0.86 (alpha 2.5, system seed 0), string string_seed(1, 2): both methods reach
    the saddle at E = 0.043381 whose descent towards the origin ends in a minimum m' 0.148 from x_min, nearer
    than dist_ext. The bridge aimed at m' ends in m' itself and stops there (index 0). The second bridge, to the
    first image of the first string that descends elsewhere, climbs onto the ridge: a linked saddle just above
    m' (E = 0.029781 against 0.029772)."""
    from hydra_db.engine import climbing, verify
    from hydra_db.identity import identity_distance

    system = get_system("disks", n=19, phi=0.86, alpha=2.5, boundary="walls", seed=0)
    pot = system.potential
    params = HSMParams.for_system(pot, method="fast")
    x_min = descend(pot, system.start, params).x
    plain = climb(pot, x_min, dataclasses.replace(params, bridge_unlinked=False), string_seed(1, 2))
    assert plain.status == Status.NOT_LINKED, plain.message
    c = climb(pot, x_min, params, string_seed(1, 2))
    assert c.status == Status.CONVERGED and c.linked and "bridged" in c.message, c.message
    assert identity_distance(pot, c.unlinked_saddle, plain.saddle) <= params.tol_sad
    assert verify(pot, c.saddle, 1).ok and c.energy < plain.energy
    monkeypatch.setattr(climbing, "_bridge_along", lambda *args: (None, 0))
    aimed_only = climb(pot, x_min, params, string_seed(1, 2))
    assert aimed_only.status == Status.NOT_LINKED, aimed_only.message


@pytest.mark.parametrize("then", ["last_attempt", "budget"])
def test_a_verified_unlinked_saddle_is_the_verdict_when_the_string_would_only_creep_on(monkeypatch,
                                                                                        paper24_minimum, then):
    """Once a hand-off has verified a saddle that does not link, the climb's verdict is that saddle (so the bridge
    can take it up), not the not_converged of a string creeping on: the last attempt (no hand-off, the string runs
    until it stops) is skipped, and a later attempt that runs out of budget hands the verdict back. alpha = 1.5,
    disks N = 64, string 6 under RKL2 spent 3170 more steps that way and ended not_converged, unbridged. Here the
    link check is made to fail on paper24, and (``budget``) the second stretch of climbing to run out of steps."""
    from hydra_db.engine import climbing, loops

    pot, x_min = paper24_minimum
    params = HSMParams.for_system(pot, method="fast", bridge_unlinked=False,
                                  handoff_attempts=1 if then == "last_attempt" else 2)
    real_check, real_run = climbing.check_saddle, climbing.ClimbingString.run_rkl
    runs = []

    def unlinked(potential, saddle, x0, p):
        check = real_check(potential, saddle, x0, p)
        assert check.status == Status.CONVERGED  # the saddle is a real one: only its link is denied
        return dataclasses.replace(check, status=Status.NOT_LINKED, linked=False, message="made not to link")

    def run(self, *args, **kwargs):
        runs.append(1)
        code = real_run(self, *args, **kwargs)
        return loops.CODE_MAX_STEPS if then == "budget" and len(runs) == 2 else code

    monkeypatch.setattr(climbing, "check_saddle", unlinked)
    monkeypatch.setattr(climbing.ClimbingString, "run_rkl", run)
    c = climb(pot, x_min, params, string_seed(1, 3))  # its first hand-off refines to a saddle (E = 0.380164)
    assert c.status == Status.NOT_LINKED and c.message.startswith("made not to link"), c.message
    assert len(runs) == (1 if then == "last_attempt" else 2)


def test_rattlers_that_follow_add_no_stiffness_to_the_particles_they_touch():
    """_with_rattlers_following: a backbone DOF of its own stiffness a, touching a rattler DOF by a spring k.
    Held out of the step and relaxed, the rattler follows, so the backbone DOF feels a alone (the Schur
    complement k + a - k (1/k) k); the negative part of the rattler's block (curvature -f/r across a contact)
    is not inverted. Dense and sparse Hessians agree."""
    from scipy import sparse

    from hydra_db.engine.refine import _with_rattlers_following

    a, k = 3.0, 5.0
    H = np.array([[k + a, -k, 0.0], [-k, k, 0.0], [0.0, 0.0, -1e-3]])  # DOF 2: a negative, rattler-only mode
    keep, held = np.array([0]), np.array([1, 2])
    dense = _with_rattlers_following(H, keep, held)
    assert dense.shape == (1, 1) and dense[0, 0] == pytest.approx(a, rel=1e-12)
    from_sparse = _with_rattlers_following(sparse.csr_matrix(H), keep, held)
    assert from_sparse.toarray()[0, 0] == pytest.approx(a, rel=1e-12)
    assert _with_rattlers_following(H, keep, np.array([], dtype=np.int64))[0, 0] == k + a  # nothing held


def test_a_refinement_next_to_touching_rattlers_converges_with_them_following():
    # disks N = 1024, phi = 0.86 (benchmarks' disks1024-phi0.86 scene), string 0: its last hand-offs sat where
    # backbone particles 225 and 990 each touch a rattler at 1e-5 of the median overlap; with those rattlers held
    # but their springs left in the model, every P-RFO trial step raised max |grad V| and the refinements
    # stalled (not_converged after 910 steps). With the rattlers following, the string reaches a verified
    # index-1 saddle linked to its minimum.
    system = get_system("disks", n=1024, phi=0.86, seed=0)
    pot = system.potential
    params = HSMParams.for_system(pot, method="fast")
    x_min = descend(pot, system.start, params).x
    c = climb(pot, x_min, params, string_seed(1, 0))
    assert c.success and c.linked, c.message
    assert c.n_negative == 1


def test_a_climb_whose_every_hand_off_fails_says_how_many_failed_and_why_the_last_did(paper24_minimum):
    """The verdict names the first hand-off that failed; when several failed, the message also gives their
    number and the last one's reason (at N = 4096, phi 0.86 the first failed on negative modes and the three after
    it walked away, which the first reason alone hid). One refinement iteration per hand-off: none converges."""
    pot, x_min = paper24_minimum
    params = HSMParams.for_system(pot, method="fast", refine_max_iter=1, creep_rescue_radius=0.0,
                                  tangent_rescue_radius=0.0)
    result = climb(pot, x_min, params, string_seed(1, 0))
    assert result.status == Status.NOT_CONVERGED
    found = re.search(r"; (\d+) hand-offs, no refinement converged, the last: (.+)$", result.message)
    assert found is not None, result.message
    assert 2 <= int(found.group(1)) <= params.handoff_attempts + 1
    assert found.group(2).startswith("max_iter reached")
    assert result.message.startswith("saddle refinement: max_iter reached")


def test_a_hand_off_may_refine_half_a_dist_ext_away_and_reaches_papers_saddle(paper24_minimum):
    """handoff_radius 0.5 (0.25 before): paper24 string 21 refines towards paper's saddle, which lies beyond 0.25
    dist_ext of the climbing image. Paper's saddle energy, 0.4855146, is the recorded paper run's
    (benchmarks/results/scenes.json, paper24, string 21, status converged)."""
    pot, x_min = paper24_minimum
    papers = 0.48551459106253064
    default = HSMParams.for_system(pot, method="fast")
    assert default.handoff_radius == 0.5
    now = climb(pot, x_min, default, string_seed(1, 21))
    before = climb(pot, x_min, default.replace(handoff_radius=0.25), string_seed(1, 21))
    assert now.success and before.success
    assert abs(now.energy - papers) <= 1e-6 * papers
    assert abs(before.energy - papers) > 1e-2 * papers  # 0.25 stopped it: the string linked another saddle


def _failing_handoffs(monkeypatch):
    """Make every hand-off refinement of a climb fail (max_iter) until the tangent-space rescue has started; the
    rescue, and the refine_saddle that finishes it, run unpatched. Returns the counts of both."""
    from hydra_db.engine import climbing

    counts = {"failed": 0, "rescues": 0}
    refine, relax = climbing.refine_saddle, climbing.relax_to_saddle

    def failing(potential, x0, *args, **kwargs):
        if counts["rescues"]:
            return refine(potential, x0, *args, **kwargs)
        counts["failed"] += 1
        gmax = float(np.abs(potential.gradient(x0)).max())
        return Refinement(False, np.array(x0), float(potential.energy(x0)), gmax, 1, 1, "max_iter reached (patched)",
                          stop=Stop.MAX_ITER)

    def rescue(*args, **kwargs):
        counts["rescues"] += 1
        return relax(*args, **kwargs)

    monkeypatch.setattr(climbing, "refine_saddle", failing)
    monkeypatch.setattr(climbing, "relax_to_saddle", rescue)
    return counts


def test_a_climb_whose_hand_offs_all_fail_is_relaxed_to_its_saddle_in_tangent_space(paper24_minimum, monkeypatch):
    """paper24 string 0 (string_seed(1, 0)) with every hand-off refinement made to fail: the tangent-space rescue
    (refine.relax_to_saddle from the failed hand-off point with the lowest max |grad V|, then refine_saddle)
    ends on the saddle the unpatched climb finds, verified and linked; with tangent_rescue_radius = 0 the climb
    ends not_converged."""
    pot, x_min = paper24_minimum
    full = climb(pot, x_min, HSMParams(), string_seed(1, 0))
    counts = _failing_handoffs(monkeypatch)
    off = climb(pot, x_min, HSMParams(tangent_rescue_radius=0.0), string_seed(1, 0))
    assert counts["failed"] >= 1 and counts["rescues"] == 0
    assert off.status == Status.NOT_CONVERGED and not off.linked
    rescued = climb(pot, x_min, HSMParams(), string_seed(1, 0))
    assert counts["rescues"] == 1
    assert rescued.success and rescued.linked and rescued.n_negative == 1
    assert "tangent-space relaxation" in rescued.message
    assert np.abs(pot.displacement(rescued.saddle, full.saddle)).max() < 1e-6

def test_relax_to_saddle_brings_a_displaced_saddle_back_within_reach_of_refine_saddle(paper24_minimum):
    """From paper24's string-0 saddle displaced by 0.2 dist_ext in a random direction (max |grad V| ~ 1e2 times
    the hand-off threshold's scale), the relaxation reaches HANDOVER_REL of its starting max |grad V| and
    refine_saddle from there converges onto the same saddle. On a 1e-9 leash it stops at max_distance."""
    pot, x_min = paper24_minimum
    params = HSMParams()
    found = climb(pot, x_min, params, string_seed(1, 0))
    assert found.success
    kick = np.random.default_rng(3).standard_normal(pot.ndof)
    kick[~np.isin(np.arange(pot.ndof), pot.free_index)] = 0.0
    start = found.saddle + 0.2 * params.dist_ext * kick / np.linalg.norm(kick)
    g0 = float(np.abs(pot.gradient(start)[pot.free_index]).max())
    relaxed = relax_to_saddle(pot, start, found.unstable_mode, step=params.refine_trust * params.dist_ext,
                              max_distance=4 * params.dist_ext)
    assert relaxed.converged and relaxed.grad_max <= HANDOVER_REL * g0
    assert relaxed.mode is not None and abs(relaxed.mode @ found.unstable_mode) > 0.9
    done = refine_saddle(pot, relaxed.x, relaxed.mode, 1e-10, trust=0.05 * params.dist_ext,
                         max_trust=0.1 * params.dist_ext)
    assert done.converged
    assert np.abs(pot.displacement(done.x, found.saddle)).max() < 1e-6
    leashed = relax_to_saddle(pot, start, found.unstable_mode, step=params.refine_trust * params.dist_ext,
                              max_distance=1e-9)
    assert not leashed.converged and leashed.stop == Stop.MAX_DISTANCE
    with pytest.raises(ValueError, match="non-zero tangent"):
        relax_to_saddle(pot, start, np.zeros(pot.ndof), step=1e-3, max_distance=1.0)


def test_a_descent_below_x_mins_energy_stops_there_and_one_that_links_is_unchanged(paper24_minimum):
    """check_saddle's second descent (the side away from x_min) gives up once its energy is below x_min's
    (climbing._link_floor): accepted flow steps never raise the energy, so it can no longer end in x_min. On paper24
    string_seed(1, 0) the side away from x_min descends to a minimum 0.024 below it (this test measures it first);
    with the floor that descent stops early, below the floor, with fewer gradient calls. The side towards x_min,
    which links, is the same descent with and without the floor, and with and without its path kept."""
    from hydra_db.engine import descend_from_saddle, verify
    from hydra_db.engine.climbing import _link_floor
    from hydra_db.engine.descent import descend_along, oriented_mode
    from hydra_db.identity import identity_distance

    pot, x_min = paper24_minimum
    params = HSMParams()
    c = climb(pot, x_min, params, string_seed(1, 0))
    assert c.status == Status.CONVERGED and c.linked, c.message
    floor = _link_floor(pot, x_min, params)
    assert floor < pot.energy(x_min)
    away = oriented_mode(pot, c.saddle, x_min, verify(pot, c.saddle, 1).lowest_mode)
    full = descend_from_saddle(pot, c.saddle, x_min, params, c.unstable_mode)
    assert full.status == Status.CONVERGED and full.energy < floor  # so the floor can act on this side
    stopped = descend_along(pot, c.saddle, away, params, keep_path=False, energy_floor=floor)
    assert stopped.status == Status.NOT_CONVERGED and "energy floor" in stopped.message
    assert stopped.energy < floor and stopped.grad_calls < full.grad_calls

    towards = [descend_along(pot, c.saddle, -away, params, keep_path=keep, energy_floor=f)
               for keep, f in ((True, None), (False, floor))]
    assert all(d.status == Status.CONVERGED for d in towards)
    assert identity_distance(pot, towards[0].minimum, x_min) <= params.tol_min
    assert np.array_equal(towards[0].minimum, towards[1].minimum)
    assert towards[0].grad_calls == towards[1].grad_calls
    assert towards[0].path.shape[0] == params.mep_images and towards[1].path.shape[0] == 2


def test_a_descent_from_a_saddle_first_falls_off_it_before_newton_is_tried(monkeypatch):
    """Next to a saddle the gradient where the step-off lands is mostly a stiff transient, which one flow step
    relaxes. Counted in the round's peak gradient, it let the flow hand over to Newton at once, next to the saddle,
    where Newton meets the saddle's own negative curvature. The round's first step is now left out of its peak.
    disks N = 256, phi 0.86 (system seed 0), strings string_seed(1, 0..2): before, Newton was tried 6.5e-5 and
    6.2e-4 from the saddle (strings 0 and 2, measured when the rule was added), less than the 0.1 image spacing the
    descent steps off by. Now no attempt lies within that, and each descent still reaches a verified minimum."""
    from hydra_db.engine import descent
    from hydra_db.engine.descent import descend_along, oriented_mode

    system = get_system("disks", n=256, phi=0.86, seed=0)
    pot = system.potential
    params = HSMParams.for_system(pot, method="fast")
    x_min = descend(pot, system.start, params).x
    step_off = 0.1 * params.dist_ext / (params.n_images - 1)
    tried = []
    real_newton = descent.refine_minimum

    def newton(potential, x, *args, **kwargs):
        tried.append(x.copy())
        return real_newton(potential, x, *args, **kwargs)

    for i in range(3):
        c = climb(pot, x_min, params, string_seed(1, i))
        assert c.status == Status.CONVERGED and c.linked, c.message
        mode = oriented_mode(pot, c.saddle, x_min, c.unstable_mode)
        for side in (1.0, -1.0):
            tried.clear()
            monkeypatch.setattr(descent, "refine_minimum", newton)
            d = descend_along(pot, c.saddle, side * mode, params)
            monkeypatch.setattr(descent, "refine_minimum", real_newton)
            assert d.status == Status.CONVERGED, d.message
            assert tried
            nearest = min(float(np.linalg.norm(pot.displacement(x, c.saddle))) for x in tried)
            assert nearest > step_off, (i, side, nearest, step_off)


def test_flow_transient_steps_keep_the_first_gradient_out_of_the_peak_and_the_stop():
    """loops.flow_loop's ``transient_steps`` (the transient rule of descents from a saddle, in one call): the
    gradient before the first step neither counts in the peak nor stops the flow. From a point next to paper24's
    minimum whose gradient is already below gtol, the flow stops at once without it; with transient_steps = 1
    it takes exactly one explicit Euler step, x - h grad V(x), and then stops, with that new point's max
    |grad V| as its peak."""
    from hydra_db.engine import loops

    system = get_system("paper24")
    pot = system.potential
    params = HSMParams.for_system(pot, method="fast")
    x_min = descend(pot, system.start, params).x
    x0 = x_min + 1e-6 * np.random.default_rng(2).standard_normal(x_min.size) * pot.free_mask
    g0 = pot.gradient(x0)
    h = 0.5 * params.paper_step
    gtol = 10.0 * float(np.max(np.abs(g0)))
    fn, args = pot.numba_kernel()

    def run(transient_steps):
        x = x0.copy()
        state = np.zeros(1, dtype=loops.FLOW_STATE)
        controls = loops.flow_controls(h, 0.0, 0.0, gtol, 1.0, 0.0, 0.0, 50, transient_steps)
        code = loops.compiled("flow", args)(fn, args, x, controls, np.empty((2, x.size)), state)
        return code, x, state[0]

    code, x, state = run(0)
    assert code == loops.CODE_CONVERGED and state["steps"] == 0 and state["peak"] == np.max(np.abs(g0))
    np.testing.assert_array_equal(x, x0)
    code, x, state = run(1)
    assert code == loops.CODE_CONVERGED and state["steps"] == 1
    np.testing.assert_array_equal(x, x0 - h * g0)
    assert state["peak"] == np.max(np.abs(pot.gradient(x))) != np.max(np.abs(g0))


def test_a_recorded_descent_holds_a_bounded_path_and_descends_the_same(paper24_minimum, monkeypatch):
    """A recorded fast descent thins its path past max(descent.TRAJECTORY_CAP, 4 mep_images) points (every other
    point dropped, the spacing doubled), so what it holds is bounded by the cap, not by the path's length. The
    descent itself is the same to the last bit (recording only writes the path), and the MEP keeps both ends and
    stays on the path: within a small fraction of dist_ext of the images re-sampled from every point (paper24,
    3 MEP images, a cap of 12 points against no cap)."""
    from hydra_db.engine import descend_from_saddle
    from hydra_db.engine import descent as descent_module

    pot, x_min = paper24_minimum
    params = dataclasses.replace(HSMParams(), mep_images=3)
    c = climb(pot, x_min, params, string_seed(1, 0))
    assert c.status == Status.CONVERGED, c.message
    thinned = []
    every_other_point = descent_module._every_other_point

    def counted(points):
        thinned.append(points.shape[0])
        return every_other_point(points)

    monkeypatch.setattr(descent_module, "_every_other_point", counted)
    monkeypatch.setattr(descent_module, "TRAJECTORY_CAP", 10**9)
    full = descend_from_saddle(pot, c.saddle, x_min, params, c.unstable_mode)
    assert thinned == []
    monkeypatch.setattr(descent_module, "TRAJECTORY_CAP", 8)
    capped = descend_from_saddle(pot, c.saddle, x_min, params, c.unstable_mode)
    assert thinned and max(thinned) <= 12 + descent_module.FLOW_CHUNK + 2  # the cap plus one chunk's points
    assert capped.status == full.status == Status.CONVERGED
    assert np.array_equal(capped.minimum, full.minimum) and capped.energy == full.energy
    assert (capped.steps, capped.grad_calls) == (full.steps, full.grad_calls)
    assert capped.path.shape == full.path.shape == (3, pot.ndof)
    assert np.array_equal(capped.path[0], full.path[0]) and np.array_equal(capped.path[-1], full.path[-1])
    gap = float(np.linalg.norm(pot.displacement(capped.path[1], full.path[1])))
    assert 0.0 < gap <= 0.05 * params.dist_ext, gap

"""String kernels: equal-arclength re-interpolation (minimum image, linear and spline), the cut rule, tangents,
step-by-step iteration, seeds."""

from __future__ import annotations

import itertools

import numba
import numpy as np
import pytest

from hydra_db.engine import ClimbingString, climb, extension_end, hydra_step, initial_string, string_seed
from hydra_db.engine.strings import (
    INTERP_LINEAR,
    INTERP_SPLINE,
    climbing_tangent,
    first_cut,
    reinterpolate,
)
from hydra_db.params import HSMParams
from hydra_db.potentials.analytic import Paper2D
from hydra_db.systems import get_system


def _segments(X, period):
    d = np.diff(X, axis=0)
    d = np.where(period > 0, d - period * np.floor(d / np.where(period > 0, period, 1) + 0.5), d)
    return np.linalg.norm(d, axis=1)


def test_linear_reinterpolation_equalises_arclength_and_keeps_ends():
    rng = np.random.default_rng(0)
    X = np.cumsum(rng.random((7, 4)) * rng.random((7, 1)), axis=0)
    out = np.empty((11, 4))
    period = np.zeros(4)
    total = reinterpolate(X, 7, 11, period, INTERP_LINEAR, out)
    assert total == pytest.approx(_segments(X, period).sum())
    assert np.array_equal(out[0], X[0])
    assert np.allclose(out[-1], X[-1])
    # images lie on the polyline and (for a straight-ish random walk) the chord lengths are nearly equal
    seg = _segments(out, period)
    assert seg.sum() <= total + 1e-12


def test_reinterpolation_of_a_straight_line_is_exactly_uniform_for_both_strategies():
    t = np.array([0.0, 0.1, 0.15, 0.5, 1.0])
    X = np.outer(t, [1.0, -2.0, 0.5])
    for interp in (INTERP_LINEAR, INTERP_SPLINE):
        out = np.empty((6, 3))
        reinterpolate(X, 5, 6, np.zeros(3), interp, out)
        assert np.allclose(out, np.outer(np.linspace(0, 1, 6), [1.0, -2.0, 0.5]), atol=1e-12)


def test_spline_is_the_natural_cubic_spline_in_chord_arclength():
    from scipy.interpolate import CubicSpline

    theta = np.linspace(0, np.pi / 2, 5)
    X = np.stack([np.cos(theta), np.sin(theta)], axis=1)
    knots = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(X, axis=0), axis=1))])
    out = np.empty((9, 2))
    reinterpolate(X, 5, 9, np.zeros(2), INTERP_SPLINE, out)
    assert np.allclose(out, CubicSpline(knots, X, bc_type="natural")(np.linspace(0, knots[-1], 9)), atol=1e-13)
    lin = np.empty((9, 2))
    reinterpolate(X, 5, 9, np.zeros(2), INTERP_LINEAR, lin)
    # away from the natural end conditions the spline follows the circle far better than the polyline
    inner = slice(2, 7)
    assert (np.max(np.abs(np.linalg.norm(out[inner], axis=1) - 1))
            < 0.2 * np.max(np.abs(np.linalg.norm(lin[inner], axis=1) - 1)))


def test_reinterpolation_uses_the_minimum_image_across_the_boundary():
    # one particle in a unit box crossing x = 1: wrapped positions 0.98, 0.99, 0.00, 0.01
    X = np.array([[0.98, 0.5], [0.99, 0.5], [0.00, 0.5], [0.01, 0.5]])
    period = np.ones(2)
    out = np.empty((4, 2))
    total = reinterpolate(X, 4, 4, period, INTERP_LINEAR, out)
    assert total == pytest.approx(0.03)  # not ~1.0 as with the wrapped difference
    assert np.allclose(_segments(out, period), 0.01)
    tau = np.empty(2)
    assert climbing_tangent(X, 4, period, tau) == pytest.approx(0.01)
    assert np.allclose(tau, [1.0, 0.0])


def test_cut_rule_is_the_authors():
    # the first fall after image k >= 2: keep images 0..k; a fall right after image 0 or 1 is ignored
    assert first_cut(np.array([0.0, 1.0, 2.0, 3.0, 2.5, 4.0]), 6) == 3
    assert first_cut(np.array([0.0, -1.0, 2.0, 3.0, 4.0]), 5) == -1
    assert first_cut(np.array([0.0, 1.0, 0.5, 3.0, 4.0]), 5) == -1
    assert first_cut(np.array([0.0, 1.0, 2.0, 1.0, 0.0]), 5) == 2
    assert first_cut(np.arange(5.0), 5) == -1


def test_irun_steps_match_a_single_run():
    pot = Paper2D()
    params = HSMParams(method="paper", extend="random", dist_ext=0.3)
    x_min = np.array([-0.41491159597233657, 0.8241812189504935])
    rng = np.random.default_rng(3)
    X = initial_string(pot, x_min, extension_end(pot, x_min, params, rng), params.n_images)
    a = ClimbingString(pot, X, params, params.dt * params.paper_grad_scale, np.inf)
    b = ClimbingString(pot, X, params, params.dt * params.paper_grad_scale, np.inf)
    steps = list(itertools.islice(a.irun(), 40))
    assert [s for s, _ in steps] == list(range(1, 41))
    b.run(40)
    assert np.array_equal(a.X, b.X) and a.grad_calls == b.grad_calls


def test_extensions():
    system = get_system("paper24")
    pot = system.potential
    params = HSMParams()
    for extend in ("particle", "random"):
        end = extension_end(pot, system.start, params.replace(extend=extend), np.random.default_rng(5))
        d = pot.displacement(end, system.start)
        assert np.linalg.norm(d) == pytest.approx(params.dist_ext)
        assert np.all(d[~pot.free_mask] == 0)  # the pinned particle never moves
        moved = np.flatnonzero(np.any(d.reshape(-1, 2) != 0, axis=1))
        assert (len(moved) == 1) if extend == "particle" else (len(moved) > 1)


def test_seeds_are_deterministic_and_independent_of_processes():
    assert string_seed(1, 0) == string_seed(1, 0) != string_seed(1, 1)
    pot = Paper2D()
    params = HSMParams(extend="random", dist_ext=0.3, n_strings=4)
    x_min = np.array([-0.41491159597233657, 0.8241812189504935])
    serial = hydra_step(pot, x_min, params, seed=11, processes=1)
    pooled = hydra_step(pot, x_min, params, seed=11, processes=2)
    assert [r.seed for r in serial.strings] == [r.seed for r in pooled.strings]
    assert [r.saddle for r in serial.strings] == [r.saddle for r in pooled.strings]
    assert np.allclose([s["energy"] for s in serial.saddles], [s["energy"] for s in pooled.saddles], atol=1e-12)
    c = climb(pot, x_min, params, serial.strings[0].seed)
    assert c.status == serial.strings[0].status and c.seed == serial.strings[0].seed


def test_compiled_paper_step_matches_the_numpy_reference_on_periodic_paper24():
    system = get_system("paper24")
    pot = system.potential
    params = HSMParams(method="paper", extend="random")
    # translate the packing rigidly (a symmetry) so that particle 5 sits just below x = 1, then pick an
    # extension that carries it across: wrapped images then jump by a box length in that coordinate, and only
    # minimum-image differences give the right tangents and arclengths
    x_min = system.start.copy()
    x_min[0::2] += 0.9995 - x_min[10]
    x_min = pot.wrap(x_min)
    for seed in range(50):
        end = extension_end(pot, x_min, params, np.random.default_rng(seed))
        if end[10] > 1.0:
            break
    X = pot.wrap(initial_string(pot, x_min, end, params.n_images))
    assert np.max(np.abs(np.diff(X, axis=0))) > 0.5
    h = params.dt * params.paper_grad_scale
    compiled = ClimbingString(pot, X, params, h, np.inf)
    reference = ClimbingString(pot, X, params, h, np.inf)
    events = [reference.step_python() for _ in range(700)]
    compiled.run(700)
    assert set(events) == {"step", "cut"}  # this string is cut (twice) within 700 steps
    assert np.allclose(pot.displacement(compiled.X, reference.X), 0.0, atol=1e-12)
    assert compiled.grad_calls == reference.grad_calls and compiled.n_cuts == reference.n_cuts


def _climbing_image_on_the_x_axis(order: int, h: float, t_end: float) -> float:
    """x of the climbing image after flowing t_end with RKL of ``order`` at the constant step h, on Paper2D with
    the string on the axis y = 0 (G_y = 2y - pi sin(pi y) vanishes there exactly, so the string stays on it)."""
    pot = Paper2D()
    params = HSMParams(method="fast", tol_diff=1e-300)
    X = initial_string(pot, np.array([-0.45, 0.0]), np.array([-0.35, 0.0]), 5)
    string = ClimbingString(pot, X, params, h, np.inf)
    n = int(round(t_end / h))
    code = string.run_rkl(n, lam_max=2.0 + np.pi ** 2, move_cap=1e9, h_cap=h, stop_time=1.0, order=order)
    assert code == 1 and string.steps == n  # loops.CODE_MAX_STEPS: no cut, no stop, no rejected step
    assert np.all(string.X[:, 1] == 0.0)
    return float(string.X[-1, 0])


@pytest.mark.parametrize("order", [1, 2])
def test_the_fast_climb_integrators_converge_at_their_order(order):
    # On the axis the climbing image alone obeys dx/dt = (nu - 1) dE/dx with E(x) = x^2 + sin(pi x) + 1 (Eq. 1
    # with the tangent along the axis; the other images are re-spaced between it and the fixed image): solved
    # here to 1e-12 by scipy. Halving the step divides RKL1's error by ~2 and RKL2's by ~4.
    from scipy.integrate import solve_ivp

    nu, t_end = HSMParams().nu, 0.05
    exact = solve_ivp(lambda t, x: (nu - 1.0) * (2.0 * x + np.pi * np.cos(np.pi * x)), (0.0, t_end), [-0.35],
                      rtol=1e-12, atol=1e-14).y[0, -1]
    errors = [abs(_climbing_image_on_the_x_axis(order, t_end / n, t_end) - exact) for n in (20, 40, 80)]
    ratios = [errors[0] / errors[1], errors[1] / errors[2]]
    assert all(2.0 ** order * 0.8 < r < 2.0 ** order * 1.25 for r in ratios), (errors, ratios)


def test_memoised_kernel_addresses_are_numbas_and_change_no_result():
    """loops memoises numba's per-call address lookup of the first-class kernel (170 us a call on paper24): the
    memo must hand back exactly what numba's own lookup gives, per kernel and signature, and a loop run with it
    must give the same descent as one run without it."""
    from numba.experimental import function_type

    from hydra_db.engine import loops

    assert loops.use_kernel_address_memo(True)
    memoised = function_type._get_wrapper_address
    system = get_system("paper24")
    params = HSMParams.for_system(system.potential, method="fast")
    x_min = system.start.ravel()
    X = initial_string(system.potential, x_min, extension_end(system.potential, x_min, params, np.random.default_rng(3)),
                       params.n_images)

    def run_flow():
        fn, args = system.potential.numba_kernel()
        x = X[-1].copy()
        path = np.empty((4, x.size))
        state = np.zeros(1, dtype=loops.FLOW_STATE)
        controls = loops.flow_controls(params.paper_step, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 50)
        loops.compiled("flow", args)(fn, args, x, controls, path, state)
        return x

    with_memo = run_flow()
    try:
        loops.use_kernel_address_memo(False)
        original = function_type._get_wrapper_address
        without = run_flow()
    finally:
        loops.use_kernel_address_memo(True)
    assert original is not memoised and function_type._get_wrapper_address is memoised
    np.testing.assert_array_equal(with_memo, without)
    assert not np.array_equal(with_memo, X[-1])  # the flow moved: the comparison is not trivially true
    fn, args = system.potential.numba_kernel()
    kernel_type = numba.types.FunctionType(numba.types.void(loops._M, loops._V, loops._M, numba.typeof(args)))
    sig = kernel_type.signature
    assert memoised(fn, sig) == original(fn, sig) > 0
    assert memoised(fn, sig) == original(fn, sig)  # the second answer comes from the memo

"""One climbing string: extend from a minimum, climb, cut, (fast: refine), verify index 1, check the link.

``paper`` is the authors' algorithm (Moakler & Newhall, Sec. 2; their ``climb.m``): explicit Euler with
``dt`` on ``paper_grad_scale * grad V``, Eq. 1 on the last image, re-interpolation every step, the
monotonicity cut, and the ``tol_diff`` stopping rule.

``fast`` follows the same climbing flow from the same initial string, with three changes (docs/engine.md):

1. the flow is integrated by RKL2, a second-order stiffness-stabilised explicit Runge-Kutta scheme
   (loops.climb_rkl_loop; ``fast_integrator="rkl"``: its first-order sibling RKL1, the default before):
   the time step is set by accuracy (no image moves more than move_cap * dist_ext / (n_images - 1) per step)
   and the number of stages by stability at lambda_max (analytic Hessian at the two ends of the initial
   string), instead of the paper's step ~15x below the explicit stability limit; re-interpolation, the
   monotonicity cut and the stopping tests follow every step as in ``paper``;
2. once the climbing image's max |grad V| is below the hand-off threshold (handoff_rel * lambda_max * dist_ext,
   ~1e-2 on paper24), a P-RFO refinement with mode following and a trust radius takes it to ``refine_tol``.
   The hand-off is guarded: the refined point must stay within handoff_radius * dist_ext of the climbing image,
   have Hessian index 1 and be linked to x_min; otherwise the climb resumes with a 10x tighter threshold;
3. the descents (link check, next minimum) are compiled RKL flows finished by Newton steps (descent.py);
4. a verified saddle whose descent towards the origin ends in another minimum m' (``not_linked``) is bridged
   (``bridge_unlinked``): one more string from x_min, extended towards m', climbs onto the ridge between the
   two basins, and its saddle, linked to x_min, is the result when it verifies (:func:`_bridge`; if that
   misses, :func:`_bridge_along` aims at where the first string left x_min's basin).

``fast_integrator="euler"`` switches 1. to explicit Euler at FAST_STEP / lambda_max (kept for comparison).
A verified saddle that does not link ends the climb once the string would only creep on from it (the last,
hand-off-free attempt is skipped, and an attempt that runs out of budget hands its verdict back), so 4. can act.
A string that creeps with no verdict (still climbing creep_handoff_steps steps after its last hand-off, or out
of budget) is refined from its climbing image with the wider creep_rescue_radius.
Every knob named here is an HSMParams field (hydra_db.params), stored with the run.
"""

from __future__ import annotations

import dataclasses
import time
import weakref
from dataclasses import dataclass

import numpy as np

from ..errors import HydraInputError
from ..identity import CriticalPoint, rattler_mask, same_state, state_distance
from ..identity import identity_distance as state_gap  # rattlers of either state excluded
from . import loops
from .adapter import kernel_of, period_of
from .descent import (UNJAMMED_ENERGY, _descend_point, check_positions, descend_along, resample_path,
                      step_off_negative_mode, unjammed_energy_scale)
from .linalg import stiffness, use_sparse
from .refine import Stop, negative_modes, refine_saddle, relax_to_saddle
from .spectral import SpectralError, release_heap
from .results import ClimbResult, Status
from .scales import gradient_tolerance
from .strings import INTERP_CODES
from .verification import free_grad_max, verify

# The fast method's knobs (hand-off threshold and attempts, RKL step caps, the stop rule's time, the step
# budget, the refinement's trust radius, ...) are HSMParams fields, stored with every run: see hydra_db.params.
FAST_STEP = 1.0  # fast_integrator="euler" only: step in units of 1/lambda_max (non-oscillatory limit; stable < 2)


def as_rng(seed) -> tuple[np.random.Generator, int | None]:
    if isinstance(seed, np.random.Generator):
        return seed, None
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)) or int(seed) < 0:
        raise HydraInputError(f"seed must be a non-negative integer, got {seed!r}")
    return np.random.default_rng(int(seed)), int(seed)


def extension_end(potential, x_min, params, rng: np.random.Generator) -> np.ndarray:
    """End point of the initial string, dist_ext from x_min.

    ``random``: a uniformly random unit direction in free-DOF space. ``particle`` (the authors' code): one random
    free particle displaced by dist_ext in a uniformly random direction.

    Rattlers of x_min (caged particles without enough contacts: zero modes) are left out of both: a string that
    moves a rattler climbs nothing (flat energy) and creeps to its step budget. They stay free to move when the
    climb pushes a neighbour into them; only the initial direction skips them."""
    x_end = np.array(x_min, dtype=np.float64)
    rattler_dof = np.repeat(rattler_mask(potential, x_min), potential.dim)
    free = potential.free_mask & ~rattler_dof
    if not free.any():
        raise HydraInputError("every free particle of x_min is a rattler: no direction to extend the string in "
                              "(an unjammed packing has no basin to climb out of)")
    if params.extend == "random":
        d = rng.standard_normal(potential.ndof)
        d[~free] = 0.0
    else:
        movable = np.flatnonzero(free.reshape(potential.n_particles, potential.dim).any(axis=1))
        i = int(rng.choice(movable))
        d = np.zeros(potential.ndof)
        block = slice(i * potential.dim, (i + 1) * potential.dim)
        d[block] = rng.standard_normal(potential.dim)
        d[~free] = 0.0
    x_end += params.dist_ext * d / np.linalg.norm(d)
    return x_end


def initial_string(potential, x_min, x_end, m: int) -> np.ndarray:
    """m images on the straight line from x_min to x_end (minimum-image difference)."""
    step = potential.displacement(x_end, x_min)
    return np.ascontiguousarray(x_min[None, :] + np.linspace(0.0, 1.0, m)[:, None] * step[None, :])


class ClimbingString:
    """The climbing string state, evolved by the compiled loop in chunks, or one step at a time by ``irun``.

    ``X`` (m, ndof), ``E`` (m,), ``G`` (m, ndof) are always consistent; counters are [steps, grad_calls, n_cuts].
    """

    def __init__(self, potential, X, params, h: float, energy_cap: float) -> None:
        self.potential = potential
        self.params = params
        self.X = np.array(X, dtype=np.float64, order="C", copy=True)  # evolved in place: never alias the caller
        self.E, self.G = potential.energy_gradient_batch(self.X)
        self.h = float(h)
        self.energy_cap = float(energy_cap)
        self.counters = np.array([0, self.X.shape[0], 0], dtype=np.int64)
        self.period = period_of(potential)
        self.fn, self.args = kernel_of(potential)
        self.interp = INTERP_CODES[params.interp]
        self.min_length = 1e-12 * params.dist_ext
        # a string this long climbs towards infinity (the paper's basins are ~dist_ext across)
        self.max_length = params.runaway_length * params.dist_ext

    def run(self, n_step_max: int, handoff_gtol: float = 0.0, tol_diff: float | None = None) -> int:
        """Advance until a stopping rule fires; returns a loops.CODE_* value."""
        loop = loops.compiled("climb", self.args)
        return loop(self.fn, self.args, self.X, self.E, self.G, self.period, self.h, float(self.params.nu),
                    float(self.params.tol_diff if tol_diff is None else tol_diff), int(n_step_max), self.interp,
                    float(handoff_gtol), self.energy_cap, self.min_length, self.max_length, self.counters)

    def run_rkl(self, n_step_max: int, lam_max: float, move_cap: float, h_cap: float, handoff_gtol: float = 0.0,
                stop_time: float | None = None, order: int = 1) -> int:
        """Like :meth:`run` with an RKL integrator (see loops.climb_rkl_loop); ``stop_time``: the flow time
        per which tol_diff is judged (default: the paper's step dt * paper_grad_scale); ``order``: 1 (RKL1) or 2
        (RKL2)."""
        loop = loops.compiled("climb_rkl", self.args)
        if stop_time is None:
            stop_time = self.params.paper_step
        return loop(self.fn, self.args, self.X, self.E, self.G, self.period, float(lam_max), float(move_cap),
                    float(h_cap), float(self.params.nu), float(self.params.tol_diff), int(n_step_max), self.interp,
                    float(handoff_gtol), self.energy_cap, self.min_length, self.max_length, self.counters,
                    float(stop_time), int(order))

    def irun(self, n_step_max: int | None = None):
        """Generator: one step per iteration (ASE ``irun`` style); yields (step, code or None)."""
        limit = self.params.n_step_max if n_step_max is None else n_step_max
        while self.counters[loops.STEPS] < limit:
            code = self.run(self.counters[loops.STEPS] + 1)
            done = code != loops.CODE_MAX_STEPS
            yield int(self.counters[loops.STEPS]), (code if done else None)
            if done:
                return

    def step_python(self) -> str:
        """One ``paper`` step in plain numpy through the potential protocol (readable reference of
        loops.climb_loop, same order of operations; tests check the compiled loop against it).
        Returns "cut", "converged", "runaway" or "step"."""
        pot, p = self.potential, self.params
        X, m = self.X, self.X.shape[0]
        tau = pot.displacement(X[-1], X[-2])
        tau /= np.linalg.norm(tau)
        X0 = X.copy()
        G = self.G
        X[1:-1] -= self.h * G[1:-1]
        X[-1] += self.h * (-G[-1] + p.nu * float(G[-1] @ tau) * tau)
        self.X = X = _resample_numpy(pot, X, m)
        self.counters[loops.STEPS] += 1
        self.E, self.G = pot.energy_gradient_batch(X)
        self.counters[loops.GRAD_CALLS] += m
        if not (np.all(np.isfinite(X)) and np.all(np.isfinite(self.E))):
            return "runaway"
        falls = [k for k in range(2, m - 1) if self.E[k + 1] < self.E[k]]
        if falls:
            self.counters[loops.N_CUTS] += 1
            self.X = _resample_numpy(pot, X[: falls[0] + 1], m)
            self.E, self.G = pot.energy_gradient_batch(self.X)
            self.counters[loops.GRAD_CALLS] += m
            return "cut"
        if np.max(np.abs(pot.displacement(self.X, X0))) < p.tol_diff:
            return "converged"
        return "step"

    @property
    def steps(self) -> int:
        return int(self.counters[loops.STEPS])

    @property
    def grad_calls(self) -> int:
        return int(self.counters[loops.GRAD_CALLS])

    @property
    def n_cuts(self) -> int:
        return int(self.counters[loops.N_CUTS])


def _resample_numpy(potential, X, m):
    """Linear re-interpolation of the polyline X to m images equally spaced in minimum-image arclength (numpy)."""
    d = potential.displacement(X[1:], X[:-1])
    U = np.concatenate([X[:1], X[:1] + np.cumsum(d, axis=0)])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(d, axis=1))])
    target = np.linspace(0.0, s[-1], m)
    return np.stack([np.interp(target, s, U[:, q]) for q in range(X.shape[1])], axis=1)


def _no_nan(values: np.ndarray) -> np.ndarray:
    return np.where(np.isnan(values), np.inf, values)


# ``paper``: a stopped string's climbing image is a saddle only if it lies within paper_stationary_rel * dist_ext
# (an HSMParams field, default 5e-3) of the stationary point, estimated by Newton as max |grad V| / (the softest non-zero |lambda|). The paper's
# stopping rule leaves 2e-5 / 1.0 ~ 1e-4 dist_ext on paper24, ~4e-5 dist_ext on Mueller-Brown and ~1.2e-3
# dist_ext on disks N = 64 (Table 1 in its units); with tol_diff = 1e-6 it stops 2e-3 / 1.0 ~ 1.2e-2 dist_ext
# away on paper24, which is not a saddle yet.


def _stationarity(potential, x, ver, params) -> SaddleCheck | None:
    """None when x passes the paper method's stationarity check, else the failing SaddleCheck."""
    lam = np.abs(np.asarray(ver.eigenvalues, dtype=np.float64))
    soft = lam[lam > ver.zero_tol]
    if soft.size == 0:
        return None  # no curvature to judge by: the index check has already spoken
    distance = ver.grad_max / float(soft.min())
    limit = params.paper_stationary_rel * params.dist_ext
    if distance <= limit:
        return None
    return SaddleCheck(Status.NOT_STATIONARY, f"the string stopped ~{distance:.3g} from the stationary point "
                       f"(max |grad V| {ver.grad_max:.3g} / softest |lambda| {float(soft.min()):.3g}) > "
                       f"{params.paper_stationary_rel:g} dist_ext: not a saddle yet (tighten tol_diff)", ver)


# the verdicts of a bridge (see _bridge) that replace the first string's not_linked one
BRIDGED = (Status.CONVERGED, Status.KNOWN_SADDLE)

_CODE_STATUS = {
    loops.CODE_RUNAWAY: (Status.RUNAWAY, "the string produced NaN/inf, passed the energy cap, or grew longer than "
                                         "runaway_length dist_ext"),
    loops.CODE_COLLAPSED: (Status.COLLAPSED, "the string shrank to zero length"),
    loops.CODE_MAX_STEPS: (Status.NOT_CONVERGED, "n_step_max reached before the string stopped moving"),
}


def climb(potential, x_min, params, seed, known_saddles=None) -> ClimbResult:
    """One string from the minimum ``x_min``: see the module docstring. A failure is a status, not an exception.

    ``known_saddles``: optional ``[(coords, energy), ...]`` or ``[(coords, energy, rattler_mask), ...]`` of
    verified saddles already linked to ``x_min`` (a stored mask saves recomputing it for every string). A ``fast``
    climb whose refined saddle is one of them (see :func:`match_known_saddle`) stops before the link check, with
    status ``known_saddle`` and ``known_saddle`` = its index: the work that would only rediscover a stored saddle
    is skipped. ``paper`` ignores it (the authors' algorithm)."""
    params.validate()
    x_min = check_positions(potential, x_min, "x_min")
    known = _known_saddles(potential, known_saddles)
    rng, seed_int = as_rng(seed)
    t0 = time.perf_counter()
    flat = _unjammed_start(potential, x_min)
    if flat:
        return _start_refused(potential, x_min, params, seed_int, Status.UNJAMMED, flat, time.perf_counter() - t0)
    timings = {}
    first = None  # fast, bridged: the first climb's (saddle, check)
    earlier = (0, 0, 0)  # fast, bridged: the first string's steps, gradient calls and cuts
    extra_steps = extra_calls = 0  # fast: the work of a bridge not reported (a missed one, the basin tests)
    x_end = extension_end(potential, x_min, params, rng)
    X = initial_string(potential, x_min, x_end, params.n_images)
    e_cap = float("inf") if params.energy_cap is None else params.energy_cap
    if params.method == "paper":
        string = ClimbingString(potential, X, params, params.paper_step, e_cap)
        code = string.run(params.n_step_max)
        saddle = string.X[-1].copy()
        refine_iter = 0
        refine_calls = 0
        check = None
    else:
        string, lam_max = _fast_string(potential, x_min, X, params, e_cap)
        code, saddle, refine_iter, refine_calls, check = _fast_climb(potential, string, x_min, params, lam_max,
                                                                     timings, known)
        if params.bridge_unlinked and check is not None and check.far_minimum is not None:
            bridge = _bridge(potential, x_min, check.far_minimum, params, e_cap, known)
            aimed = "towards that minimum"
            if bridge is None or bridge[5].status not in BRIDGED:
                # aimed at m' the bridge missed the ridge (m' far off, or so near that the end sat in it): aim at
                # where the first string itself left x_min's basin
                along, basin_calls = _bridge_along(potential, string.X, x_min, params, e_cap, known)
                missed = along  # the bridge whose string is not reported: its work is counted here
                if along is not None and along[5].status in BRIDGED:
                    bridge, missed = along, bridge
                    aimed = "towards where the first string left x_min's basin"
                if missed is not None:
                    extra_steps += missed[0].steps + missed[3]
                    extra_calls += missed[0].grad_calls + missed[4]
                extra_calls += basin_calls
            if bridge is not None:
                b_string, b_code, b_saddle, b_iter, b_calls, b_check, b_timings = bridge
                for key, value in b_timings.items():
                    timings[key] = timings.get(key, 0.0) + value
                refine_iter, refine_calls = refine_iter + b_iter, refine_calls + b_calls
                if b_check.status in BRIDGED:  # report the bridge's string
                    first, earlier = (saddle, check), (string.steps, string.grad_calls, string.n_cuts)
                    string, code, saddle, check = b_string, b_code, b_saddle, b_check
                else:  # report the first string; the bridge's work is counted all the same
                    earlier = (b_string.steps, b_string.grad_calls, b_string.n_cuts)
    timings["climb_s"] = time.perf_counter() - t0
    steps_climb = string.steps + earlier[0]

    def result(status, message, linked=False, link_distance=float("inf"), ver=None, mode=None, link_calls=0,
               link_counted=False,
               known_index=-1):
        # a runaway hands back the last finite string; energies that overflowed there are +inf, never NaN
        path = string.X.copy()
        path[-1] = saddle
        if params.mep_images != path.shape[0]:
            path = resample_path(potential, path, params.mep_images)
        path_e = _no_nan(potential.energy_batch(path))
        energy, g = potential.energy_gradient(saddle)
        energy = float(_no_nan(np.array([energy]))[0])
        gmax = float(_no_nan(np.array([free_grad_max(potential, g)]))[0])
        timings["total_s"] = time.perf_counter() - t0
        return ClimbResult(
            status=status, message=message, seed=-1 if seed_int is None else seed_int, method=params.method,
            saddle=saddle, energy=energy, grad_max=gmax,
            path=path, path_energies=path_e,
            unstable_mode=np.zeros(potential.ndof) if mode is None else mode,
            n_cuts=string.n_cuts + earlier[2], steps=string.steps + earlier[0] + extra_steps + refine_iter,
            grad_calls=string.grad_calls + earlier[1] + extra_calls + refine_calls + (0 if link_counted else link_calls),
            wall_s=time.perf_counter() - t0,
            n_negative=-1 if ver is None else ver.n_negative, n_zero=-1 if ver is None else ver.n_zero,
            eigenvalues=np.empty(0) if ver is None else ver.eigenvalues[:6].copy(),
            linked=linked, link_distance=link_distance, refine_steps=refine_iter, climb_steps=steps_climb,
            link_grad_calls=link_calls, timings=dict(timings), known_saddle=known_index,
            ln_prod_eig=None if ver is None else ver.ln_prod_eig, unstable_eig=None if ver is None else ver.unstable_eig,
            unlinked_saddle=None if first is None else first[0].copy(),
        )

    if code in _CODE_STATUS:
        status, message = _CODE_STATUS[code]
        if code == loops.CODE_MAX_STEPS and params.method == "fast" and params.fast_max_steps < params.n_step_max:
            message = (f"the fast climb's step budget (fast_max_steps = {params.fast_max_steps}, below n_step_max) "
                       "ran out before the "
                       "string stopped moving: it creeps along flat or marginal directions")
        return result(status, f"{message} (after {string.steps} steps)")
    if check is None:  # paper: verify and link-check the string's stopping point
        t1 = time.perf_counter()
        check = check_saddle(potential, saddle, x_min, params)
        timings["link_s"] = time.perf_counter() - t1
        timings["integrate_s"] = t1 - t0
    message = check.message
    if first is not None:
        message = (f"{message}; bridged: the first saddle (E = {float(potential.energy(first[0])):.7g}) descended "
                   f"towards the origin into a minimum {first[1].distance:.3g} from x_min, and a string from x_min "
                   f"{aimed} found this one")
    # fast: _fast_climb has counted a failed check's descents in refine_calls already
    counted = params.method == "fast" and check.status != Status.CONVERGED
    return result(check.status, message, linked=check.linked, link_distance=check.distance, ver=check.ver,
                  mode=check.mode, link_calls=check.grad_calls, known_index=check.known, link_counted=counted)


def _bridge_along(potential, X, x_min, params, e_cap: float, known):
    """The second bridge, when the one aimed at m' missed: the first image of the first string ``X`` (x_min
    first) whose steepest descent does not come back to x_min, found by bisection over the images (at most
    log2(n_images) descents), is where that string left x_min's basin, just past the ridge; a fast climb from
    x_min extended to that image climbs onto the ridge. Returns what :func:`_bridge` returns plus the basin tests'
    gradient calls: (result or None, calls)."""
    inside, outside, calls = 0, X.shape[0] - 1, 0
    while outside - inside > 1:
        mid = (inside + outside) // 2
        x, converged, _, c, _, _ = _descend_point(potential, X[mid].copy(), params)
        calls += c
        if converged and state_gap(potential, x, x_min) <= params.tol_min:
            inside = mid
        else:
            outside = mid
    return _bridge_climb(potential, x_min, X[outside], params, e_cap, known), calls


def _bridge_climb(potential, x_min, x_end, params, e_cap: float, known):
    """A bridge's fast climb from x_min on the straight initial string to ``x_end``: (string, code, saddle,
    refine_iterations, refine_calls, check, timings), or None when it ended without a verdict."""
    string, lam_max = _fast_string(potential, x_min, initial_string(potential, x_min, x_end, params.n_images),
                                   params, e_cap)
    timings = {}
    code, saddle, iters, calls, check = _fast_climb(potential, string, x_min, params, lam_max, timings, known)
    if check is None:
        return None
    return string, code, saddle, iters, calls, check, timings


def _fast_string(potential, x_min, X, params, e_cap: float) -> tuple[ClimbingString, float]:
    """The fast method's climbing string from the initial images ``X``, and lambda_max (the analytic Hessian's
    largest eigenvalue at its two ends), which sets the RKL stages and step caps."""
    paper_h = params.paper_step
    lam_max = max(_stiffness_at_minimum(potential, x_min), stiffness(potential, X[-1]))
    if not (np.isfinite(lam_max) and lam_max > 0):
        lam_max = 1.0 / paper_h
    return ClimbingString(potential, X, params, max(FAST_STEP / lam_max, paper_h), e_cap), lam_max


# the last minimum's stiffness, (weak reference to the potential, x_min's bytes, value): every string of a minimum
# starts there (~70 us per string on paper24). One tuple, replaced whole: a thread never reads a torn entry.
_last_minimum_stiffness = (None, b"", 0.0)


def _stiffness_at_minimum(potential, x_min) -> float:
    """linalg.stiffness(potential, x_min), remembered for the last (potential, x_min) asked."""
    global _last_minimum_stiffness
    ref, key, value = _last_minimum_stiffness
    data = np.ascontiguousarray(x_min, dtype=np.float64).tobytes()
    if ref is None or ref() is not potential or key != data:
        value = stiffness(potential, x_min)
        _last_minimum_stiffness = (weakref.ref(potential), data, value)
    return value


def _bridge(potential, x_min, far_minimum, params, e_cap: float, known):
    """The climb after a ``not_linked`` saddle (params.bridge_unlinked): the saddle's descent towards the origin
    reached another minimum m', so the first string crossed the ridge between x_min's basin and m''s without an
    energy maximum on its images. One more fast climb from x_min, extended dist_ext (or the whole way, if m' is
    nearer) towards m', climbs onto that ridge: the saddle there borders x_min's basin. Rattler DOF of x_min are
    left out of the direction, as in :func:`extension_end`. Returns (string, code, saddle, refine_iterations,
    refine_calls, check, timings), or None when m' differs from x_min only on rattlers. A bridge is never
    bridged again: with :func:`_bridge_along`, two extra climbs at most."""
    step = potential.displacement(far_minimum, x_min)
    step[~(potential.free_mask & ~np.repeat(rattler_mask(potential, x_min), potential.dim))] = 0.0
    length = float(np.linalg.norm(step))
    if not length > 0.0:
        return None
    return _bridge_climb(potential, x_min, x_min + step * min(1.0, params.dist_ext / length), params, e_cap, known)


def _unjammed_start(potential, x_min) -> str:
    """Soft disks with (numerically) no overlap at the start: a flat zero-energy region, no basin to climb out
    of (the string would wander for n_step_max steps). '' otherwise."""
    scale = unjammed_energy_scale(potential)
    if scale is None:
        return ""
    energy = float(potential.energy(x_min))
    if energy <= UNJAMMED_ENERGY * scale:
        return (f"the start has energy {energy:.3g} (no overlapping pairs to speak of): unjammed packing, no basin "
                "and no saddle to climb to")
    return ""


def _start_refused(potential, x_min, params, seed_int, status, message, wall_s) -> ClimbResult:
    m = params.mep_images
    energy = float(potential.energy(x_min))
    return ClimbResult(
        status=status, message=message, seed=-1 if seed_int is None else seed_int, method=params.method,
        saddle=x_min.copy(), energy=energy, grad_max=float(free_grad_max(potential, potential.gradient(x_min))),
        path=np.repeat(x_min[None, :], m, axis=0), path_energies=np.full(m, energy),
        unstable_mode=np.zeros(potential.ndof), n_cuts=0, steps=0, grad_calls=1, wall_s=wall_s,
        n_negative=-1, n_zero=-1, eigenvalues=np.empty(0), linked=False, link_distance=float("inf"))


@dataclass(frozen=True)
class SaddleCheck:
    status: str
    message: str
    ver: object = None
    mode: np.ndarray | None = None
    linked: bool = False
    distance: float = float("nan")
    grad_calls: int = 0
    known: int = -1  # status known_saddle: index into the known saddles
    far_minimum: np.ndarray | None = None  # not_linked: the minimum the descent towards the origin reached


def _known_saddles(potential, known_saddles) -> list[tuple[np.ndarray, float, np.ndarray]]:
    """The caller's known saddles as checked (coords, energy, rattler mask); an error names the bad entry."""
    out = []
    for i, item in enumerate(known_saddles or ()):
        try:
            coords, energy, *mask = item
            energy = float(energy)
            if len(mask) > 1:
                raise ValueError
        except (TypeError, ValueError):
            raise HydraInputError(f"known_saddles[{i}] must be a (coords, energy) pair or a (coords, energy, "
                                  f"rattler_mask) triple, got {item!r:.80}") from None
        if not np.isfinite(energy):
            raise HydraInputError(f"known_saddles[{i}]: energy must be finite, got {energy!r}")
        coords = check_positions(potential, coords, f"known_saddles[{i}]")
        if mask:
            rattlers = np.asarray(mask[0], dtype=bool).reshape(-1)
            if rattlers.size != potential.n_particles:
                raise HydraInputError(f"known_saddles[{i}]: rattler_mask must have {potential.n_particles} "
                                      f"entries (one per particle), got {rattlers.size}")
        else:
            rattlers = rattler_mask(potential, coords)
        out.append((coords, energy, rattlers))
    return out


def match_known_saddle(potential, x, known, tol_sad: float) -> int:
    """Index of the known saddle that the refined point ``x`` is, or -1.

    The match is the identity rule of the store's dedup (``identity.identity_verdict``, ``fast``: the state
    distance within ``tol_sad``, the energies within both points' accuracy, the contact networks not clearly
    different), so a climb stops early only into a saddle the store would call the same state. The caller
    checks only a converged refinement (|grad V| <= refine_tol), so a string merely passing near a known saddle
    does not stop. The softest curvature at ``x`` is measured only when a known saddle lies within ``tol_sad``;
    a known saddle's own is not (a copy shares it: identity.pair_curvatures)."""
    if not known:
        return -1
    point = CriticalPoint(np.asarray(x, dtype=np.float64), float(potential.energy(x)), measure=True)
    rattlers = point.rattler_mask(potential)
    for i, (coords, energy, known_rattlers) in enumerate(known):
        d = float(state_distance(potential, x, coords, exclude=rattlers | known_rattlers))
        if d > tol_sad:
            continue  # (before the known saddle's gradient is computed)
        grad_max = free_grad_max(potential, potential.gradient(coords))
        other = CriticalPoint(coords, energy, grad_max=grad_max, rattlers=known_rattlers)
        if same_state(potential, point, other, tol_sad, strict=True, distance=d):
            return i
    return -1


# A descent whose energy is this far below x_min's cannot end in x_min: the flow accepts a step only if it raises
# the energy by at most loops.FLOW_RISE_REL |E| (rounding), so over all its steps by n_steps * FLOW_RISE_REL |E|.
# In units of the energy's own terms (n_particles * epsilon, of which the rounding of one energy is ~64 u), at
# least this fraction:
LINK_FLOOR_REL = 1e-9


def _link_floor(potential, x_min, params) -> float:
    """The energy below which a fast descent cannot reach x_min (LINK_FLOOR_REL)."""
    energy = float(potential.energy(x_min))
    unit = max(abs(energy), potential.n_particles * float(potential.energy_scale))
    steps = params.n_step_max * max(1, params.n_images)  # _descend_point's bound on flow steps
    return energy - max(LINK_FLOOR_REL, steps * loops.FLOW_RISE_REL) * unit


def check_saddle(potential, saddle, x_min, params) -> SaddleCheck:
    """Index 1 at the saddle, then the link: the steepest descent from the saddle on one side of its unstable mode
    must come back to x_min within tol_min (rattlers excluded). The origin side (the mode pointing towards x_min)
    is tried first; when it ends elsewhere, the other side too: a steepest-descent path can leave a saddle away
    from x_min and curve back into its basin (disks N = 64, phi 0.9, string 2: the straight line from x_min picks
    the side that descends into a minimum 0.24 away). The mode returned points away from the side that linked.
    That other descent stops once its energy is below x_min's (:func:`_link_floor`): it can no longer link (disks
    N = 4096, phi 0.86, string 1: it ran on for 14 s to a minimum 0.0044 below; now 1.2 s)."""
    ver = verify(potential, saddle, 1)
    if not ver.ok:
        return SaddleCheck(ver.status if ver.status != Status.NOT_CONVERGED else Status.INDEX_NOT_ONE,
                           f"stopping point: {ver.message}", ver)
    if params.method == "paper":
        failed = _stationarity(potential, saddle, ver, params)
        if failed is not None:
            return failed
    mode = ver.lowest_mode.copy()
    if float(mode @ potential.displacement(saddle, x_min)) < 0.0:
        mode = -mode
    back = descend_along(potential, saddle, -mode, params, lam_max=ver.eigenvalues[-1], keep_path=False)
    calls = back.grad_calls
    dist = state_gap(potential, back.minimum, x_min) if back.status == Status.CONVERGED else float("inf")
    if dist <= params.tol_min:
        return SaddleCheck(Status.CONVERGED, f"index-1 saddle linked to x_min ({ver.message})", ver, mode, True, dist,
                           calls)
    other = descend_along(potential, saddle, mode, params, lam_max=ver.eigenvalues[-1], keep_path=False,
                          energy_floor=_link_floor(potential, x_min, params))
    calls += other.grad_calls
    if other.status == Status.CONVERGED:
        other_dist = state_gap(potential, other.minimum, x_min)
        if other_dist <= params.tol_min:
            return SaddleCheck(Status.CONVERGED, f"index-1 saddle linked to x_min on the side away from it "
                               f"({ver.message})", ver, -mode, True, other_dist, calls)
    if back.status != Status.CONVERGED:
        return SaddleCheck(Status.NOT_LINKED, f"descent towards the origin did not reach a minimum: {back.message}",
                           ver, mode, grad_calls=calls)
    return SaddleCheck(Status.NOT_LINKED, f"descent towards the origin reached a minimum {dist:.3g} from x_min "
                       f"(tol_min {params.tol_min:g}), the other side not x_min either", ver, mode, False, dist, calls,
                       far_minimum=back.minimum)


def _kick_off_ridges(potential, string: ClimbingString, tau) -> int:
    """Step the climbing image downhill off every negative Hessian mode but the one most along the string's
    tangent ``tau`` (descent.step_off_negative_mode, a tenth of an image spacing or less), and refresh the
    string's energies and gradients. Returns the gradient calls spent."""
    x = string.X[-1].copy()
    try:
        lam, V = negative_modes(potential, x)
    except SpectralError:
        # Lanczos missed modes the inertia counts (disks N = 4096, phi = 0.86: 23 of 27 found): no kick; the
        # climb goes on with a tighter hand-off, as after any failed refinement
        return 0
    if lam.size < 2:
        return 0
    free = potential.free_index
    along = int(np.argmax(np.abs(V.T @ tau[free])))
    calls = 0
    for k in range(lam.size):
        if k == along:
            continue
        mode = np.zeros(potential.ndof)
        mode[free] = V[:, k]
        point, c = step_off_negative_mode(potential, x, mode, string.params)
        calls += c
        if point is not None:
            x = point
    string.X[-1] = x
    string.E, string.G = potential.energy_gradient_batch(string.X)
    return calls + string.X.shape[0]


def _fast_climb(potential, string: ClimbingString, x_min, params, lam_max, timings, known=()):
    """Climb with guarded hand-offs to P-RFO. A hand-off is accepted when the refined point is within
    handoff_radius * dist_ext of the climbing image, has index 1 and is linked to x_min; otherwise the climb
    resumes with a 10x tighter threshold. A string that creeps (creep_handoff_steps steps since its last hand-off,
    or out of step budget, with no verdict yet) is refined from its climbing image within creep_rescue_radius
    dist_ext; a saddle verified there (linked or not: the bridge takes a not_linked one up) is the climb's
    verdict, else the climb goes on. Returns (code, saddle, refine_iterations, refine_calls, SaddleCheck)."""
    gtol = params.handoff_rel * lam_max * params.dist_ext
    iters = calls = 0
    radius = params.handoff_radius * params.dist_ext
    h_cap = params.h_cap_stiff / lam_max
    stop_time = params.stop_time_stiff / lam_max
    refine_gtol = gradient_tolerance(potential, params)
    # the stall rule reads a shrinking trust radius as a refinement stuck next to a higher-index point. Where the
    # contact curvature diverges (alpha < 2) a step that crosses a contact edge shrinks it too, and converging
    # refinements dip below the rule's threshold and recover (alpha = 1.5, disks N = 64, string 1: stopped at
    # 1e-3 of its start, it converged onto paper's saddle in 24 iterations without the rule)
    stall_trust = (params.refine_stall_trust or None) if potential.bounded_curvature else None
    failure = None
    unconverged = []  # why each hand-off's refinement did not converge, in order (for the verdict's message)
    rescue_points = []  # (start, tangent, hand-off number) of the hand-offs whose refinement ran and failed
    sparse_path = use_sparse(potential)
    budget = min(params.n_step_max, params.fast_max_steps)
    move = params.move_cap * params.dist_ext / (params.n_images - 1)  # RKL: the largest image move per step
    for key in ("integrate_s", "refine_s", "link_s"):
        timings[key] = 0.0

    def refine(start, tangent, max_distance):
        """refine_saddle from ``start`` with the hand-off's settings, its work counted."""
        nonlocal iters, calls
        ref = refine_saddle(potential, start, tangent, refine_gtol, trust=params.refine_trust * params.dist_ext,
                            max_trust=params.refine_max_trust * params.dist_ext, max_distance=max_distance,
                            max_iter=params.refine_max_iter, max_negative=params.handoff_max_negative,
                            stall_trust=stall_trust, relax_rattlers=params.refine_relax_rattlers)
        iters += ref.iterations
        calls += ref.grad_calls
        if sparse_path:
            release_heap()
        return ref

    def refine_from_climbing_image(max_distance):
        """Refine from the climbing image within ``max_distance`` of it: (start, tangent, Refinement, check),
        check None unless the refinement converged, then known_saddle or check_saddle's verdict (the gradient
        calls of a verdict other than converged are counted here, a converged one's by the caller)."""
        t1 = time.perf_counter()
        start = string.X[-1].copy()
        tau = potential.displacement(string.X[-1], string.X[-2])
        ref = refine(start, tau, max_distance)
        timings["refine_s"] += time.perf_counter() - t1
        if not ref.converged:
            return start, tau, ref, None
        return start, tau, ref, verdict(ref)

    def verdict(ref):
        """known_saddle or check_saddle's verdict on a converged refinement (the gradient calls of a verdict other
        than converged are counted here, a converged one's by the caller)."""
        nonlocal calls
        t2 = time.perf_counter()
        hit = match_known_saddle(potential, ref.x, known, params.tol_sad)
        if hit >= 0:
            return SaddleCheck(Status.KNOWN_SADDLE, f"stopped after the refinement: known saddle {hit}", known=hit)
        check = check_saddle(potential, ref.x, x_min, params)
        timings["link_s"] += time.perf_counter() - t2
        if check.status != Status.CONVERGED:
            calls += check.grad_calls
        return check

    def relax_from(start, tau):
        """The tangent-space rescue (refine.relax_to_saddle, within tangent_rescue_radius of ``start``, then
        refine_saddle within handoff_radius): (Refinement, check or None)."""
        nonlocal iters, calls
        t1 = time.perf_counter()
        rel = relax_to_saddle(potential, start, tau, step=params.refine_trust * params.dist_ext,
                              max_distance=params.tangent_rescue_radius * params.dist_ext)
        iters += rel.iterations
        calls += rel.grad_calls
        if sparse_path:
            release_heap()
        ref = refine(rel.x, rel.mode, radius) if rel.converged else rel
        timings["refine_s"] += time.perf_counter() - t1
        return ref, (verdict(ref) if ref.converged else None)

    tangent_tried = 0  # how many rescue points there were when the tangent-space rescue last ran

    def tangent_rescue():
        """After hand-offs that all failed (the string stopped, ran out of attempts or of step budget, or crept on
        past a failed creep rescue): relax in the space orthogonal to the unstable mode from the failed hand-off
        point closest to stationary (refine.relax_to_saddle; disks N = 4096, phi 0.86). The climb's result when
        it verifies a saddle (linked or not: the bridge takes a not_linked one up), else None, its failure noted
        in ``unconverged``. Runs again only once a hand-off has failed since: from the same points it would start
        from the same one and fail the same way."""
        nonlocal calls, tangent_tried
        if len(rescue_points) <= tangent_tried or params.tangent_rescue_radius <= 0:
            return None
        tangent_tried = len(rescue_points)
        gmax = [free_grad_max(potential, potential.gradient(p[0])) for p in rescue_points]
        calls += len(gmax)
        start, tau, number = rescue_points[int(np.argmin(gmax))]
        ref, found = relax_from(start, tau)
        if found is not None and found.status in (*BRIDGED, Status.NOT_LINKED):
            return loops.CODE_CONVERGED, ref.x, iters, calls, dataclasses.replace(found, message=(
                f"{found.message}; the saddle of a tangent-space relaxation (tangent_rescue_radius = "
                f"{params.tangent_rescue_radius:g} dist_ext) from hand-off {number} of {len(unconverged)}, "
                f"whose refinements did not converge"))
        unconverged.append(f"tangent-space relaxation from hand-off {number}: "
                           + (ref.message if found is None else f"{found.status.value}: {found.message}"))
        return None

    for attempt in range(params.handoff_attempts + 1):
        final = attempt == params.handoff_attempts
        # a hand-off has verified a saddle that does not link: from there the string would only creep on, so that
        # verdict is the climb's and the bridge takes it up (alpha = 1.5, disks N = 64, string 6: 3170 steps of
        # 5000 spent creeping, then not_converged). The last attempt (no hand-off: the string runs until it stops)
        # is skipped, and an attempt that runs out of budget hands the verdict back.
        settled = failure is not None and failure[1].status == Status.NOT_LINKED
        if final and settled:
            break
        while True:
            # in chunks of creep_handoff_steps: a string still climbing after that many steps since its last
            # hand-off creeps, and the refinement from its climbing image (within creep_rescue_radius) is tried
            # (a chunk starts the RKL step control afresh, as every attempt does)
            limit = budget if settled or not params.creep_handoff_steps else min(
                budget, string.steps + params.creep_handoff_steps)
            t0 = time.perf_counter()
            if params.fast_integrator in ("rkl", "rkl2"):
                code = string.run_rkl(limit, lam_max, move, h_cap, handoff_gtol=0.0 if final else gtol,
                                      stop_time=stop_time, order=2 if params.fast_integrator == "rkl2" else 1)
            else:
                code = string.run(limit, handoff_gtol=0.0 if final else gtol)
            timings["integrate_s"] += time.perf_counter() - t0
            if code != loops.CODE_MAX_STEPS or settled:
                break
            if params.creep_rescue_radius > 0:
                _, _, ref, check = refine_from_climbing_image(params.creep_rescue_radius * params.dist_ext)
                if check is not None and check.status in (*BRIDGED, Status.NOT_LINKED):
                    return loops.CODE_CONVERGED, ref.x, iters, calls, dataclasses.replace(check, message=(
                        f"the string crept for {string.steps} steps; a refinement from its climbing image "
                        f"(creep_rescue_radius = {params.creep_rescue_radius:g} dist_ext): {check.message}"))
                # the refinement where it creeps failed too: the flow is not bringing the string to its saddle, and
                # the tangent-space rescue from the failed hand-offs costs less than creeping on (disks N = 4096,
                # phi 0.9, string_seed(1, 8): 1000 steps 6-18 s; after 4253 more steps the rescue from the same
                # points converged in 1.7 s)
                rescued = tangent_rescue()
                if rescued is not None:
                    return rescued
            if string.steps >= budget:
                break
        if code not in (loops.CODE_HANDOFF, loops.CODE_CONVERGED):
            if settled:
                break
            rescued = tangent_rescue() if code == loops.CODE_MAX_STEPS else None
            if rescued is not None:
                return rescued
            return code, string.X[-1].copy(), iters, calls, None
        start, tau, ref, check = refine_from_climbing_image(radius)
        if check is not None and check.status in BRIDGED:
            return loops.CODE_CONVERGED, ref.x, iters, calls, check  # the caller counts check.grad_calls
        if ref.converged:
            repeated = failure is not None and failure[1].ver is not None and state_gap(
                potential, failure[0], ref.x) <= params.tol_sad
            failure = (ref.x, check)
            if repeated and check.status == Status.NOT_LINKED:
                break  # the string keeps handing off into the same verified saddle: its verdict is final
        else:
            unconverged.append(ref.message)
            if ref.stop != Stop.MAX_NEGATIVE:
                rescue_points.append((start, tau, len(unconverged)))
            if failure is None or failure[1].status == Status.LEFT_BASIN:
                status = Status.LEFT_BASIN if ref.stop == Stop.MAX_DISTANCE else Status.NOT_CONVERGED
                message = (f"refined saddle moved beyond {params.handoff_radius:g} dist_ext from the climbing image"
                           if status == Status.LEFT_BASIN else f"saddle refinement: {ref.message}")
                failure = (start, SaddleCheck(status, message))
            elif failure[1].status == Status.NOT_LINKED and state_gap(potential, failure[0], start) <= params.tol_sad:
                # the climbing image is closing in on the verified, unlinked saddle of an earlier hand-off, where
                # the refinement can no longer converge (spheres 64: such strings ran on to fast_max_steps)
                break
            if ref.stop == Stop.MAX_NEGATIVE and params.handoff_kick and not final:
                kick_calls = _kick_off_ridges(potential, string, tau)
                calls += kick_calls
                if kick_calls:
                    gtol *= 0.1
                    continue  # the kicked string moves again, even if it had stopped
        if code == loops.CODE_CONVERGED:
            break  # the string itself has stopped moving: no closer hand-off point will come
        gtol *= 0.1
    saddle, check = failure
    if check.status in (Status.LEFT_BASIN, Status.NOT_CONVERGED):
        rescued = tangent_rescue()
        if rescued is not None:
            return rescued
    if len(unconverged) > 1 and check.status in (Status.LEFT_BASIN, Status.NOT_CONVERGED):
        # the verdict names the first hand-off that failed; the later ones may have failed otherwise (disks
        # N = 4096, phi 0.86: first too many negative modes, then three refinements that walked away)
        check = dataclasses.replace(check, message=(
            f"{check.message}; {len(unconverged)} hand-offs, no refinement converged, the last: {unconverged[-1]}"))
    return loops.CODE_CONVERGED, saddle, iters, calls, check

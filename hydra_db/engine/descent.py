"""Descents: to a local minimum from any start (``descend``) and from a saddle along its unstable mode
(``descend_from_saddle``), which gives the second half of the MEP.

``paper`` follows the authors' code: explicit Euler on ``paper_grad_scale * grad V`` with ``dt`` (a string
with the saddle fixed for the descent from a saddle), stopped by ``tol_diff``. ``fast`` follows the same
steepest-descent flow compiled end to end with RKL1 (stages set by lambda_max of the analytic Hessian, time
step by a move cap; a step that would raise the energy is retried with lambda_max doubled) until the gradient
is small enough that the basin is decided, then Newton steps on the Hessian to ``refine_tol``.
"""

from __future__ import annotations

import time

import numpy as np

from ..errors import HydraInputError
from ..potentials.softdisks import SoftDisks
from ..potentials.softdisks import check_positions as check_configuration
from . import loops
from .adapter import kernel_of, period_of
from .linalg import stiffness
from .refine import refine_minimum
from .results import DescentResult, MinimizeResult, Status
from .scales import force_scale, gradient_tolerance, paper_descent_gradient_tolerance
from .strings import INTERP_CODES, INTERP_LINEAR, reinterpolate
from .verification import free_grad_max, verify

# Soft repulsive disks have V >= 0 and flat zero-energy regions below jamming. A descent that ends with the
# energy per particle (in units of epsilon) below UNJAMMED_ENERGY and any zero Hessian mode, or below
# NEAR_UNJAMMED_ENERGY and any non-positive mode, is in such a region (or creeping into one: contacts
# with overlaps ~1e-6 whose tension terms give tiny negative curvature): there is no isolated minimum.
UNJAMMED_ENERGY = 1e-14
NEAR_UNJAMMED_ENERGY = 1e-10
# Fast descents hand the flow over to Newton once max |grad V| <= params.descent_handoff_rel * lambda_max *
# length_scale (a gradient: stiffness times length; 2.6e-3 on paper24, where lambda_max = 261 and the length unit
# is 0.229), and at most params.descent_handoff_force_rel force units (energy / length; 4.4e-3 on paper24):
# lambda_max of a random start's overlaps is orders above the basin's, and Newton far from a minimum only finds
# negative curvature, at the price of a factorisation and an eigensolve (N = 4096: a minute).
# ... and once it is at most PEAK_FRAC of the largest gradient met on the way (a descent from next to a saddle
# starts with a tiny gradient and must first fall off the saddle)
PEAK_FRAC = 0.1
# Fast descents integrate the flow with RKL1 (see loops.climb_rkl_loop): no step moves the point more than
# params.move_cap * dist_ext / (n_images - 1) (the climb's accuracy control), and no time step exceeds
# params.descent_h_cap_stiff / lambda_max (params.h_cap_stiff, the climb's, on surfaces whose curvature is unbounded:
# Potential.bounded_curvature).
# Flow + Newton rounds of a fast descent. A round ends when Newton meets negative curvature (the flow slowed down
# next to a saddle of the landscape: high-dimensional descents pass close to many); the next round starts with
# a step off along the negative mode, downhill, so at most this many saddles are passed.
DESCENT_ROUNDS = 8
FLOW_CHUNK = 256  # flow steps between two measurements of the stiffness
# Points kept along a descent trajectory before re-sampling it to mep_images images.
PATH_BUFFER = 4096
# A recorded fast descent keeps at most this many points (or 4 per MEP image, if more) between flow chunks: past
# it, every other point is dropped and the recording spacing doubled, so what a descent holds is bounded by the
# cap, not by the length of its path. Disks N = 4096, phi 0.86, string 5: its descent to the next minimum held
# ~300 points (20 MB), and joining them for the re-sampling was the string's peak RSS (306 MB against 252 MB
# for the rest of it). The MEP's images move by a fraction of the points' spacing; the descent itself does not
# change (recording only writes the path).
TRAJECTORY_CAP = 128


def check_positions(potential, x, name: str = "x") -> np.ndarray:
    """Flat float64 copy of x (ndof,), or HydraInputError naming ``name``."""
    try:
        arr = np.array(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise HydraInputError(f"{name} must be an array of {potential.ndof} numbers") from None
    if arr.size != potential.ndof:
        raise HydraInputError(f"{name} must have n_particles*dim = {potential.ndof} entries, got shape {arr.shape}")
    arr = arr.reshape(potential.ndof)
    if not np.all(np.isfinite(arr)):
        raise HydraInputError(f"{name} has NaN or infinite coordinates")
    if isinstance(potential, SoftDisks):
        try:  # coincident centres (no force direction), centres outside walls
            check_configuration(potential, arr)
        except HydraInputError as exc:
            raise HydraInputError(f"{name}: {exc}") from None
    return arr


def resample_path(potential, points: np.ndarray, n: int) -> np.ndarray:
    """n images equally spaced in minimum-image arclength along the polyline ``points`` (k, ndof)."""
    pts = np.ascontiguousarray(points, dtype=np.float64)
    out = np.empty((n, pts.shape[1]))
    if pts.shape[0] == 1:
        out[:] = pts[0]
        return out
    reinterpolate(pts, pts.shape[0], n, period_of(potential), INTERP_LINEAR, out)
    return out


def _flow(potential, x, h, gtol, tol_move, n_step_max, record_ds, peak_frac=1.0, lam_max=0.0, move_cap=0.0,
          peak=None, transient_steps=0):
    """loops.flow_loop on x in place; ``peak``: a (1,) array carrying the largest gradient across calls."""
    fn, args = kernel_of(potential)
    # rows: the start, one per step at most, the end (only the two ends when nothing is recorded); a buffer of
    # PATH_BUFFER rows per call was kept alive by the trajectory's views, ~17 MB per chunk at N = 4096
    rows = min(PATH_BUFFER, n_step_max + 2) if record_ds > 0.0 else 2
    path = np.empty((rows, potential.ndof))
    state = np.zeros(1, dtype=loops.FLOW_STATE)
    if peak is not None:
        state[0]["peak"] = peak[0]
    controls = loops.flow_controls(h, lam_max, move_cap, gtol, peak_frac, tol_move, record_ds, n_step_max,
                                   transient_steps)
    code = loops.compiled("flow", args)(fn, args, x, controls, path, state)
    if peak is not None:
        peak[0] = state[0]["peak"]
    return code, int(state[0]["steps"]), int(state[0]["grad_calls"]), path[: int(state[0]["n_path"])]


def unjammed_energy_scale(potential) -> float | None:
    """The energy that UNJAMMED_ENERGY and NEAR_UNJAMMED_ENERGY are relative to (n_particles * epsilon) for
    soft disks, the only potentials with flat zero-energy regions; None for the others."""
    if getattr(potential, "kind", "") != "soft_disks":
        return None
    return potential.n_particles * float(getattr(potential, "epsilon", 1.0))


def unjammed_reason(potential, energy: float, ver) -> str:
    """Why a descent's end point is an unjammed (flat, zero-energy) soft-disk packing; '' when it is not."""
    scale = unjammed_energy_scale(potential)
    if scale is None:
        return ""
    flat = ver.n_zero + ver.n_negative
    if (energy <= UNJAMMED_ENERGY * scale and ver.n_zero > 0) or (energy <= NEAR_UNJAMMED_ENERGY * scale and flat > 0):
        return (f"energy {energy:.3g} (~0 for {potential.n_particles} particles) with {ver.n_zero} zero and "
                f"{ver.n_negative} tiny negative Hessian modes: unjammed packing, no isolated minimum")
    return ""


def _minimum_status(potential, energy, ver, converged: bool, what: str):
    if ver.status == Status.RUNAWAY:
        return Status.RUNAWAY, ver.message
    reason = unjammed_reason(potential, energy, ver)
    if reason:
        return Status.UNJAMMED, reason
    if ver.n_negative > 0:
        return Status.NOT_MINIMUM, f"{what} stopped at a point with {ver.n_negative} negative Hessian modes"
    if ver.status != Status.CONVERGED:  # e.g. zero modes that rattlers and translations do not explain
        return ver.status, f"{what} stopped at a point that is not an isolated minimum: {ver.message}"
    if not converged:
        return Status.NOT_CONVERGED, f"{what} did not converge (max |grad V| = {ver.grad_max:.3g})"
    return Status.CONVERGED, f"minimum, {ver.message}"


def _every_other_point(points: np.ndarray) -> np.ndarray:
    """points[::2], the last point kept as well: a recorded path at twice its spacing, both ends unchanged (for an
    odd count points[:-1:2] stops just before the last point, so this is points[::2] then)."""
    return np.concatenate([points[:-1:2], points[-1:]])


def _descend_point(potential, x, params, record_ds=0.0, lam_max=None, energy_floor=None, from_saddle=False):
    """Core of both descents from a single point: returns (x, converged, steps, grad_calls, trajectory, code), the
    trajectory as a list of (k, ndof) pieces in order (joined once, by the caller that keeps it: at N = 4096 a
    recorded descent near jamming holds tens of MB, and each join is a copy).
    ``lam_max``: the largest Hessian eigenvalue near x if the caller knows it (else computed here). A start
    whose gradient is already within the refinement tolerance returns at once (the caller verifies it).
    ``energy_floor`` (fast only): stop with CODE_BELOW_FLOOR once the energy is below it, checked after every
    flow chunk. Accepted flow steps never raise the energy, so a descent below the floor cannot end in a minimum
    above it. ``from_saddle``: x lies next to a saddle (a step off it). Then every round (each starts next to a
    saddle: the first, or a step off the negative mode Newton met) leaves its first flow step out of its peak
    gradient. ``descend``, from an arbitrary start, counts every step."""
    n_step_max = params.n_step_max * max(1, params.n_images)
    if params.method == "paper":
        h = params.paper_step
        code, steps, calls, traj = _flow(potential, x, h, paper_descent_gradient_tolerance(params), 0.0,
                                         n_step_max, record_ds)
        return x, code == loops.CODE_CONVERGED, steps, calls, [traj], code
    tol = gradient_tolerance(potential, params)
    move_cap = params.move_cap * params.dist_ext / (params.n_images - 1)
    steps = calls = 0
    trajs = []
    code = loops.CODE_MAX_STEPS
    if free_grad_max(potential, potential.gradient(x)) <= tol:
        return x, True, 0, 1, [x[None, :].copy()], loops.CODE_CONVERGED
    tighten = 1.0
    trajectory_cap = max(TRAJECTORY_CAP, 4 * params.mep_images)
    # long descent steps only where the stiffness measured here bounds the curvature a step away (alpha >= 2)
    h_cap_stiff = params.descent_h_cap_stiff if potential.bounded_curvature else params.h_cap_stiff
    for _ in range(DESCENT_ROUNDS):
        peak = np.zeros(1)  # one peak per round: a round starts where the last one met a saddle
        transient = from_saddle  # the round's first flow step is left out of its peak
        # the flow runs in chunks of FLOW_CHUNK steps, each with the stiffness of where it is now: a random
        # start's overlaps are far stiffer than the basin it falls into and would otherwise set the RKL stages,
        # the step cap and the hand-off for the whole descent
        while True:
            if lam_max is None:
                lam_max = stiffness(potential, x)
            if not (np.isfinite(lam_max) and lam_max > 0.0):  # no curvature here (flat): the system's unit
                lam_max = force_scale(potential) / potential.length_scale
            gtol = tighten * min(params.descent_handoff_rel * lam_max * potential.length_scale,
                                 params.descent_handoff_force_rel * force_scale(potential))
            # next to a saddle, the gradient where the step-off lands is mostly a stiff transient that one flow
            # step relaxes (disks N = 4096, phi 0.86: 65x). As the round's peak it let the flow hand over at once,
            # and Newton met the saddle's own negative curvature: three rounds lost, the hand-off tightened 1e6x,
            # and the flow ran on to refine_tol (twice the steps). So the round's first step is left out
            chunk = min(FLOW_CHUNK, n_step_max - steps)
            code, s, c, traj = _flow(potential, x, h_cap_stiff / lam_max, max(gtol, tol), 0.0, chunk, record_ds,
                                     peak_frac=PEAK_FRAC, lam_max=lam_max, move_cap=move_cap, peak=peak,
                                     transient_steps=int(transient))
            transient = False
            lam_max = None
            steps += s
            calls += c
            trajs.append(traj)
            if record_ds > 0.0 and sum(piece.shape[0] for piece in trajs) > trajectory_cap:
                trajs, record_ds = [_every_other_point(np.concatenate(trajs))], 2.0 * record_ds
            if energy_floor is not None and code != loops.CODE_RUNAWAY and potential.energy(x) < energy_floor:
                return x, False, steps, calls, trajs, loops.CODE_BELOW_FLOOR
            if code != loops.CODE_MAX_STEPS or steps >= n_step_max:
                break
        if code == loops.CODE_RUNAWAY:
            return x, False, steps, calls, trajs, code
        ref = refine_minimum(potential, x, tol, trust=params.refine_max_trust * params.dist_ext,
                             relax_rattlers=params.refine_relax_rattlers)
        calls += ref.grad_calls
        steps += ref.iterations
        if ref.converged:
            x[:] = ref.x
            trajs.append(ref.x[None, :])
            return x, True, steps, calls, trajs, loops.CODE_CONVERGED
        if code == loops.CODE_MAX_STEPS or steps >= n_step_max:
            break
        # Newton met negative curvature or stalled: follow the flow closer to the minimum this time; next to a
        # saddle of the landscape (negative curvature), leave it downhill along its negative mode first
        tighten *= 1e-2
        if ref.mode is not None:
            kicked, c = step_off_negative_mode(potential, ref.x, ref.mode, params)
            calls += c
            if kicked is None:
                break
            x[:] = kicked
            trajs.append(kicked[None, :])
    return x, False, steps, calls, trajs, code


def _downhill_step(potential, x, direction, energy: float, delta: float, halvings: int = 30):
    """x + (delta / 2^k) direction for the first k < ``halvings`` whose energy is below ``energy``: a step that
    stays in the quadratic region of the stationary point x. Returns (point, energy evaluations, found); when
    none is lower, the last (shortest) trial with found False."""
    for k in range(halvings):
        trial = x + delta * direction
        if potential.energy(trial) < energy:
            return trial, k + 1, True
        delta *= 0.5
    return trial, halvings, False


def step_off_negative_mode(potential, x, mode, params):
    """A point below x along the negative Hessian ``mode`` at x, on the side where the energy falls first, or
    None; (point, grad_calls). The step starts at a tenth of the string spacing (_downhill_step)."""
    direction = np.asarray(mode, dtype=np.float64).copy()
    direction[~potential.free_mask] = 0.0
    norm = float(np.linalg.norm(direction))
    if not norm > 0.0:
        return None, 0
    direction /= norm
    e0, g = potential.energy_gradient(x)
    if float(g @ direction) > 0.0:
        direction = -direction
    point, evaluations, found = _downhill_step(potential, x, direction, e0,
                                               0.1 * params.dist_ext / (params.n_images - 1))
    return (point if found else None), evaluations + 1


def descend(potential, x0, params) -> MinimizeResult:
    """Descend from x0 to a local minimum (``fast``: max |grad V| over free DOF <= params.refine_tol).

    Unjammed configurations (energy ~0 with zero Hessian modes) come back with status ``unjammed``."""
    params.validate()
    x = check_positions(potential, x0, "x0")
    t0 = time.perf_counter()
    x, converged, steps, calls, _, code = _descend_point(potential, x, params)
    energy, g = potential.energy_gradient(x)
    if code == loops.CODE_RUNAWAY or not np.isfinite(energy):
        return MinimizeResult(Status.RUNAWAY, "the descent met non-finite energies (last finite point kept)", x,
                              float("inf"), float("inf"), steps, calls, time.perf_counter() - t0)
    ver = verify(potential, x, 0)
    status, message = _minimum_status(potential, energy, ver, converged, "descent")
    return MinimizeResult(status, message, potential.wrap(x), float(energy), free_grad_max(potential, g), steps,
                          calls, time.perf_counter() - t0, ver)


def oriented_mode(potential, saddle, origin, mode=None) -> np.ndarray:
    """Unit unstable mode at the saddle (lowest Hessian eigenvector unless given), pointing AWAY from origin."""
    if mode is None:
        mode = verify(potential, saddle, 1).lowest_mode
    mode = np.asarray(mode, dtype=np.float64).copy()
    mode[~potential.free_mask] = 0.0
    mode /= np.linalg.norm(mode)
    if float(mode @ potential.displacement(saddle, origin)) < 0.0:
        mode = -mode
    return mode


def descend_along(potential, saddle, direction, params, step_off: float | None = None,
                  lam_max: float | None = None, keep_path: bool = True,
                  energy_floor: float | None = None) -> DescentResult:
    """Step off the saddle by ``step_off`` along the unit vector ``direction``, descend to the minimum, and keep the
    path as ``mep_images`` images (saddle first, minimum last) equally spaced in arclength.

    ``keep_path=False`` (``fast``; a link check, which needs only the minimum): the trajectory is not recorded and
    ``path`` holds the saddle and the minimum only. Recorded, a descent near jamming at N = 4096 (disks, phi 0.86)
    holds tens of MB of trajectory. ``energy_floor`` (``fast`` only): the descent gives up (status not_converged)
    once its energy is below the floor, where no minimum above it can be reached (_descend_point)."""
    t0 = time.perf_counter()
    saddle = np.asarray(saddle, dtype=np.float64)
    e_sad = potential.energy(saddle)
    delta = params.dist_ext / (params.n_images - 1) if step_off is None else step_off
    calls = 1
    if params.method == "paper":
        m = params.n_images
        X = saddle[None, :] + np.linspace(0.0, delta, m)[:, None] * direction[None, :]
        E = np.empty(m)
        G = np.empty_like(X)
        fn, args = kernel_of(potential)
        counters = np.zeros(3, dtype=np.int64)
        X = np.ascontiguousarray(X)
        code = loops.compiled("descent_string", args)(
            fn, args, X, E, G, period_of(potential), float(params.paper_step),
            paper_descent_gradient_tolerance(params), float(params.tol_diff), int(params.n_step_max),
            INTERP_CODES[params.interp],
            counters)
        steps, calls = int(counters[loops.STEPS]), calls + int(counters[loops.GRAD_CALLS])
        x_end = X[-1].copy()
        converged = code == loops.CODE_CONVERGED
        traj = X
    else:
        # stay in the saddle's quadratic region: a step that does not lower the energy is halved
        if step_off is None:
            delta = 0.1 * delta
        x_start, evaluations, _ = _downhill_step(potential, saddle, direction, e_sad, delta)
        calls += evaluations
        x_end = x_start.copy()
        record_ds = params.dist_ext / 200.0 if keep_path else 0.0
        x_end, converged, steps, c, traj, code = _descend_point(potential, x_end, params, record_ds=record_ds,
                                                                lam_max=lam_max, energy_floor=energy_floor,
                                                                from_saddle=True)
        calls += c
        traj = np.concatenate([saddle[None, :], *traj])
    wall = time.perf_counter() - t0
    if code == loops.CODE_BELOW_FLOOR:
        energy, g = potential.energy_gradient(x_end)
        return DescentResult(Status.NOT_CONVERGED, f"the descent fell below the energy floor {energy_floor:.10g} "
                             f"(E = {energy:.10g}): no minimum above it is reachable", x_end, float(energy),
                             free_grad_max(potential, g), np.stack([saddle, x_end]),
                             np.array([e_sad, energy]), steps, calls + 1, wall, -1, -1, np.empty(0))
    if code == loops.CODE_RUNAWAY:
        path = resample_path(potential, traj, params.mep_images)
        return DescentResult(Status.RUNAWAY, "the descent met non-finite energies (last finite point kept)", x_end,
                             float("inf"), float("inf"), path, np.full(path.shape[0], np.inf), steps, calls, wall, -1, -1,
                             np.empty(0))
    energy, g = potential.energy_gradient(x_end)
    ver = verify(potential, x_end, 0)
    status, message = _minimum_status(potential, energy, ver, converged, "descent from the saddle")
    if keep_path or params.method == "paper":
        path = resample_path(potential, traj, params.mep_images)
    else:
        path = np.stack([saddle, x_end])
    path[-1] = x_end
    path_e = potential.energy_batch(path)
    return DescentResult(status, message, x_end, float(energy), free_grad_max(potential, g), path, path_e, steps, calls,
                         time.perf_counter() - t0, ver.n_negative, ver.n_zero, ver.eigenvalues[:6].copy(),
                         ver.ln_prod_eig)


def descend_from_saddle(potential, saddle, origin, params, unstable_mode=None) -> DescentResult:
    """Step off ``saddle`` along its unstable eigenvector AWAY from ``origin`` and descend to the next minimum."""
    params.validate()
    saddle = check_positions(potential, saddle, "saddle")
    origin = check_positions(potential, origin, "origin")
    direction = oriented_mode(potential, saddle, origin, unstable_mode)
    return descend_along(potential, saddle, direction, params)

"""Compiled loops that call the potential's numba kernel ``fn(X, E, G, args)`` end to end.

Numba cannot cache a function that takes a *dispatcher* argument (its type is keyed by the dispatcher's
address), which cost 2-3 s of compilation per loop and process. So the loops are compiled with an explicit
signature in which the kernel is a first-class ``FunctionType`` (``void(f8[:, ::1], f8[::1], f8[:, ::1], args)``):
that type is stable across processes and the compiled loop is cached on disk, one specialisation per type of
the kernel's ``args`` tuple. The kernel is called indirectly, once per batch of images.

Every loop returns one of the CODE_* values below.
"""

from __future__ import annotations

import functools
import math

import numba
import numpy as np
from numba import types

from .strings import (
    all_finite,
    climbing_tangent,
    euler_climb_step,
    first_cut,
    max_move,
    max_step_move,
    interp_workspace,
    reinterpolate_into,
    rkl2_b,
    rkl2_plan,
    rkl_plan,
    rkl_stage,
    row_abs_max,
    string_force,
)

CODE_CONVERGED = 0
CODE_MAX_STEPS = 1
CODE_RUNAWAY = 2
CODE_COLLAPSED = 3
CODE_HANDOFF = 4
CODE_BELOW_FLOOR = 5  # a fast descent fell below its energy floor (descent._descend_point; no compiled loop returns it)

# Step control of the RKL loops: a rejected step halves the step; the loop gives up (CODE_RUNAWAY) once the step
# is below MIN_STEP_FRACTION of its cap, so a run of rejections is bounded (~40 halvings) for any input.
MIN_STEP_FRACTION = 1e-12
FLOW_RISE_REL = 1e-14  # flow_loop accepts a step that raises the energy by at most this fraction of it (rounding)
RECOVER_AFTER = 8  # accepted steps in a row after which the step and the stiffness estimate relax back

# The climbing loops' counters (an int64 array of 3; flow_loop has its own FLOW_STATE record): steps, gradient
# calls (one per image evaluated), cuts of the string.
STEPS, GRAD_CALLS, N_CUTS = 0, 1, 2


@numba.njit(cache=True)
def _evaluate(fn, args, X, E, G, counters):
    # all images, image 0 (fixed) included, as the authors' code does; the kernel wants C-contiguous arrays
    fn(X, E, G, args)
    counters[GRAD_CALLS] += X.shape[0]


@numba.njit(cache=True)
def _evaluate_moving(fn, args, X, E, G, counters):
    # images 1.. only: image 0 is fixed, its E and G never change (leading-axis slices stay C-contiguous)
    fn(X[1:], E[1:], G[1:], args)
    counters[GRAD_CALLS] += X.shape[0] - 1


CODE_CONTINUE = -1


@numba.njit(cache=True, inline="always")
def _after_accepted_step(accepted_run, lam, lam_max, h_local, h_cap):
    """Step control of both RKL loops after an accepted step: after RECOVER_AFTER in a row, the stiffness
    estimate halves back towards lam_max and the step doubles back towards h_cap (a rejection halved the one
    and doubled the other). Returns (accepted_run, lam, h_local). lam = lam_max = 0 (Euler) stays 0."""
    accepted_run += 1
    if accepted_run >= RECOVER_AFTER:
        return 0, max(lam_max, 0.5 * lam), min(h_cap, 2.0 * h_local)
    return accepted_run, lam, h_local


@numba.njit(cache=True)
def _evaluate_images(fn, args, X, E, G, all_images, counters):
    if all_images:
        _evaluate(fn, args, X, E, G, counters)
    else:
        _evaluate_moving(fn, args, X, E, G, counters)


@numba.njit(cache=True)
def _finish_step(fn, args, X, X0, Xn, work, E, G, period, interp, e_limit, min_length, max_length, tol_diff,
                 handoff_gtol, all_images, counters):
    """The part of a climbing step after the move (shared by both integrators): re-interpolation to equal
    arclength, evaluation, the runaway/collapse tests, the monotonicity cut (a cut string is re-interpolated
    and re-evaluated, and the stopping tests are skipped that step), the tol_diff and hand-off tests.
    ``all_images``: evaluate image 0 too (the authors' code does; the fast method skips it).
    Returns a CODE_* value, or CODE_CONTINUE."""
    m = X.shape[0]
    length = reinterpolate_into(X, m, m, period, interp, Xn, work)
    X[:, :] = Xn
    counters[STEPS] += 1
    _evaluate_images(fn, args, X, E, G, all_images, counters)
    if not all_finite(X, E) or E[m - 1] > e_limit:
        X[:, :] = X0  # hand back the last finite string
        return CODE_RUNAWAY
    if length < min_length:
        return CODE_COLLAPSED
    if length > max_length:
        return CODE_RUNAWAY
    k = first_cut(E, m)
    if k >= 0:
        counters[N_CUTS] += 1
        reinterpolate_into(X, k + 1, m, period, interp, Xn, work)
        X[:, :] = Xn
        _evaluate_images(fn, args, X, E, G, all_images, counters)
        return CODE_CONTINUE
    if max_move(X, X0, period, work[4]) < tol_diff:
        return CODE_CONVERGED
    if handoff_gtol > 0.0 and row_abs_max(G, m - 1) < handoff_gtol:
        return CODE_HANDOFF
    return CODE_CONTINUE


def climb_loop(fn, args, X, E, G, period, h, nu, tol_diff, n_step_max, interp, handoff_gtol, energy_cap,
               min_length, max_length, counters):
    """Evolve the climbing string in place until a stopping rule fires; E, G must hold the values at X.

    One step (the authors' order): tangent at the climbing image, explicit Euler (interior images descend,
    the climbing image follows Eq. 1), re-interpolation to equal arclength, evaluation, monotonicity cut (a cut
    string is re-interpolated, re-evaluated, and the stopping test is skipped that step), stopping test
    (max |move| <= tol_diff over images and coordinates, re-interpolation included). A string longer than
    ``max_length`` is a runaway (climbing towards infinity: no saddle ahead).

    ``handoff_gtol > 0`` adds the fast method's hand-off: stop with CODE_HANDOFF when the climbing image's
    max |grad V| falls below it (the Python side then refines the saddle).
    """
    m = X.shape[0]
    ndof = X.shape[1]
    tau = np.empty(ndof)
    X0 = np.empty_like(X)
    Xn = np.empty_like(X)
    work = interp_workspace(X.shape[0], X.shape[1])  # once per call: no step allocates
    e_limit = E[0] + energy_cap
    while counters[STEPS] < n_step_max:
        climbing_tangent(X, m, period, tau)
        X0[:, :] = X
        euler_climb_step(X, G, m, h, nu, tau)
        code = _finish_step(fn, args, X, X0, Xn, work, E, G, period, interp, e_limit, min_length, max_length, tol_diff,
                            handoff_gtol, True, counters)
        if code != CODE_CONTINUE:
            return code
    return CODE_MAX_STEPS


def climb_rkl_loop(fn, args, X, E, G, period, lam_max, move_cap, h_cap, nu, tol_diff, n_step_max, interp,
                   handoff_gtol, energy_cap, min_length, max_length, counters, stop_time, order):
    """The fast method's climb: the same climbing-string flow as :func:`climb_loop`, integrated by the first-order
    Runge-Kutta-Legendre scheme RKL1 (Meyer, Balsara & Aslam, MNRAS 422, 2102 (2012); J. Comput. Phys. 257, 594
    (2014)) instead of explicit Euler.

    RKL1 with s stages is stable for h * lambda_max <= s^2 + s at s gradient evaluations per step, so the step is
    not tied to the stiffest contact: h is set by accuracy (no image moves more than ``move_cap`` per step,
    h <= ``h_cap``) and s by stability (s^2 + s >= 1.25 h lambda_max). s = 1 is explicit Euler. A step in which
    an image moves more than 4x what the force predicts (lambda_max was underestimated: a new stiff contact) is
    undone, lambda_max doubled and the step halved (``h_local``): a new stiff contact -- unbounded curvature at
    contact when alpha < 2 -- is crossed with short steps instead of ever more stages at a fixed step. After
    RECOVER_AFTER accepted steps in a row both relax back towards their planned values, so one stiff episode
    does not slow the rest of the climb. Re-interpolation, the monotonicity cut and the stopping tests follow
    every step as in climb_loop, except that "no image moves more than tol_diff" is judged per ``stop_time``
    of flow (a move of m in a step h counts as m * stop_time / h): the paper's rule at the paper's step, scaled
    to this step, so the string stops where paper's would instead of needing a move ~h/dt times smaller.

    ``order`` 2 integrates with RKL2 instead (second order; same paper, J. Comput. Phys. 257, 594, Eq. 16-17:
    s >= 2 stages with (s^2 + s - 2) / 2 >= 1.25 h lambda_max, ~1.4x RKL1's stages at the same step). Its error
    per unit of flow time falls as h^2 instead of h, so the climb follows paper's path more closely at the same
    move cap: which saddle a string reaches hangs on when the cuts fire, and those on small energy differences
    between interior images (docs/engine.md).
    """
    m = X.shape[0]
    ndof = X.shape[1]
    tau = np.empty(ndof)
    X0 = np.empty_like(X)
    E0 = np.empty_like(E)
    G0 = np.empty_like(G)
    Xn = np.empty_like(X)
    work = interp_workspace(X.shape[0], X.shape[1])  # once per call: no step allocates
    Yp = np.empty_like(X)
    Ypp = np.empty_like(X)
    F = np.empty_like(X)
    F0 = np.zeros_like(X)  # RKL2 only; RKL1's stages weigh it by 0 (zeros: never 0 * NaN)
    Es = np.empty_like(E)
    Gs = np.empty_like(G)
    e_limit = E[0] + energy_cap
    lam = lam_max
    h_local = h_cap
    accepted_run = 0
    while counters[STEPS] < n_step_max:
        string_force(X, G, m, nu, period, tau, F)
        fmax = 0.0
        for i in range(1, m):
            a = row_abs_max(F, i)
            if a > fmax:
                fmax = a
        if order == 2:
            h, s, w1 = rkl2_plan(fmax, h_local, move_cap, lam)
        else:
            h, s, w1 = rkl_plan(fmax, h_local, move_cap, lam)
        X0[:, :] = X
        E0[:] = E
        G0[:, :] = G
        Ypp[:, :] = X
        if order == 2:
            F0[:, :] = F
        # stage 1 from the force at X (RKL2: weighted by b_1); stages j >= 2 by the recurrence of rkl_stage
        c1 = (rkl2_b(1) if order == 2 else 1.0) * w1 * h
        for i in range(1, m):
            for q in range(ndof):
                Yp[i, q] = X[i, q] + c1 * F[i, q]
        Yp[0, :] = X[0]
        for j in range(2, s + 1):
            _evaluate_moving(fn, args, Yp, Es, Gs, counters)
            string_force(Yp, Gs, m, nu, period, tau, F)
            mu, nuj, rest, cf, c0 = rkl_stage(order, j, w1, h)
            for i in range(1, m):
                for q in range(ndof):
                    y = mu * Yp[i, q] + nuj * Ypp[i, q] + rest * X0[i, q] + cf * F[i, q] + c0 * F0[i, q]
                    Ypp[i, q] = Yp[i, q]
                    Yp[i, q] = y
        X[:, :] = Yp
        moved = max_step_move(X, X0, period)
        if not moved <= 4.0 * h * fmax + 1e-300 or not all_finite(X, E):
            X[:, :] = X0
            E[:] = E0
            G[:, :] = G0
            lam *= 2.0
            h_local = 0.5 * h
            accepted_run = 0
            if lam > 1e300 or h_local < MIN_STEP_FRACTION * h_cap:
                return CODE_RUNAWAY
            continue
        accepted_run, lam, h_local = _after_accepted_step(accepted_run, lam, lam_max, h_local, h_cap)
        code = _finish_step(fn, args, X, X0, Xn, work, E, G, period, interp, e_limit, min_length, max_length,
                            tol_diff * h / stop_time, handoff_gtol, False, counters)
        if code != CODE_CONTINUE:
            return code
    return CODE_MAX_STEPS


def descent_string_loop(fn, args, X, E, G, period, h, gtol, tol_diff, n_step_max, interp, counters):
    """The authors' descent string: image 0 fixed (the saddle), images 1..m-1 descend (the last one free),
    re-interpolation each step; stop when no image moves more than tol_diff and the last image's max |grad V|
    is below gtol (scales.paper_descent_gradient_tolerance: the authors' scaled-gradient rule in any units)."""
    m = X.shape[0]
    X0 = np.empty_like(X)
    Xn = np.empty_like(X)
    work = interp_workspace(X.shape[0], X.shape[1])  # once per call: no step allocates
    ndof = X.shape[1]
    _evaluate(fn, args, X, E, G, counters)
    while counters[STEPS] < n_step_max:
        X0[:, :] = X
        for i in range(1, m):
            for q in range(ndof):
                X[i, q] -= h * G[i, q]
        reinterpolate_into(X, m, m, period, interp, Xn, work)
        X[:, :] = Xn
        counters[STEPS] += 1
        _evaluate(fn, args, X, E, G, counters)
        if not all_finite(X, E):
            X[:, :] = X0
            return CODE_RUNAWAY
        if max_move(X, X0, period, work[4]) < tol_diff and row_abs_max(G, m - 1) < gtol:
            return CODE_CONVERGED
    return CODE_MAX_STEPS


# The flow loop's inputs and outputs, as records (one-element structured arrays, shared with numba by reference)
FLOW_CONTROLS = np.dtype([("h", np.float64), ("lam_max", np.float64), ("move_cap", np.float64), ("gtol", np.float64),
                          ("peak_frac", np.float64), ("tol_move", np.float64), ("record_ds", np.float64),
                          ("n_step_max", np.int64), ("transient_steps", np.int64)], align=True)
FLOW_STATE = np.dtype([("steps", np.int64), ("grad_calls", np.int64), ("n_path", np.int64), ("peak", np.float64)],
                      align=True)


def flow_controls(h, lam_max, move_cap, gtol, peak_frac, tol_move, record_ds, n_step_max,
                  transient_steps=0) -> np.ndarray:
    """One FLOW_CONTROLS record (see flow_loop)."""
    rec = np.zeros(1, dtype=FLOW_CONTROLS)
    rec[0] = (h, lam_max, move_cap, gtol, peak_frac, tol_move, record_ds, n_step_max, transient_steps)
    return rec


def flow_loop(fn, args, x, controls, path, state):
    """Steepest descent x' = -grad V, in place on x (ndof,): explicit Euler with step h when lam_max <= 0, else
    RKL1 (see climb_rkl_loop) with time step min(h, move_cap / max|grad V|) and as many stages as stability at
    lam_max needs.

    ``controls`` (one FLOW_CONTROLS record) holds h, lam_max, move_cap, gtol, peak_frac, tol_move, n_step_max,
    record_ds and transient_steps; ``state`` (one FLOW_STATE record) the steps, gradient calls, recorded path
    rows and peak gradient, added to / updated in place.

    Stops (CODE_CONVERGED) when max |grad V| <= gtol and also <= peak_frac times the largest max |grad V| met so
    far -- so a start next to a saddle, where the gradient is small, first has to fall off it -- or, if
    tol_move > 0, when the step moves no coordinate more than tol_move. An energy increase halves the step (and,
    for RKL, doubles lam_max) and retries it: below the stability limit the energy decreases, so an increase
    means the step was too large for the local curvature; after RECOVER_AFTER accepted steps the step and
    lam_max relax back (see climb_rkl_loop). Points at
    least ``record_ds`` apart (Euclidean, unwrapped trajectory) are recorded into ``path``; the number of rows
    written is returned in state.n_path (the last row is always the final point). state.peak: the largest
    max |grad V| met before this call (0 for a new descent), updated on return, so a descent run in chunks
    keeps one peak. The gradients before the first ``transient_steps`` accepted steps of this call neither enter
    the peak nor stop the flow (a stiff transient that those steps relax; see descent._descend_point).
    """
    c = controls[0]
    out = state[0]
    h, lam_max, move_cap, gtol, peak_frac = c.h, c.lam_max, c.move_cap, c.gtol, c.peak_frac
    tol_move, record_ds, n_step_max, transient_steps = c.tol_move, c.record_ds, c.n_step_max, c.transient_steps
    ndof = x.shape[0]
    X = x.reshape((1, ndof))
    E = np.empty(1)
    G = np.empty((1, ndof))
    Xt = np.empty((1, ndof))
    Et = np.empty(1)
    Gt = np.empty((1, ndof))
    Yp = np.empty((1, ndof))
    Ypp = np.empty((1, ndof))
    lam = lam_max
    h_local = h
    accepted_run = 0
    fn(X, E, G, args)
    out.grad_calls += 1
    n_rec = 0
    path[0, :] = x
    n_rec = 1
    last = x.copy()
    cap = path.shape[0]
    peak = out.peak
    taken = 0  # accepted steps in this call
    while True:
        if not (math.isfinite(E[0])):
            out.n_path = n_rec
            return CODE_RUNAWAY
        gmax = row_abs_max(G, 0)
        if taken >= transient_steps:
            if gmax > peak:
                peak = gmax
            if gmax <= gtol and gmax <= peak_frac * peak:
                code = CODE_CONVERGED
                break
        if out.steps >= n_step_max:
            code = CODE_MAX_STEPS
            break
        hs = h_local
        if lam > 0.0:
            hs, st, w1 = rkl_plan(gmax, h_local, move_cap, lam)
            for q in range(ndof):
                Ypp[0, q] = X[0, q]
                Yp[0, q] = X[0, q] - w1 * hs * G[0, q]
            for j in range(2, st + 1):
                fn(Yp, Et, Gt, args)
                out.grad_calls += 1
                mu = (2.0 * j - 1.0) / j
                nuj = (1.0 - j) / j
                for q in range(ndof):
                    y = mu * Yp[0, q] + nuj * Ypp[0, q] - mu * w1 * hs * Gt[0, q]
                    Ypp[0, q] = Yp[0, q]
                    Yp[0, q] = y
            Xt[0, :] = Yp[0]
        else:
            for q in range(ndof):
                Xt[0, q] = X[0, q] - hs * G[0, q]
        fn(Xt, Et, Gt, args)
        out.grad_calls += 1
        if not Et[0] <= E[0] + FLOW_RISE_REL * abs(E[0]):
            # too large a step for the local curvature: shorten it (and, for RKL, add stages), bounded
            h_local = 0.5 * hs
            accepted_run = 0
            if lam > 0.0:
                lam *= 2.0
            if lam > 1e300 or h_local < MIN_STEP_FRACTION * h:
                out.n_path = n_rec
                return CODE_RUNAWAY
            continue
        accepted_run, lam, h_local = _after_accepted_step(accepted_run, lam, lam_max, h_local, h)
        out.steps += 1
        taken += 1
        moved = hs * gmax
        X[0, :] = Xt[0]
        E[0] = Et[0]
        G[0, :] = Gt[0]
        if record_ds > 0.0:
            acc = 0.0
            for q in range(ndof):
                t = x[q] - last[q]
                acc += t * t
            if math.sqrt(acc) >= record_ds and n_rec < cap - 1:
                path[n_rec, :] = x
                n_rec += 1
                last[:] = x
        if tol_move > 0.0 and moved < tol_move:
            code = CODE_CONVERGED
            break
    path[n_rec, :] = x
    n_rec += 1
    out.n_path = n_rec
    out.peak = peak
    return code


# -- compilation with first-class kernel types -------------------------------------------------------------
_F8 = types.float64
_I8 = types.int64
_M = types.float64[:, ::1]
_V = types.float64[::1]
_IV = types.int64[::1]

def _signature(name, kt, at):
    if name == "climb":
        return _I8(kt, at, _M, _V, _M, _V, _F8, _F8, _F8, _I8, _I8, _F8, _F8, _F8, _F8, _IV)
    if name == "climb_rkl":
        return _I8(kt, at, _M, _V, _M, _V, _F8, _F8, _F8, _F8, _F8, _I8, _I8, _F8, _F8, _F8, _F8, _IV, _F8, _I8)
    if name == "descent_string":
        return _I8(kt, at, _M, _V, _M, _V, _F8, _F8, _F8, _I8, _I8, _IV)
    if name == "flow":
        return _I8(kt, at, _V, numba.from_dtype(FLOW_CONTROLS)[::1], _M, numba.from_dtype(FLOW_STATE)[::1])
    raise KeyError(name)


_PY_LOOPS = {"climb": climb_loop, "climb_rkl": climb_rkl_loop, "descent_string": descent_string_loop, "flow": flow_loop}


# numba.experimental.function_type's lookups of a first-class kernel's addresses: name -> (numba's, memoised)
_ADDRESS_LOOKUPS: dict = {}


def _memoised(original):
    from numba.core.dispatcher import Dispatcher

    memo: dict = {}

    def lookup(func, sig):
        if not isinstance(func, Dispatcher):
            return original(func, sig)
        key = (id(func), id(sig))
        hit = memo.get(key)
        if hit is None or hit[1] is not func or hit[2] is not sig:
            hit = memo[key] = (original(func, sig), func, sig)
        return hit[0]

    return lookup


def use_kernel_address_memo(on: bool = True) -> bool:
    """Memoise (``on``, the default at import) or restore numba's lookups of the kernel's addresses, which run
    each time a compiled loop is called with a kernel; True when the hooks exist.

    Unboxing the first-class kernel argument calls numba.experimental.function_type's _get_wrapper_address and
    _get_jit_address, and each resolves the kernel's overload by hashing its whole signature (the kernel-args
    tuple type, recursively): 170 us per call of a loop on paper24, against 17 us memoised, and a fast string
    calls ~4 loops (benchmarks/bench_dispatch.py). A compiled overload of a dispatcher never moves, and the
    signature object is numba's own memoised constant, so (id(kernel), id(signature)) names one address; an
    entry keeps both alive, so neither id can be reused. Only dispatchers are memoised (an object with
    ``__wrapper_address__`` may answer differently each time). Without the hooks (another numba) nothing
    changes."""
    try:
        from numba.experimental import function_type
    except ImportError:
        return False
    names = ("_get_wrapper_address", "_get_jit_address")
    if not _ADDRESS_LOOKUPS:
        if not all(hasattr(function_type, name) for name in names):
            return False  # both or neither: never one memoised beside one not
        for name in names:
            original = getattr(function_type, name)
            _ADDRESS_LOOKUPS[name] = (original, _memoised(original))
    for name in names:
        setattr(function_type, name, _ADDRESS_LOOKUPS[name][1 if on else 0])
    return True


use_kernel_address_memo()


@functools.lru_cache(maxsize=None)
def _compiled(name: str, args_type):
    kt = types.FunctionType(types.void(_M, _V, _M, args_type))
    return numba.njit(_signature(name, kt, args_type), cache=True, nogil=True)(_PY_LOOPS[name])


def compiled(name: str, args):
    """The cached compiled loop ``name`` ('climb', 'descent_string', 'flow') for a kernel whose args are ``args``."""
    # numba.typeof of a tuple of arrays costs ~100 us; remember it per args object (kept alive in the entry)
    key = (name, id(args))
    entry = _BY_ARGS_ID.get(key)
    if entry is None or entry[0] is not args:
        entry = (args, _compiled(name, numba.typeof(args)))
        _BY_ARGS_ID[key] = entry
    return entry[1]


_BY_ARGS_ID: dict = {}

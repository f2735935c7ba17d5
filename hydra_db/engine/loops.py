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
    reinterpolate,
    row_abs_max,
)

CODE_CONVERGED = 0
CODE_MAX_STEPS = 1
CODE_RUNAWAY = 2
CODE_COLLAPSED = 3
CODE_HANDOFF = 4

# counters layout: [steps, grad_calls, n_cuts]


@numba.njit(cache=True)
def _evaluate(fn, args, X, E, G, counters):
    # all images, image 0 (fixed) included, as the authors' code does; the kernel wants C-contiguous arrays
    fn(X, E, G, args)
    counters[1] += X.shape[0]


def climb_loop(fn, args, X, E, G, period, h, nu, tol_diff, n_step_max, interp, handoff_gtol, energy_cap,
               min_length, counters):
    """Evolve the climbing string in place until a stopping rule fires; E, G must hold the values at X.

    One step (the authors' order): tangent at the climbing image, explicit Euler (interior images descend,
    the climbing image follows Eq. 1), re-interpolation to equal arclength, evaluation, monotonicity cut (a cut
    string is re-interpolated, re-evaluated, and the stopping test is skipped that step), stopping test
    (max |move| <= tol_diff over images and coordinates, re-interpolation included).

    ``handoff_gtol > 0`` adds the fast method's hand-off: stop with CODE_HANDOFF when the climbing image's
    max |grad V| falls below it (the Python side then refines the saddle).
    """
    m = X.shape[0]
    ndof = X.shape[1]
    tau = np.empty(ndof)
    X0 = np.empty_like(X)
    Xn = np.empty_like(X)
    e_limit = E[0] + energy_cap
    while counters[0] < n_step_max:
        climbing_tangent(X, m, period, tau)
        X0[:, :] = X
        euler_climb_step(X, G, m, h, nu, tau)
        length = reinterpolate(X, m, m, period, interp, Xn)
        X[:, :] = Xn
        counters[0] += 1
        _evaluate(fn, args, X, E, G, counters)
        if not all_finite(X, E) or E[m - 1] > e_limit:
            return CODE_RUNAWAY
        if length < min_length:
            return CODE_COLLAPSED
        k = first_cut(E, m)
        if k >= 0:
            counters[2] += 1
            reinterpolate(X, k + 1, m, period, interp, Xn)
            X[:, :] = Xn
            _evaluate(fn, args, X, E, G, counters)
            continue
        if max_move(X, X0, period) < tol_diff:
            return CODE_CONVERGED
        if handoff_gtol > 0.0 and row_abs_max(G, m - 1) < handoff_gtol:
            return CODE_HANDOFF
    return CODE_MAX_STEPS


def descent_string_loop(fn, args, X, E, G, period, h, grad_scale, tol_diff, n_step_max, interp, counters):
    """The authors' descent string: image 0 fixed (the saddle), images 1..m-1 descend (the last one free),
    re-interpolation each step; stop when no image moves more than tol_diff and the last image's scaled
    gradient is below tol_diff too."""
    m = X.shape[0]
    X0 = np.empty_like(X)
    Xn = np.empty_like(X)
    ndof = X.shape[1]
    _evaluate(fn, args, X, E, G, counters)
    while counters[0] < n_step_max:
        X0[:, :] = X
        for i in range(1, m):
            for q in range(ndof):
                X[i, q] -= h * G[i, q]
        reinterpolate(X, m, m, period, interp, Xn)
        X[:, :] = Xn
        counters[0] += 1
        _evaluate(fn, args, X, E, G, counters)
        if not all_finite(X, E):
            return CODE_RUNAWAY
        if max(max_move(X, X0, period), grad_scale * row_abs_max(G, m - 1)) < tol_diff:
            return CODE_CONVERGED
    return CODE_MAX_STEPS


def flow_loop(fn, args, x, h, gtol, tol_move, n_step_max, record_ds, path, counters):
    """Steepest descent x' = -grad V by explicit Euler with step h, in place on x (ndof,).

    Stops when max |grad V| <= gtol (CODE_CONVERGED) or, if tol_move > 0, when the step moves no coordinate
    more than tol_move. An energy increase halves h and retries the step (explicit Euler decreases the energy
    below the stability limit, so an increase means h was too large for the local curvature). Points at
    least ``record_ds`` apart (Euclidean, unwrapped trajectory) are recorded into ``path``; the number of rows
    written is returned in counters[2] (the last row is always the final point).
    """
    ndof = x.shape[0]
    X = x.reshape((1, ndof))
    E = np.empty(1)
    G = np.empty((1, ndof))
    Xt = np.empty((1, ndof))
    Et = np.empty(1)
    Gt = np.empty((1, ndof))
    fn(X, E, G, args)
    counters[1] += 1
    n_rec = 0
    path[0, :] = x
    n_rec = 1
    last = x.copy()
    cap = path.shape[0]
    while True:
        if not (math.isfinite(E[0])):
            counters[2] = n_rec
            return CODE_RUNAWAY
        gmax = row_abs_max(G, 0)
        if gmax <= gtol:
            code = CODE_CONVERGED
            break
        if counters[0] >= n_step_max:
            code = CODE_MAX_STEPS
            break
        for q in range(ndof):
            Xt[0, q] = X[0, q] - h * G[0, q]
        fn(Xt, Et, Gt, args)
        counters[1] += 1
        if not Et[0] <= E[0] + 1e-14 * abs(E[0]):
            h *= 0.5
            if h < 1e-300:
                counters[2] = n_rec
                return CODE_RUNAWAY
            continue
        counters[0] += 1
        moved = h * gmax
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
    counters[2] = n_rec
    return code


# -- compilation with first-class kernel types -------------------------------------------------------------
_F8 = types.float64
_I8 = types.int64
_M = types.float64[:, ::1]
_V = types.float64[::1]
_IV = types.int64[::1]

def _signature(name, kt, at):
    if name == "climb":
        return _I8(kt, at, _M, _V, _M, _V, _F8, _F8, _F8, _I8, _I8, _F8, _F8, _F8, _IV)
    if name == "descent_string":
        return _I8(kt, at, _M, _V, _M, _V, _F8, _F8, _F8, _I8, _I8, _IV)
    if name == "flow":
        return _I8(kt, at, _V, _F8, _F8, _F8, _I8, _F8, _M, _IV)
    raise KeyError(name)


_PY_LOOPS = {"climb": climb_loop, "descent_string": descent_string_loop, "flow": flow_loop}


@functools.lru_cache(maxsize=None)
def _compiled(name: str, args_type):
    kt = types.FunctionType(types.void(_M, _V, _M, args_type))
    return numba.njit(_signature(name, kt, args_type), cache=True)(_PY_LOOPS[name])


def compiled(name: str, args):
    """The cached compiled loop ``name`` ('climb', 'descent_string', 'flow') for a kernel whose args are ``args``."""
    return _compiled(name, numba.typeof(args))

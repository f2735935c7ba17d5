"""Numba kernels of the string: minimum-image geometry, re-interpolation, monotonicity cut, climbing step.

Shapes: a string ``X`` is ``(m, ndof)`` (image 0 is the fixed minimum); ``period`` is ``(ndof,)`` with the box
side of each coordinate for periodic systems and 0 where a coordinate is not periodic. Every difference of
configurations goes through :func:`min_image`, so unwrapped positions and particles that cross the boundary
are handled (the authors' MATLAB code used the wrapped difference for the climbing tangent, which jumps to
length ~1 when a particle crosses the boundary).

The small kernels here take no potential and are cached on disk. The loops that call the potential's kernel
(``fn(X, E, G, args)``) live in :mod:`hydra_db.engine.loops`; numba cannot cache those (the dispatcher
argument is keyed by address), so they are kept thin and call these cached helpers.
"""

from __future__ import annotations

import math

import numba
import numpy as np

INTERP_LINEAR = 0
INTERP_SPLINE = 1
INTERP_CODES = {"linear": INTERP_LINEAR, "spline": INTERP_SPLINE}


@numba.njit(cache=True)
def min_image(d, period):
    """In place: d (ndof,) -> its minimum image (coordinates with period 0 are left alone)."""
    for k in range(d.shape[0]):
        L = period[k]
        if L > 0.0:
            d[k] -= L * math.floor(d[k] / L + 0.5)


@numba.njit(cache=True)
def displacement(a, b, period, out):
    for k in range(a.shape[0]):
        out[k] = a[k] - b[k]
    min_image(out, period)


@numba.njit(cache=True)
def unwrap_chain(X, k, period, U, d):
    """U[0] = X[0], U[j+1] = U[j] + min_image(X[j+1] - X[j]) for the first k images: a continuous polyline.
    ``d`` (ndof) is scratch."""
    ndof = X.shape[1]
    for q in range(ndof):
        U[0, q] = X[0, q]
    for j in range(1, k):
        displacement(X[j], X[j - 1], period, d)
        for q in range(ndof):
            U[j, q] = U[j - 1, q] + d[q]


@numba.njit(cache=True)
def _cumulative_arclength(U, k, s):
    s[0] = 0.0
    for j in range(1, k):
        acc = 0.0
        for q in range(U.shape[1]):
            t = U[j, q] - U[j - 1, q]
            acc += t * t
        s[j] = s[j - 1] + math.sqrt(acc)


@numba.njit(cache=True)
def _natural_spline_second_derivatives(s, y, k, M, c, dd):
    """Second derivatives M of the natural cubic spline through (s[j], y[j]), j < k (Thomas algorithm)."""
    M[0] = 0.0
    M[k - 1] = 0.0
    if k < 3:
        return
    # tridiagonal system for M[1..k-2]
    for j in range(1, k - 1):
        h0 = s[j] - s[j - 1]
        h1 = s[j + 1] - s[j]
        a = h0 / 6.0
        b = (h0 + h1) / 3.0
        cc = h1 / 6.0
        r = (y[j + 1] - y[j]) / h1 - (y[j] - y[j - 1]) / h0
        if j == 1:
            c[j] = cc / b
            dd[j] = r / b
        else:
            den = b - a * c[j - 1]
            c[j] = cc / den
            dd[j] = (r - a * dd[j - 1]) / den
    M[k - 2] = dd[k - 2]
    for j in range(k - 3, 0, -1):
        M[j] = dd[j] - c[j] * M[j + 1]


@numba.njit(cache=True)
def reinterpolate(X, k, m, period, interp, out):
    """Re-sample the first k images of X to m images equally spaced in arclength (image 0 kept exactly).

    ``interp`` is INTERP_LINEAR (the paper's choice) or INTERP_SPLINE (natural cubic spline in arclength,
    coordinate by coordinate). Returns the total arclength; ``out`` (m, ndof) may not alias X.
    """
    return reinterpolate_into(X, k, m, period, interp, out, interp_workspace(k, X.shape[1]))


@numba.njit(cache=True)
def interp_workspace(k, ndof):
    """Scratch of :func:`reinterpolate_into` for strings of up to k images: the compiled loops allocate it once
    per call instead of once per step. Entry 4 is an (ndof,) vector, which the loops also hand to max_move
    (never while a re-interpolation is using it)."""
    return (np.empty((k, ndof)), np.empty(k), np.empty(k, dtype=np.int64), np.empty(k), np.empty(ndof),
            np.empty((ndof, k)), np.empty(k), np.empty(k), np.empty(k), np.empty(k))


@numba.njit(cache=True)
def reinterpolate_into(X, k, m, period, interp, out, work):
    """:func:`reinterpolate` with its scratch arrays (``interp_workspace`` of at least k images) passed in."""
    ndof = X.shape[1]
    U_all, s, keep, sk_all, d, M_all, y_all, c_all, dd_all, Mq_all = work
    U = U_all[:k]
    unwrap_chain(X, k, period, U, d)
    _cumulative_arclength(U, k, s)
    total = s[k - 1]
    if not total > 0.0:
        for i in range(m):
            for q in range(ndof):
                out[i, q] = U[0, q]
        return 0.0
    # drop repeated knots (zero-length segments) so the parametrisation is strictly increasing
    nk = 0
    for j in range(k):
        if j == 0 or s[j] > s[keep[nk - 1]]:
            keep[nk] = j
            nk += 1
    sk = sk_all[:nk]
    for j in range(nk):
        sk[j] = s[keep[j]]
    use_spline = interp == INTERP_SPLINE and nk >= 3
    M = M_all[:, :nk]
    if use_spline:
        y, c, dd, Mq = y_all[:nk], c_all[:nk], dd_all[:nk], Mq_all[:nk]
        for q in range(ndof):
            for j in range(nk):
                y[j] = U[keep[j], q]
            _natural_spline_second_derivatives(sk, y, nk, Mq, c, dd)
            for j in range(nk):
                M[q, j] = Mq[j]
    seg = 0
    for i in range(m):
        target = total * i / (m - 1)
        if i == 0:
            for q in range(ndof):
                out[0, q] = U[0, q]
            continue
        while seg < nk - 2 and sk[seg + 1] < target:
            seg += 1
        j0 = keep[seg]
        j1 = keep[seg + 1]
        h = sk[seg + 1] - sk[seg]
        t = (target - sk[seg]) / h
        if i == m - 1:
            t = 1.0
        if not use_spline:
            for q in range(ndof):
                out[i, q] = U[j0, q] + t * (U[j1, q] - U[j0, q])
        else:
            A = 1.0 - t
            B = t
            for q in range(ndof):
                out[i, q] = (A * U[j0, q] + B * U[j1, q]
                             + ((A * A * A - A) * M[q, seg] + (B * B * B - B) * M[q, seg + 1]) * h * h / 6.0)
    return total


@numba.njit(cache=True)
def first_cut(E, m):
    """The authors' monotonicity rule: the first k >= 2 with E[k+1] < E[k]; keep images 0..k. -1 if none.

    (MATLAB: ``nn1 = find(de1 < 0); nn1 = nn1(find(nn1 > 2, 1))`` -- a fall right after image 0 or 1 is ignored,
    so a cut string keeps at least 3 images.)"""
    for k in range(2, m - 1):
        if E[k + 1] < E[k]:
            return k
    return -1


@numba.njit(cache=True)
def climbing_tangent(X, m, period, tau):
    """Unit tangent at the climbing image: min_image(X[m-1] - X[m-2]) normalised. Returns its length."""
    displacement(X[m - 1], X[m - 2], period, tau)
    nrm = 0.0
    for q in range(tau.shape[0]):
        nrm += tau[q] * tau[q]
    nrm = math.sqrt(nrm)
    if nrm > 0.0:
        for q in range(tau.shape[0]):
            tau[q] /= nrm
    return nrm


@numba.njit(cache=True)
def euler_climb_step(X, G, m, h, nu, tau):
    """Explicit Euler on the climbing string: images 1..m-2 descend, image m-1 follows Eq. 1 with tangent tau.

    G is zero on pinned DOF, and so is tau (pinned coordinates never move), so pinned particles stay put."""
    ndof = X.shape[1]
    for i in range(1, m - 1):
        for q in range(ndof):
            X[i, q] -= h * G[i, q]
    gt = 0.0
    for q in range(ndof):
        gt += G[m - 1, q] * tau[q]
    for q in range(ndof):
        X[m - 1, q] += h * (-G[m - 1, q] + nu * gt * tau[q])


@numba.njit(cache=True)
def max_move(X, X0, period, d):
    """max over images and coordinates of |min_image(X - X0)| (the authors' stopping measure); ``d`` (ndof) is
    scratch."""
    ndof = X.shape[1]
    worst = 0.0
    for i in range(X.shape[0]):
        displacement(X[i], X0[i], period, d)
        for q in range(ndof):
            a = abs(d[q])
            if a > worst:
                worst = a
    return worst


@numba.njit(cache=True)
def max_step_move(X, X0, period):
    """max_move for X one integrator step from X0 (nothing wraps between them), bit for bit: a coordinate that
    moved at most a quarter period is its own minimum image (floor(d / L + 0.5) = 0 there), so only a larger
    move pays for the floor and the division (the fast climb checks every step: ~1 us of its ~75)."""
    worst = 0.0
    for i in range(X.shape[0]):
        for q in range(X.shape[1]):
            d = X[i, q] - X0[i, q]
            L = period[q]
            if L > 0.0 and not abs(d) <= 0.25 * L:
                d -= L * math.floor(d / L + 0.5)
            a = abs(d)
            if a > worst:
                worst = a
    return worst


@numba.njit(cache=True)
def row_abs_max(G, i):
    worst = 0.0
    for q in range(G.shape[1]):
        a = abs(G[i, q])
        if a > worst:
            worst = a
    return worst


@numba.njit(cache=True)
def all_finite(X, E):
    for i in range(E.shape[0]):
        if not math.isfinite(E[i]):
            return False
    for i in range(X.shape[0]):
        for q in range(X.shape[1]):
            if not math.isfinite(X[i, q]):
                return False
    return True


@numba.njit(cache=True)
def string_force(X, G, m, nu, period, tau, F):
    """F = the climbing-string force field at X given gradients G: -G for images 1..m-2, Eq. 1 for image m-1
    (tangent from the minimum-image difference to image m-2), 0 for the fixed image 0."""
    ndof = X.shape[1]
    climbing_tangent(X, m, period, tau)
    for q in range(ndof):
        F[0, q] = 0.0
    for i in range(1, m - 1):
        for q in range(ndof):
            F[i, q] = -G[i, q]
    gt = 0.0
    for q in range(ndof):
        gt += G[m - 1, q] * tau[q]
    for q in range(ndof):
        F[m - 1, q] = -G[m - 1, q] + nu * gt * tau[q]


@numba.njit(cache=True, inline="always")
def _accuracy_step(fmax, h_cap, move_cap):
    """The RKL time step set by accuracy: h = min(h_cap, move_cap / fmax) (no image moves more than move_cap)."""
    if fmax > 0.0 and move_cap / fmax < h_cap:
        return move_cap / fmax
    return h_cap


@numba.njit(cache=True)
def rkl_plan(fmax, h_cap, move_cap, lam):
    """Time step and stages of one RKL1 step: h = min(h_cap, move_cap / fmax); the fewest stages s with
    s^2 + s >= 1.25 h lam (RKL1 is stable for h lam <= s^2 + s; the 1.25 keeps the stiffest mode damped).
    Returns (h, s, w1 = 2 / (s^2 + s))."""
    h = _accuracy_step(fmax, h_cap, move_cap)
    s = 1
    while s * s + s < 1.25 * h * lam:
        s += 1
    return h, s, 2.0 / (s * s + s)


@numba.njit(cache=True)
def rkl2_plan(fmax, h_cap, move_cap, lam):
    """Time step and stages of one RKL2 step (second order; Meyer, Balsara & Aslam, J. Comput. Phys. 257, 594
    (2014)): h as in :func:`rkl_plan`; the fewest stages s >= 2 with (s^2 + s - 2) / 2 >= 1.25 h lam (RKL2 is
    stable for h lam <= (s^2 + s - 2) / 2). Returns (h, s, w1 = 4 / (s^2 + s - 2))."""
    h = _accuracy_step(fmax, h_cap, move_cap)
    s = 2
    while s * s + s - 2 < 2.5 * h * lam:
        s += 1
    return h, s, 4.0 / (s * s + s - 2)


@numba.njit(cache=True, inline="always")
def rkl2_b(j):
    """The RKL2 coefficient b_j (b_0 = b_1 = b_2 = 1/3)."""
    if j <= 2:
        return 1.0 / 3.0
    return (j * j + j - 2.0) / (2.0 * j * (j + 1.0))


@numba.njit(cache=True, inline="always")
def rkl_stage(order, j, w1, h):
    """Coefficients of RKL stage j >= 2, Y_j = mu Y_{j-1} + nu Y_{j-2} + rest Y_0 + cf F(Y_{j-1}) + c0 F(Y_0):
    RKL1, the Legendre three-term recurrence (rest = c0 = 0); RKL2, Meyer et al. 2014, Eq. 16-17 (rest =
    1 - mu - nu, c0 = -(1 - b_{j-1}) cf). Returns (mu, nu, rest, cf, c0)."""
    if order == 2:
        bj1 = rkl2_b(j - 1)
        mu = (2.0 * j - 1.0) / j * rkl2_b(j) / bj1
        nu = -(j - 1.0) / j * rkl2_b(j) / rkl2_b(j - 2)
        cf = mu * w1 * h
        return mu, nu, 1.0 - mu - nu, cf, -(1.0 - bj1) * cf
    mu = (2.0 * j - 1.0) / j
    return mu, (1.0 - j) / j, 0.0, mu * w1 * h, 0.0

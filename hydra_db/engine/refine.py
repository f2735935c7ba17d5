"""Second-order refinement on the analytic free-DOF Hessian: P-RFO (dense) or min-mode following (sparse) for
saddles, Newton for minima.

Below linalg.SPARSE_MIN_FREE_DOF both work in the eigenbasis of the free-DOF Hessian (46x46 for paper24: an
eigendecomposition is tens of microseconds), leave zero modes (rattlers, |lambda| below the scale-aware
threshold) alone, and control the step with a trust radius, so a start outside the quadratic region takes
short, safe steps instead of the bare Newton jumps that docs/engine.md records landing on index-2 points. Above it nothing dense is built: one sparse
factorisation per Hessian gives the Newton solve and the inertia (negative curvature), shift-invert Lanczos the
few lowest modes (spectral.py), under the same trust-radius control.

References: Baker, J. Comput. Chem. 7, 385 (1986) (partitioned rational function optimisation);
Banerjee, Adams, Simons & Shepard, J. Phys. Chem. 89, 52 (1985).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numba
import numpy as np
from scipy import sparse

from .linalg import eigh, newton_step, spectral_radius, use_sparse
from .spectral import ShiftedFactor, SpectralError, backbone, lowest_eigenpairs, nearest_eigenpairs
from .verification import ZERO_REL, compiled_zero_threshold, zero_threshold

# The trust radius has collapsed when a step is this fraction of the starting trust radius (the step scale the
# caller gave); a shrunk trust radius never goes below TRUST_FLOOR_REL of it.
TRUST_COLLAPSE_REL = 1e-12
TRUST_FLOOR_REL = 1e-10
# A P-RFO or min-mode iteration reuses its last Hessian while the gradient falls at least this factor per step
# (quadratic convergence: a slightly stale Hessian still contracts there).
LAZY_GRAD_DROP = 30.0
# sparse min-mode following: lowest modes computed per iteration, beyond the negative ones, and their Lanczos
# accuracy (an error d in a mode perturbs the step by ~d |g|: the convergence stays fast)
FOLLOW_MODES = 4
MODE_REL_TOL = 1e-6
# A rattler whose every contact overlaps by at most this fraction of the packing's median overlap only touches:
# it is coming free as the point converges (Potential.marginal_rattlers). Measured at failed hand-offs (spheres
# N = 64 and 512, disks N = 4096): such rattlers touch at 1e-7 to 7e-3 of the median; gates, particles squeezed
# between two contacts at a real negative mode (disks N = 64 phi 0.86, walls N = 64), at 0.5-1.2 of it.
MARGINAL_OVERLAP_REL = 0.05
# A refinement whose trust radius has shrunk below WALK_AWAY_TRUST * stall_trust of its start while its max
# |grad V| has risen to WALK_AWAY_RISE times the lowest it reached is walking away from a stationary point: it
# stops (Stop.STALLED) before running on to stall_trust. Measured on the 12 scenes up to N = 256 with walls,
# alpha 3 and spheres 64, and on N = 1024, 4096 and spheres 512 (ninth session): none of the converging
# refinements did both, the stalling ones reached it a few to a dozen iterations before stall_trust.
WALK_AWAY_TRUST = 10.0
WALK_AWAY_RISE = 2.0
# Newton steps per relaxation of such rattlers: one per contact resolves a harmonic overlap
RELAX_MAX_ITER = 8


class Stop(str, enum.Enum):
    """Why a refinement ended: callers branch on this, never on the message text."""
    CONVERGED = "converged"
    NON_FINITE = "non_finite"  # a non-finite gradient
    SPECTRUM = "spectrum"  # the sparse eigensolver failed
    MAX_NEGATIVE = "max_negative"  # more negative modes than the caller allows
    TRUST_COLLAPSED = "trust_collapsed"
    MAX_DISTANCE = "max_distance"  # moved beyond the caller's max_distance
    MAX_ITER = "max_iter"
    STALLED = "stalled"  # the trust radius shrank below stall_trust of its start: steps keep raising |grad V|
    NEGATIVE_CURVATURE = "negative_curvature"  # refine_minimum at a point with a negative mode (see ``mode``)
    NO_DESCENT_STEP = "no_descent_step"  # refine_minimum: no backtracked Newton step lowered the gradient


@dataclass(frozen=True)
class Refinement:
    converged: bool
    x: np.ndarray
    energy: float
    grad_max: float
    iterations: int
    grad_calls: int
    message: str
    # at "negative curvature" (refine_minimum): the unit lowest Hessian mode (ndof, 0 on pinned DOF), so the
    # caller can step off along it; relax_to_saddle, converged: the followed mode (the same layout); else None
    mode: np.ndarray | None = None
    stop: Stop = Stop.CONVERGED


@numba.njit(cache=True)
def _rfo_f(l, lam, F2):
    acc = l
    for i in range(lam.shape[0]):
        acc -= F2[i] / (l - lam[i])
    return acc


@numba.njit(cache=True)
def _lowest_rfo_shift(lam, F):
    """The root lambda < min(lam) of lambda = sum F_i^2 / (lambda - lam_i) (RFO minimisation shift), by bisection:
    the left side minus the right side increases monotonically on (-inf, min lam)."""
    if lam.shape[0] == 0:
        return 0.0
    F2 = F * F
    scale = np.abs(lam).max()  # the spectrum's own scale: every offset below is relative to it
    if scale == 0.0:
        return 0.0
    lo_bound = lam.min()
    hi = lo_bound - 1e-14 * scale
    lo = min(lo_bound, 0.0) - scale - math.sqrt(F2.sum())
    for _ in range(200):  # lo - lam_i grows geometrically: a few doublings bracket the root
        if _rfo_f(lo, lam, F2) <= 0.0:
            break
        lo = 2.0 * lo - scale
    if _rfo_f(hi, lam, F2) < 0.0:  # F on the lowest mode is ~0: the shift sits just below min(lam)
        return min(hi, 0.0)
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if _rfo_f(mid, lam, F2) > 0.0:
            hi = mid
        else:
            lo = mid
        if hi - lo <= 1e-15 * max(scale, abs(mid)):
            break
    return min(0.5 * (lo + hi), 0.0)


class _LazyEigen:
    """Eigendecomposition of the free-DOF Hessian for a P-RFO iteration that converges quadratically: while the
    gradient falls at least LAZY_GRAD_DROP x per step the last decomposition is reused (a slightly stale Hessian
    still contracts there) and an eigendecomposition is saved."""

    def __init__(self, potential) -> None:
        self.potential = potential
        self.lam = self.V = None
        self.previous_gmax = np.inf

    def at(self, x, gmax: float):
        fresh = self.lam is None or gmax > self.previous_gmax / LAZY_GRAD_DROP
        if fresh:
            self.lam, self.V = eigh(self.potential.hessian(x))
        self.previous_gmax = gmax
        return self.lam, self.V, fresh

    def of_block(self, x, keep: np.ndarray, held: np.ndarray):
        """The decomposition of the Hessian at x over the free-DOF positions ``keep``, the rattler DOF ``held``
        following them (_with_rattlers_following), always fresh; the next ``at`` decomposes the whole Hessian
        again."""
        self.lam = self.V = None
        return eigh(_with_rattlers_following(self.potential.hessian(x), keep, held))


def _stop(x, energy, gmax, it, calls, tol) -> Refinement | None:
    """The result when an iteration has nothing left to do (converged, or a non-finite gradient), else None."""
    if not np.isfinite(gmax):
        return Refinement(False, x, energy, gmax, it, calls, "non-finite gradient", stop=Stop.NON_FINITE)
    if gmax <= tol:
        return Refinement(True, x, energy, gmax, it, calls, "converged", stop=Stop.CONVERGED)
    return None


def _after_max_iter(x, energy, gmax, max_iter, calls, tol) -> Refinement:
    if gmax <= tol:
        return Refinement(True, x, energy, gmax, max_iter, calls, "converged", stop=Stop.CONVERGED)
    return Refinement(False, x, energy, gmax, max_iter, calls, f"max_iter reached, max |grad V| = {gmax:.3g}",
                      stop=Stop.MAX_ITER)


def _marginal_rattler_rows(potential, x, rattlers=None) -> np.ndarray:
    """Positions in the free-DOF vector of the DOF of the rattlers at x that only touch their neighbours.
    ``rattlers``: the rattler mask at x if known; none there, none that only touch."""
    if rattlers is not None and not rattlers.any():
        return np.empty(0, dtype=np.int64)
    marginal = np.asarray(potential.marginal_rattlers(x, MARGINAL_OVERLAP_REL, rattlers), dtype=bool)
    if not marginal.any():
        return np.empty(0, dtype=np.int64)
    return np.flatnonzero(np.repeat(marginal, potential.dim)[potential.free_index])


def _to_free(v: np.ndarray, keep: np.ndarray, nfree: int) -> np.ndarray:
    """v over the free-DOF positions ``keep`` (a vector, or modes as columns), scattered into the free DOF (0
    elsewhere)."""
    out = np.zeros((nfree, *np.shape(v)[1:]))
    out[keep] = v
    return out


def _with_rattlers_following(H, keep: np.ndarray, held: np.ndarray):
    """H (dense or scipy.sparse) over the free-DOF positions ``keep`` when the rattler DOF ``held`` follow the
    rest, as _relax_marginal_rattlers makes them: the Schur complement H_kk - H_kh P H_hk, P the pseudo-inverse
    of the positive part of H_hh (the part that relaxation inverts). A rattler that only touches a backbone
    particle then adds no stiffness to it; with H_kk alone the model holds that particle on a spring to a rattler
    that in fact moves away, and near jamming P-RFO's trial steps raised max |grad V| on such particles until its
    trust radius collapsed (disks N = 1024, phi 0.86, string 0: particles 225 and 990, each touching a rattler at
    1e-5 of the median overlap)."""
    sparse_in = hasattr(H, "tocsr")
    H_k = H[keep] if sparse_in else None  # the kept rows, sliced once (8000 rows at N = 4096)
    H_kk = H_k[:, keep] if sparse_in else H[np.ix_(keep, keep)]
    held = np.asarray(held, dtype=np.int64)
    if held.size == 0:
        return H_kk
    H_hh = H[held][:, held] if sparse_in else H[np.ix_(held, held)]
    lam, V = np.linalg.eigh(H_hh.toarray() if sparse_in else H_hh)
    pos = lam > ZERO_REL * float(np.abs(lam).max())
    if not pos.any():
        return H_kk
    H_kh = H_k[:, held] if sparse_in else H[np.ix_(keep, held)]
    if sparse_in:
        touched = np.unique(H_kh.nonzero()[0])  # the kept DOF coupled to a held one: only they change
        C = np.asarray(H_kh[touched].toarray()) @ V[:, pos]
        correction = (C / lam[pos]) @ C.T
        rows, cols = np.meshgrid(touched, touched, indexing="ij")
        return (H_kk - sparse.csr_matrix((correction.ravel(), (rows.ravel(), cols.ravel())),
                                          shape=H_kk.shape)).tocsr()
    C = H_kh @ V[:, pos]
    return H_kk - (C / lam[pos]) @ C.T


def _relax_marginal_rattlers(potential, x, tol: float, held=()):
    """(x, energy, gf, gmax, gradient calls, their rows at x): the rattlers at x that only touch their
    neighbours moved back to touching, the rest held, by Newton steps on each one's own dim x dim Hessian block
    (its positive part, the contact normals' stiffness; the curvature -f/r across a contact is left alone) until
    their max |grad V| is below ``tol``. Near jamming the refinement's steps press the backbone onto such a rattler, and P-RFO, with
    it in the Hessian, descends along its tiny negative curvature until the contact opens and the quadratic
    model breaks (spheres N = 64 string 2: refinement after refinement stalled so; docs/engine.md). ``held``:
    the rows held out of the step that led to x, relaxed here too even if the step pressed the backbone into
    them so hard that they no longer only touch (disks N = 1024, phi 0.86, string 0: rattler 959)."""
    free = potential.free_index
    dim = potential.dim
    energy, gf, gmax, rattlers = potential.free_state(x)
    calls = 1
    held = np.asarray(held, dtype=np.int64)
    rows = _held_and_marginal(held, _marginal_rattler_rows(potential, x, rattlers))
    for _ in range(RELAX_MAX_ITER):
        if rows.size == 0 or np.max(np.abs(gf[rows])) <= tol:
            break
        # each particle's own block from its contacts alone (the full sparse Hessian, sliced, was 40 % of a
        # refinement's time at N = 4096, phi 0.86: 56 such rattlers, 4-8 Newton steps at every trial point);
        # a particle's free DOF are adjacent in the free-DOF order
        particles = free[rows[::dim]] // dim
        lam, V = np.linalg.eigh(potential.own_hessian_blocks(x, particles))  # (k, dim), (k, dim, dim)
        stiff = lam > ZERO_REL * np.abs(lam).max(axis=1, keepdims=True)
        along = np.einsum("kda,kd->ka", V, gf[rows].reshape(-1, dim))  # V^T g per particle
        along = np.divide(along, lam, out=np.zeros_like(along), where=stiff)
        step = -np.einsum("kda,ka->kd", V, along).reshape(-1)
        x = x.copy()
        x[free[rows]] += step
        energy, gf, gmax, rattlers = potential.free_state(x)
        calls += 1
        rows = _held_and_marginal(held, _marginal_rattler_rows(potential, x, rattlers))
    return x, energy, gf, gmax, calls, rows


def _held_and_marginal(held: np.ndarray, marginal: np.ndarray) -> np.ndarray:
    """np.union1d(held, marginal), sorted and unique; most points have neither, and union1d costs ~5 us even
    then (a refinement judges every trial point)."""
    if held.size == 0 and marginal.size == 0:
        return marginal
    return np.union1d(held, marginal)


def _evaluator(potential, tol: float, relax_rattlers: bool):
    """point -> (point, energy, gf, gmax, gradient calls, rows of the rattlers that only touch): how a
    refinement judges its start and trial points, relaxing those rattlers first when ``relax_rattlers``."""
    no_rows = np.empty(0, dtype=np.int64)

    def evaluate(point, held=no_rows):
        if relax_rattlers:
            return _relax_marginal_rattlers(potential, point, tol, held)
        return (point, *potential.free_state(point)[:3], 1, no_rows)

    return evaluate


class _PRFOStep:
    """Dense P-RFO: maximise along the Hessian mode that overlaps most with the followed direction, minimise
    (RFO shift) along all others, zero modes left alone."""

    def __init__(self, potential, max_negative: int | None = None) -> None:
        self.potential = potential
        self.hessian = _LazyEigen(potential)
        self.max_negative = max_negative
        self.n_negative = 0

    def __call__(self, x, gf, gmax, follow, rows=()):
        """``rows``: the free-DOF positions left out of the step (_marginal_rattler_rows at x)."""
        if len(rows) == 0:
            lam, V, _ = self.hessian.at(x, gmax)
            return self._step(lam, V, gf, follow)
        keep = np.setdiff1d(np.arange(gf.size), rows)
        lam, V = self.hessian.of_block(x, keep, rows)
        step, followed = self._step(lam, V, gf[keep], None if follow is None else follow[keep])
        if step is None:
            return None, follow
        return _to_free(step, keep, gf.size), _to_free(followed, keep, gf.size)

    def _step(self, lam, V, gf, follow):
        self.n_negative = _count_negative(lam)
        if self.max_negative is not None and self.n_negative > self.max_negative:
            return None, follow
        F = V.T @ gf
        k = 0 if follow is None else int(np.argmax(np.abs(V.T @ follow)))
        follow = V[:, k] * np.sign(V[:, k] @ follow) if follow is not None else V[:, k]
        return V @ _prfo_coefficients(lam, F, k), follow


@numba.njit(cache=True)
def _count_negative(lam):
    tol = compiled_zero_threshold(lam)
    n = 0
    for i in range(lam.shape[0]):
        n += lam[i] < -tol
    return n


@numba.njit(cache=True)
def _prfo_coefficients(lam, F, k):
    """The P-RFO step in the eigenbasis (lam, F = V^T g): maximise along mode k (shift lam_p), minimise along
    every other mode that is not a zero mode (the RFO shift of those modes), zero modes left alone. A P-RFO
    iteration called it from numpy, ~60 us of small array operations on paper24, as much as its Hessian."""
    tol = compiled_zero_threshold(lam)
    n = lam.shape[0]
    coef = np.zeros(n)
    lam_p = 0.5 * lam[k] + 0.5 * math.sqrt(lam[k] ** 2 + 4.0 * F[k] ** 2)
    denom_k = lam[k] - lam_p
    coef[k] = -F[k] / denom_k if denom_k != 0.0 else 0.0
    # the active modes (not k, not zero) gathered by a plain loop: boolean-mask indexing made this function's
    # compiled code ~5x larger and its first compilation seconds longer
    active = np.empty(n, dtype=np.int64)
    n_active = 0
    for i in range(n):
        if i != k and abs(lam[i]) > tol:
            active[n_active] = i
            n_active += 1
    if n_active:
        lam_a = np.empty(n_active)
        F_a = np.empty(n_active)
        for j in range(n_active):
            lam_a[j] = lam[active[j]]
            F_a[j] = F[active[j]]
        lam_n = _lowest_rfo_shift(lam_a, F_a)
        for j in range(n_active):
            coef[active[j]] = -F_a[j] / (lam_a[j] - lam_n)
    return coef


class _SparseBlock:
    """The sparse free-DOF Hessian at x restricted to the backbone (rattler DOF with ~0 rows removed), factored
    at -zero_tol: solves with H + zero_tol I (a Levenberg shift of 1e-9 lambda_max, which keeps rigid
    translations and other zero modes finite) and the exact count of eigenvalues below -zero_tol."""

    def __init__(self, potential, x, left_out=(), H=None) -> None:
        """``H``: the sparse free-DOF Hessian at x, when the caller has it."""
        H = potential.hessian_sparse(x) if H is None else H
        self.lam_max = spectral_radius(H)
        self.zero_tol = ZERO_REL * self.lam_max
        bb = backbone(potential, x, H, rows_only=True)
        self.keep = np.setdiff1d(bb.keep, left_out) if len(left_out) else bb.keep
        self.H = H if self.keep.size == H.shape[0] else _with_rattlers_following(H, self.keep, left_out)
        self.shifted = ShiftedFactor(self.H, -self.zero_tol)

    def lowest(self, k: int, guess: float | None = None, start: np.ndarray | None = None,
               slice_on_miss: bool = False):
        """The max(k, n_negative + 1) lowest eigenpairs of the block (Lanczos from ``start``, over the free DOF,
        when given; ``slice_on_miss``: see spectral.lowest_eigenpairs)."""
        if start is not None:
            start = start[self.keep]
            start = start if np.any(start) else None
        lam, V, _ = lowest_eigenpairs(self.H, k, self.zero_tol, self.lam_max, self.shifted, guess, MODE_REL_TOL,
                                      start, slice_on_miss)
        return lam, V

    def to_free(self, v: np.ndarray, nfree: int) -> np.ndarray:
        return _to_free(v, self.keep, nfree)


class _MinModeStep:
    """Sparse min-mode following: a Newton step on H with the curvature of the lowest modes reset, the followed
    one (most overlap with the previous mode / the tangent, among the max(FOLLOW_MODES, n_negative + 1) lowest)
    to -|lambda| and every other computed one to +|lambda|, i.e. s = -M^-1 g with
    M = H + sum_i (c_i - lambda_i) v_i v_i^T, where M^-1 g = H^-1 g + sum_i (1/c_i - 1/lambda_i) (v_i . g) v_i: one sparse solve and a few eigenpairs. (For a
    followed mode with lambda > 0 this is M = H - 2 lambda v v^T; a followed mode that is already negative is
    left as it is, since flipping it would step downhill along it.) The factorisation and modes are reused while
    the gradient falls LAZY_GRAD_DROP x per step, as in the dense P-RFO."""

    def __init__(self, potential, max_negative: int | None = None) -> None:
        self.potential = potential
        self.left_out = np.empty(0, dtype=np.int64)
        self.block = None
        self.previous_gmax = np.inf
        self.guess = None
        self.max_negative = max_negative
        self.n_negative = 0

    def __call__(self, x, gf, gmax, follow, left_out=()):
        """``left_out``: the free-DOF positions left out of the block and the step."""
        nfree = self.potential.nfree
        left_out = np.asarray(left_out, dtype=np.int64)
        changed = not np.array_equal(left_out, self.left_out)
        self.left_out = left_out
        if self.block is None or changed or gmax > self.previous_gmax / LAZY_GRAD_DROP:
            self.block = None  # its factor (13+ MB at N = 4096) is freed before the next one is made
            self.block = _SparseBlock(self.potential, x, left_out)
            self.n_negative = self.block.shifted.n_below  # exact, before any eigensolve
            if self.max_negative is not None and self.n_negative > self.max_negative:
                self.block = None
                return None, follow
            self.lam, self.V = self.block.lowest(FOLLOW_MODES, self.guess, follow)
            self.guess = float(self.lam[0])
        self.previous_gmax = gmax
        b, lam, V = self.block, self.lam, self.V
        gb = gf[b.keep]
        k = 0 if follow is None else int(np.argmax(np.abs(V.T @ follow[b.keep])))
        v = V[:, k]
        if follow is not None and v @ follow[b.keep] < 0.0:
            v = -v
        step = -b.shifted.solve(gb)
        for i in range(lam.size):
            if abs(lam[i]) <= b.zero_tol:
                continue  # a zero mode: the gradient has no component there to follow
            target = -abs(lam[i]) if i == k else abs(lam[i])
            step -= (1.0 / target - 1.0 / (lam[i] + b.zero_tol)) * float(V[:, i] @ gb) * V[:, i]
        return b.to_free(step, nfree), b.to_free(v, nfree)


def negative_modes(potential, x, sparse: bool | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(eigenvalues, unit modes over the free DOF as columns) of every Hessian mode below the zero threshold at x,
    ascending: dense below the sparse crossover, else the backbone block's inertia and shift-invert Lanczos."""
    use = use_sparse(potential) if sparse is None else bool(sparse)
    if not use:
        lam, V = eigh(potential.hessian(x))
        neg = lam < -zero_threshold(lam)
        return lam[neg], V[:, neg]
    block = _SparseBlock(potential, x)
    n_neg = block.shifted.n_below
    if n_neg == 0:
        return np.empty(0), np.empty((potential.nfree, 0))
    lam, V = block.lowest(n_neg)
    keep = lam < -block.zero_tol
    return lam[keep], block.to_free(V[:, keep], potential.nfree)


def refine_saddle(potential, x0, tangent, tol: float, trust: float, max_trust: float, max_iter: int = 100,
                  max_distance: float | None = None, sparse: bool | None = None,
                  max_negative: int | None = None, stall_trust: float | None = None,
                  relax_rattlers: bool = False) -> Refinement:
    """Saddle refinement with mode following until max |grad V| over free DOF <= tol: dense P-RFO (maximise along
    the Hessian mode that overlaps most with ``tangent``, then with the previously followed mode; minimise along
    all others) below the sparse crossover, sparse min-mode following above it (``sparse`` forces either). The
    step is controlled by a trust radius (start ``trust``, at most ``max_trust``). ``max_negative``: stop (not
    converged) at a point with more negative Hessian modes than that, a hand-off too far from an index-1 region
    (sparse: counted by the inertia before any eigensolve; at N = 4096 such an iteration costs 1-2 s).
    ``stall_trust``: stop (not converged) once the trust radius is below that fraction of ``trust``. Next to a
    higher-index point P-RFO can sit in a fixed point where every step raises max |grad V| and only halves the
    trust radius: on paper24 and the walled Hertzian scene such refinements shrank it monotonically to 1e-9 and
    used 55 % of the refinement time running to max_iter, while every converging one kept it above 5e-3. It
    also stops once the trust radius is below WALK_AWAY_TRUST * stall_trust of its start while max |grad V| is
    WALK_AWAY_RISE times its lowest so far: the steps are walking away from the stationary point they had
    approached (docs/engine.md: no converging refinement of the scene table did both).
    ``relax_rattlers``: at the start and at every trial point, rattlers that only touch their neighbours are
    relaxed back to touching (_relax_marginal_rattlers) before the point is judged, and the step is taken on the
    rest of the DOF.
    """
    free = potential.free_index
    x = np.array(x0, dtype=np.float64)
    follow = np.asarray(tangent, dtype=np.float64)[free].copy()
    nrm = np.linalg.norm(follow)
    follow = follow / nrm if nrm > 0 else None

    evaluate = _evaluator(potential, tol, relax_rattlers)
    x, energy, gf, gmax, calls, rows = evaluate(x)
    best = gmax  # the lowest max |grad V| so far
    use = use_sparse(potential) if sparse is None else bool(sparse)
    propose = (_MinModeStep if use else _PRFOStep)(potential, max_negative)
    trust0 = float(trust)
    for it in range(max_iter):
        done = _stop(x, energy, gmax, it, calls, tol)
        if done is not None:
            return done
        try:
            step, follow = propose(x, gf, gmax, follow, rows)
        except SpectralError as exc:
            return Refinement(False, x, energy, gmax, it, calls, f"sparse spectrum: {exc}", stop=Stop.SPECTRUM)
        if step is None:
            return Refinement(False, x, energy, gmax, it, calls,
                              f"{propose.n_negative} negative Hessian modes > max_negative = {max_negative}",
                              stop=Stop.MAX_NEGATIVE)
        length = float(np.linalg.norm(step))
        if length > trust:
            step *= trust / length
            length = trust
        while True:
            x_try = x.copy()
            x_try[free] += step
            x_try, e_try, g_try, gmax_try, c, rows_try = evaluate(x_try, rows)
            calls += c
            if np.isfinite(gmax_try) and gmax_try <= 2.0 * gmax:
                break
            trust = 0.25 * length
            step *= 0.25
            length *= 0.25
            if length < TRUST_COLLAPSE_REL * trust0:
                return Refinement(False, x, energy, gmax, it, calls, "trust radius collapsed", stop=Stop.TRUST_COLLAPSED)
        if gmax_try < gmax and length >= 0.99 * trust:
            trust = min(2.0 * trust, max_trust)
        elif gmax_try >= gmax:
            trust = max(0.5 * length, TRUST_FLOOR_REL * trust0)
        x, energy, gf, gmax, rows = x_try, e_try, g_try, gmax_try, rows_try
        if max_distance is not None and np.linalg.norm(potential.displacement(x, x0)) > max_distance:
            return Refinement(False, x, energy, gmax, it + 1, calls, "refinement moved beyond max_distance",
                              stop=Stop.MAX_DISTANCE)
        best = min(best, gmax)
        if stall_trust is not None and gmax > tol:
            if trust < stall_trust * trust0:
                return Refinement(False, x, energy, gmax, it + 1, calls,
                                  f"stalled: trust radius {trust / trust0:.2g} of its start, max |grad V| = "
                                  f"{gmax:.3g}", stop=Stop.STALLED)
            if trust < WALK_AWAY_TRUST * stall_trust * trust0 and gmax > WALK_AWAY_RISE * best:
                return Refinement(False, x, energy, gmax, it + 1, calls,
                                  f"stalled: trust radius {trust / trust0:.2g} of its start and max |grad V| = "
                                  f"{gmax:.3g}, {gmax / best:.2g}x its lowest ({best:.3g})", stop=Stop.STALLED)
    return _after_max_iter(x, energy, gmax, max_iter, calls, tol)


def _dense_newton(potential, x, gf, left_out=()):
    """(step over the free DOF, lowest mode over the free DOF or None): Newton by Cholesky (rattler rows, all
    zero, left out), ~20x cheaper than an eigendecomposition; only when it fails (a negative or a zero mode
    outside the rattlers) is the spectrum looked at. A step of None means negative curvature. ``left_out``:
    free-DOF positions left out of the Hessian and the step."""
    H = potential.hessian(x)
    if len(left_out):
        keep = np.setdiff1d(np.arange(gf.size), left_out)
        step, low = _dense_newton_on(_with_rattlers_following(H, keep, left_out), gf[keep])
        if step is None:
            return None, _to_free(low, keep, gf.size)
        return _to_free(step, keep, gf.size), None
    return _dense_newton_on(H, gf)


def _dense_newton_on(H, gf):
    step, positive_definite = newton_step(H, gf)
    if positive_definite:
        return step, None
    lam, V = eigh(H)
    thr = zero_threshold(lam)
    if np.any(lam < -thr):
        return None, V[:, 0]
    F = V.T @ gf
    pos = lam > thr
    return V[:, pos] @ (-F[pos] / lam[pos]), None


def _sparse_newton(potential, x, gf, left_out=()):
    """As _dense_newton, on the sparse backbone block: the inertia of the factorisation at -zero_tol tells a
    negative curvature (then the lowest mode by shift-invert Lanczos), else its solve is the Newton step."""
    block = _SparseBlock(potential, x, left_out)
    if block.shifted.n_below > 0:
        lam, V = block.lowest(1)
        return None, block.to_free(V[:, 0], potential.nfree)
    return block.to_free(-block.shifted.solve(gf[block.keep]), potential.nfree), None


def refine_minimum(potential, x0, tol: float, trust: float, max_iter: int = 50,
                   sparse: bool | None = None, relax_rattlers: bool = False) -> Refinement:
    """Newton steps on the free-DOF Hessian (zero modes left alone) with a trust radius and backtracking, until
    max |grad V| <= tol; dense (Cholesky) below the sparse crossover, a sparse factorisation above it. At a
    negative curvature it stops, not converged, with ``stop`` = Stop.NEGATIVE_CURVATURE and the lowest mode in
    ``mode``, so the caller can step off along it. ``relax_rattlers``: as in refine_saddle, rattlers that only
    touch are relaxed at every trial point and left out of the Newton step (disks N = 1024, phi = 0.9, string
    2: the descent from the saddle met the negative curvature of such a rattler three times and gave up)."""
    free = potential.free_index
    x = np.array(x0, dtype=np.float64)
    evaluate = _evaluator(potential, tol, relax_rattlers)
    x, energy, gf, gmax, calls, rows = evaluate(x)
    use = use_sparse(potential) if sparse is None else bool(sparse)
    for it in range(max_iter):
        done = _stop(x, energy, gmax, it, calls, tol)
        if done is not None:
            return done
        try:
            step, low = (_sparse_newton if use else _dense_newton)(potential, x, gf, rows)
        except SpectralError as exc:
            return Refinement(False, x, energy, gmax, it, calls, f"sparse spectrum: {exc}", stop=Stop.SPECTRUM)
        if step is None:
            mode = np.zeros(potential.ndof)
            mode[free] = low / np.linalg.norm(low)
            return Refinement(False, x, energy, gmax, it, calls, "negative curvature", mode,
                              stop=Stop.NEGATIVE_CURVATURE)
        length = float(np.linalg.norm(step))
        if length > trust:
            step *= trust / length
        for _ in range(30):
            x_try = x.copy()
            x_try[free] += step
            x_try, e_try, g_try, gmax_try, c, rows_try = evaluate(x_try, rows)
            calls += c
            # accept a step that lowers the gradient (near the minimum the energy change is below rounding)
            if np.isfinite(gmax_try) and (gmax_try < gmax or e_try < energy - 1e-12 * abs(energy)):
                break
            step *= 0.5
        else:
            return Refinement(False, x, energy, gmax, it, calls, "no Newton step reduced the gradient",
                              stop=Stop.NO_DESCENT_STEP)
        x, energy, gf, gmax, rows = x_try, e_try, g_try, gmax_try, rows_try
    return _after_max_iter(x, energy, gmax, max_iter, calls, tol)


# Tangent-space relaxation (hybrid eigenvector-following: Munro & Wales, Phys. Rev. B 59, 3969 (1999); pele's
# FindTransitionState). Near jamming at large N the point a climb hands off sits off the saddle along extended
# soft modes: disks N = 4096, phi 0.86, the last hand-off of string 0 has lambda_2 = 1.15e-6 lambda_max spread
# over 3300 particles, along which the quadratic model puts the saddle 1.2 dist_ext away, where the contacts
# have changed. The trust-radius refinements judge steps by max |grad V|, which anharmonic steps along such a
# mode raise, so they walk away (ninth session). Here the energy itself is the merit in the space orthogonal to
# the followed mode: L-BFGS, whose curvature pairs pick up the soft directions the gradient flow relaxes only at
# their rate, minimises there between uphill steps along the mode.
TANGENT_MAX_OUTER = 80  # uphill steps (each followed by one tangent-space relaxation)
TANGENT_MAX_ITER = 200  # L-BFGS iterations per relaxation
TANGENT_MEMORY = 10  # L-BFGS curvature pairs
TANGENT_REDUCTION = 0.1  # a relaxation stops once the tangent gradient's max is this fraction of max |grad V|
# ... or once it has moved this many uphill steps' lengths: the mode is refreshed at least that often. Measured
# from the five failed hand-off points of disks N = 4096, phi 0.86 (strings 0 and 1) that stopped neither on
# max_negative: unbounded (the relaxation runs on along soft modes the mode was not refreshed for) converged
# from 2 of the 5; bounds of 2, 5 and 10 steps from 3 each, 5 from the lowest-gradient point of both strings (the
# one the rescue starts from); the other runs walked beyond 4 dist_ext or ran out of iterations.
TANGENT_MOVE_STEPS = 5.0
ARMIJO = 1e-4  # sufficient decrease of the energy along an L-BFGS direction
MAX_BACKTRACKS = 30  # halvings of an L-BFGS step (2^-30: a direction that is not downhill at any length)
INVERSE_ITERATIONS = 3  # inverse-iteration solves refreshing the followed mode
MODE_SHIFT = 1.1  # inverse iteration's shift: this multiple of the followed mode's last eigenvalue
MODE_RESIDUAL_REL = 1e-2  # an inverse-iteration mode is kept when |H v - lambda v| <= this * |lambda|
MODE_OVERLAP = 0.8  # ... and it overlaps the previous mode at least this much (else the Lanczos modes are used)
HANDOVER_REL = 1e-2  # the relaxation hands over to refine_saddle once max |grad V| is this fraction of its start


@dataclass(frozen=True)
class _Mode:
    """The followed Hessian mode: unit vector over the free DOF, its curvature at the current point, and the
    last negative eigenvalue it had (None before any: the shift of its refreshes)."""
    v: np.ndarray
    lam: float
    shift: float | None = None


def _lowest_modes(potential, x, start: np.ndarray, H=None):
    """(eigenvalues, modes over the free DOF as columns) of the lowest few free-DOF Hessian modes at x (``H``:
    the sparse free-DOF Hessian at x, when the caller has it)."""
    if not use_sparse(potential):
        lam, V = eigh(potential.hessian(x))
        k = min(lam.size, FOLLOW_MODES + _count_negative(lam))
        return lam[:k], V[:, :k]
    block = _SparseBlock(potential, x, H=H)
    lam, V = block.lowest(FOLLOW_MODES, start=start, slice_on_miss=True)  # the rescue's last chance (string 7)
    return lam, block.to_free(V, potential.nfree)


def _refreshed_mode(potential, x, mode: _Mode, H) -> _Mode | None:
    """The followed mode at x by a few inverse iterations shifted just below its last (negative) eigenvalue
    (``H``: the sparse free-DOF Hessian at x): one factorisation instead of the Lanczos run over every negative
    mode (marginal rattlers add tens of them near jamming). None when it does not converge onto a mode
    overlapping the last one."""
    try:
        F = ShiftedFactor(H, MODE_SHIFT * mode.shift)
    except SpectralError:
        return None
    w = mode.v
    for _ in range(INVERSE_ITERATIONS):
        w = F.solve(w)
        w = w / np.linalg.norm(w)
    Hw = H @ w
    lam = float(w @ Hw)
    if (lam >= 0.0 or np.linalg.norm(Hw - lam * w) > MODE_RESIDUAL_REL * abs(lam)
            or abs(float(w @ mode.v)) < MODE_OVERLAP):
        return None
    return _Mode(w if w @ mode.v > 0 else -w, lam, lam)


def _followed_mode(potential, x, mode: _Mode) -> _Mode:
    """The mode at x that continues ``mode``: among the lowest few the one overlapping it most. When that one
    has positive curvature (the negative mode has been relaxed away, or not reached yet) the last negative
    direction is kept, so the uphill steps go on along it instead of climbing the softest positive mode."""
    # the sparse Hessian at x, built once for the refresh and whatever follows it
    H = potential.hessian_sparse(x) if use_sparse(potential) and mode.shift is not None else None
    refreshed = None if H is None else _refreshed_mode(potential, x, mode, H)
    if refreshed is not None:
        return refreshed
    try:
        lam, V = _lowest_modes(potential, x, mode.v, H)
    except SpectralError:
        if mode.shift is None:
            raise
        # the certified lowest modes (every negative one: marginal rattlers too) failed; the few nearest the
        # followed eigenvalue are enough to follow it (check_saddle certifies the index of what is found)
        lam, V = nearest_eigenpairs(H, FOLLOW_MODES, ShiftedFactor(H, MODE_SHIFT * mode.shift), MODE_REL_TOL,
                                    mode.v)
    k = int(np.argmax(np.abs(V.T @ mode.v)))
    if lam[k] > 0.0 and mode.shift is not None:
        return _Mode(mode.v, float(lam[k]), mode.shift)
    v = V[:, k] if V[:, k] @ mode.v >= 0 else -V[:, k]
    return _Mode(v, float(lam[k]), float(lam[k]) if lam[k] < 0.0 else mode.shift)


def _energy_free_gradient(potential, x):
    """(energy, gradient over the free DOF): no rattler mask, which costs 6x the gradient at N = 4096."""
    energy, g = potential.energy_gradient(x)
    return energy, g[potential.free_index]


def _relax_tangent(potential, x, v: np.ndarray, max_iter: int, gtol: float, max_step: float,
                   max_move: float = np.inf):
    """L-BFGS on the energy over the free DOF orthogonal to the unit vector v (Armijo backtracking, steps at
    most max_step) until the tangent gradient's max is <= gtol or x has moved max_move: (x, energy and free
    gradient there, gradient calls)."""
    free = potential.free_index
    x_start = x
    energy, gf = _energy_free_gradient(potential, x)
    calls = 1
    gp = gf - (gf @ v) * v
    S, Y = [], []
    for _ in range(max_iter):
        if np.max(np.abs(gp)) <= gtol:
            break
        q = gp.copy()
        alphas = []
        for s, y in zip(reversed(S), reversed(Y)):
            a = (s @ q) / (y @ s)
            alphas.append(a)
            q -= a * y
        if S:
            q *= (S[-1] @ Y[-1]) / (Y[-1] @ Y[-1])
        else:
            q *= 0.1 * max_step / np.linalg.norm(gp)  # no curvature yet: a short steepest-descent step
        for (s, y), a in zip(zip(S, Y), reversed(alphas)):
            q += s * (a - (y @ q) / (y @ s))
        d = -(q - (q @ v) * v)
        slope = float(d @ gp)
        if not slope < 0.0:  # the curvature pairs point uphill: restart from steepest descent
            d = -gp * (0.1 * max_step / np.linalg.norm(gp))
            slope = float(d @ gp)
            S.clear()
            Y.clear()
        length = float(np.linalg.norm(d))
        if length > max_step:
            d *= max_step / length
            slope *= max_step / length
        t = 1.0
        for _ in range(MAX_BACKTRACKS):
            x_try = x.copy()
            x_try[free] += t * d
            e_try, g_try = _energy_free_gradient(potential, x_try)
            calls += 1
            if e_try <= energy + ARMIJO * t * slope:
                break
            t *= 0.5
        else:
            break  # no decrease along d at any length: nothing left to gain here
        gp_try = g_try - (g_try @ v) * v
        s, y = t * d, gp_try - gp
        if s @ y > 0.0:
            S.append(s)
            Y.append(y)
            if len(S) > TANGENT_MEMORY:
                S.pop(0)
                Y.pop(0)
        x, energy, gf, gp = x_try, e_try, g_try, gp_try
        if np.linalg.norm(x[free] - x_start[free]) > max_move:
            break
    return x, energy, gf, calls


def relax_to_saddle(potential, x0, tangent, step: float, max_distance: float,
                    max_outer: int = TANGENT_MAX_OUTER) -> Refinement:
    """Hybrid eigenvector-following from x0 towards an index-1 saddle: each iteration refreshes the followed
    Hessian mode (first: the one overlapping ``tangent`` most), steps uphill along it (the eigenvector-following
    step, at most ``step``) and minimises the energy over the orthogonal complement (_relax_tangent). Converged
    once max |grad V| is HANDOVER_REL of its value at x0 (refine_saddle finishes from there, quadratically); not
    converged beyond ``max_distance`` of x0, at a non-finite gradient, or after ``max_outer`` iterations."""
    free = potential.free_index
    x = np.array(x0, dtype=np.float64)
    v = np.asarray(tangent, dtype=np.float64)[free]
    nrm = float(np.linalg.norm(v))
    if not nrm > 0.0:
        raise ValueError("relax_to_saddle needs a non-zero tangent over the free DOF")
    mode = _Mode(v / nrm, 1.0)  # no negative curvature known yet: the first refresh computes the lowest modes
    energy, gf = _energy_free_gradient(potential, x)
    gmax = float(np.max(np.abs(gf)))
    calls = 1
    target = HANDOVER_REL * gmax
    for it in range(max_outer):
        if not np.isfinite(gmax):
            return Refinement(False, x, energy, gmax, it, calls, "non-finite gradient", stop=Stop.NON_FINITE)
        if gmax <= target:
            full = np.zeros_like(x)
            full[free] = mode.v
            return Refinement(True, x, energy, gmax, it, calls, "relaxed to the hand-over gradient", mode=full)
        try:
            mode = _followed_mode(potential, x, mode)
        except SpectralError as exc:
            return Refinement(False, x, energy, gmax, it, calls, f"sparse spectrum: {exc}", stop=Stop.SPECTRUM)
        gv = float(gf @ mode.v)
        if mode.lam < 0.0:  # the eigenvector-following step: bounded by |gv / lambda| and by step
            h = 2.0 * gv / (abs(mode.lam) * (1.0 + math.sqrt(1.0 + 4.0 * gv * gv / (mode.lam * mode.lam))))
        else:
            h = math.copysign(step, gv)
        x = x.copy()
        x[free] += min(max(h, -step), step) * mode.v
        x, energy, gf, c = _relax_tangent(potential, x, mode.v, TANGENT_MAX_ITER,
                                          TANGENT_REDUCTION * max(abs(gv), gmax), step, TANGENT_MOVE_STEPS * step)
        calls += c
        gmax = float(np.max(np.abs(gf)))
        if np.linalg.norm(potential.displacement(x, x0)) > max_distance:
            return Refinement(False, x, energy, gmax, it + 1, calls, "relaxation moved beyond max_distance",
                              stop=Stop.MAX_DISTANCE)
    return Refinement(False, x, energy, gmax, max_outer, calls,
                      f"{max_outer} relaxations, max |grad V| = {gmax:.3g}", stop=Stop.MAX_ITER)

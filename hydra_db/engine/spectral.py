"""Sparse spectral tools for large free-DOF Hessians: inertia by factorisation, lowest eigenpairs, and the
backbone block on which the index and the zero modes are counted.

Inertia. SuperLU with diagonal pivoting only (``diag_pivot_thresh=0``, symmetric ordering, no equilibration)
factors P (H - sigma I) P^T = L U with L unit lower triangular; for a symmetric matrix U = D L^T, so
P (H - sigma I) P^T = L D L^T is a congruence and, by Sylvester's law of inertia, the number of negative
entries of D = diag(U) is exactly the number of eigenvalues of H below sigma. No eigensolver is involved, so
no negative eigenvalue can be missed; the factor is checked to really be symmetric-pivoted (perm_r == perm_c).
The same factor gives log|det(H - sigma I)| and the solves of shift-invert Lanczos.

Lowest eigenpairs. Shift-invert Lanczos (ARPACK) returns the eigenvalues nearest the shift; the inertia
certifies that they are the lowest ones (lowest_eigenpairs).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.sparse.linalg import ArpackNoConvergence, LinearOperator, eigsh, splu


def _glibc():
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        return libc if hasattr(libc, "malloc_trim") and hasattr(libc, "mallopt") else None
    except OSError:  # not glibc (macOS, musl): nothing to tune or release this way
        return None


_GLIBC = _glibc()
_MALLOC_TRIM = None if _GLIBC is None else _GLIBC.malloc_trim

# glibc's M_MMAP_THRESHOLD, fixed at this many bytes. Left alone, glibc raises the threshold to the size of each
# mmapped block freed (up to 32 MB), so after the first SuperLU factor (13+ MB at N = 4096, in blocks of a few MB)
# is freed, the next factors are placed in the heap, whose freed gaps the process keeps. Fixed, every block this
# large is mapped and handed back when freed. Disks N = 4096, phi 0.86, strings 0-7 in one process: peak RSS
# 283 -> 262 MB, 203 MB after each string, CPU 0.97x (two processes side by side, 2026-12-24). A fresh mapping
# costs page faults: one factorisation alone takes 1.05-1.15x as long (0.25 MB: 1.2-1.3x, and 1.4x a whole string
# in an earlier session), which the strings' CPU did not show. Not set when the user set MALLOC_MMAP_THRESHOLD_
# (glibc reads it at start-up).
MMAP_THRESHOLD_BYTES = 2 * 1024 * 1024
_M_MMAP_THRESHOLD = -3  # mallopt's parameter number (malloc.h)


def _fix_mmap_threshold() -> bool:
    if _GLIBC is None or "MALLOC_MMAP_THRESHOLD_" in os.environ:
        return False
    return bool(_GLIBC.mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES))


MMAP_THRESHOLD_FIXED = _fix_mmap_threshold()


def release_heap() -> None:
    """Hand the heap memory that freed factorisations left behind back to the system (glibc's malloc_trim; a
    no-op elsewhere). SuperLU allocates each factor in many blocks; freed, they fragment glibc's heap, and the
    next factors are placed beside the gaps: disks N = 4096, phi 0.86, string 0 peaked 20 MB higher with each
    of its failed refinements (241 -> 303 MB over three, 341 MB over the climb), 238 MB with the heap trimmed."""
    if _MALLOC_TRIM is not None:
        _MALLOC_TRIM(0)


class SpectralError(RuntimeError):
    """A sparse factorisation or eigensolve that cannot be trusted (singular pivot, unsymmetric pivoting,
    inconsistent counts)."""


class ShiftedFactor:
    """LDL^T-equivalent factorisation of H - sigma I: ``n_below`` (eigenvalues of H below sigma, exact),
    ``logabsdet`` (sum of ln|lambda_i - sigma|) and ``solve``."""

    def __init__(self, H, sigma: float) -> None:
        n = H.shape[0]
        A = sparse.csc_matrix(H - sigma * sparse.identity(n, format="csc"), dtype=np.float64)
        try:
            lu = splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                      options=dict(SymmetricMode=True, Equil=False))
        except RuntimeError as exc:  # "Factor is exactly singular"
            raise SpectralError(f"factorisation at shift {sigma:.3g} failed: {exc}") from None
        if not np.array_equal(lu.perm_r, lu.perm_c):
            raise SpectralError(f"factorisation at shift {sigma:.3g} pivoted off the diagonal")
        d = lu.U.diagonal()
        if not (np.all(np.isfinite(d)) and np.all(d != 0.0)):
            raise SpectralError(f"zero or non-finite pivot at shift {sigma:.3g}")
        self.sigma = float(sigma)
        self.n = n
        self.n_below = int(np.count_nonzero(d < 0.0))
        self.logabsdet = float(np.sum(np.log(np.abs(d))))
        self._lu = lu

    def solve(self, b: np.ndarray) -> np.ndarray:
        return self._lu.solve(np.asarray(b, dtype=np.float64))

    def operator(self) -> LinearOperator:
        return LinearOperator((self.n, self.n), matvec=self.solve, dtype=np.float64)


# ARPACK's start vector, fixed so that results are reproducible (generic: not orthogonal to any mode in practice)
def _start_vector(n: int) -> np.ndarray:
    return 1.0 + 0.01 * ((np.arange(n) * 7919) % 13)


MAX_SHIFT_TRIES = 60  # doublings of the shift below the lowest eigenvalue: from -zero_tol to -lam_max takes ~30


def nearest_eigenpairs(H, k: int, F: ShiftedFactor, rel_tol: float,
                       start: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """The k eigenpairs of H nearest F's shift (ascending), by shift-invert Lanczos on F's solves, to relative
    accuracy ``rel_tol`` (ARPACK's default, machine precision, cost 300 solves per call at N = 4096 against
    tens), started from ``start`` (e.g. the mode of the last iteration) when given. SpectralError when ARPACK
    does not converge."""
    v0 = _start_vector(H.shape[0]) if start is None else np.asarray(start, dtype=np.float64)
    try:
        vals, vecs = eigsh(H, k=k, sigma=F.sigma, which="LM", OPinv=F.operator(), v0=v0, tol=rel_tol)
    except ArpackNoConvergence as exc:  # a RuntimeError no caller catches: it ended the climb with a traceback
        raise SpectralError(f"Lanczos at shift {F.sigma:.3g} did not converge ({exc})") from None
    order = np.argsort(vals)
    return vals[order], vecs[:, order]


def _below_the_window(H, k: int, n_neg: int, zero_tol: float, below: ShiftedFactor, rel_tol: float, start, near):
    """The k lowest eigenpairs from ``near`` (the k nearest -zero_tol, which hold every eigenvalue in their window
    around it) and the negative ones they missed, all below that window: only those are computed from ``below``
    (a shift below the spectrum). None when that does not hold together. Asked for all k lowest at once, the
    run below the spectrum must also tell the negative eigenvalues next to zero from the positive soft modes,
    which the far shift maps next to each other; at a disks N = 4096, phi 0.86 ridge (46 negative modes, 34 of
    them nearest -zero_tol) it took 630 solves, and where it came back short, the rescue of the string had to
    give up (string_seed(1, 7): 11 found, 14 counted)."""
    vals, vecs = near
    missing = n_neg - int(np.count_nonzero(vals < -zero_tol))
    if not 0 < missing < k:
        return None
    low, low_vecs = nearest_eigenpairs(H, missing, below, rel_tol, start)
    if not (np.all(low < -zero_tol) and float(np.max(low)) < float(np.min(vals))):
        return None  # not strictly below the window: the first run did not hold all of it
    both, both_vecs = np.concatenate([low, vals]), np.concatenate([low_vecs, vecs], axis=1)
    order = np.argsort(both, kind="stable")[:k]
    return both[order], both_vecs[:, order]


def _recover(H, k: int, n_neg: int, zero_tol: float, at_zero_tol: ShiftedFactor, below: ShiftedFactor, rel_tol: float,
             start, near):
    """The k lowest eigenpairs after the run below the spectrum came back short: from the k nearest -zero_tol
    (computed here if the caller skipped that run) and _below_the_window; None if that fails too."""
    try:
        if near is None:
            near = nearest_eigenpairs(H, k, at_zero_tol, rel_tol, start)
            if int(np.count_nonzero(near[0] < -zero_tol)) == n_neg:
                return near
        return _below_the_window(H, k, n_neg, zero_tol, below, rel_tol, start, near)
    except SpectralError:
        return None


def lowest_eigenpairs(H, k: int, zero_tol: float, lam_scale: float, at_zero_tol: ShiftedFactor,
                      guess: float | None = None, rel_tol: float = 1e-10,
                      start: np.ndarray | None = None,
                      slice_on_miss: bool = False) -> tuple[np.ndarray, np.ndarray, int]:
    """The k' = max(k, n_negative + 1) lowest eigenpairs of H (ascending) and the exact number n_negative of
    eigenvalues below -zero_tol (the inertia of ``at_zero_tol``, the factor of H + zero_tol I).

    First the k' eigenpairs nearest -zero_tol: when they hold all n_negative eigenvalues below -zero_tol (the
    inertia says how many there are), the rest of them are the lowest ones above it, so they are the k' lowest
    (certified). Otherwise the shift is moved below the spectrum (from twice the distance of the furthest one
    found, doubled until the inertia below the shift is 0) and the k' nearest to it are the k' lowest. A
    ``guess`` of the lowest eigenvalue below -zero_tol, where there are negative ones, starts there at once
    (1.25 ``guess``). ``rel_tol``: Lanczos accuracy; ``start``: its start vector. ``slice_on_miss``: where the
    run below the spectrum finds fewer negative eigenvalues than the inertia counts, compute only the ones the
    run nearest -zero_tol missed (_below_the_window) before giving up. Only the tangent-space rescue asks for
    it: elsewhere the changed rounding of a spectrum that would have been found anyway sends strings near
    jamming down other paths (docs/engine.md)."""
    n = H.shape[0]
    n_neg = at_zero_tol.n_below
    k = max(1, min(max(k, n_neg + 1), n - 1))
    near = None  # the k nearest -zero_tol, when they were computed and missed some negative ones
    if n_neg > 0 and guess is not None and guess < -zero_tol:
        # the lowest eigenvalue is known near here (the last refinement iteration's): start below it at once. The
        # first Lanczos run, at -zero_tol, would find the negative modes only where no positive soft modes lie
        # closer to zero (disks N = 4096, phi 0.86: never at the hand-off points, 11-21 negative modes each;
        # skipping it cut the eigensolve by 20-30 %)
        sigma = 1.25 * guess
    else:
        vals, vecs = nearest_eigenpairs(H, k, at_zero_tol, rel_tol, start)
        if int(np.count_nonzero(vals < -zero_tol)) == n_neg:
            return vals, vecs, n_neg
        near = (vals, vecs)
        # the missing ones lie further below the shift than every eigenvalue found
        sigma = at_zero_tol.sigma - 2.0 * float(np.max(np.abs(vals - at_zero_tol.sigma)))
    for _ in range(MAX_SHIFT_TRIES):
        G = ShiftedFactor(H, sigma)
        if G.n_below == 0:
            try:
                vals, vecs = nearest_eigenpairs(H, k, G, rel_tol, start)
                n_found = int(np.count_nonzero(vals < -zero_tol))
            except SpectralError:  # did not converge (on a constructed spectrum of that kind, not at all)
                if not slice_on_miss:
                    raise
                n_found = None
            if n_found == min(n_neg, k):
                return vals, vecs, n_neg
            recovered = (_recover(H, k, n_neg, zero_tol, at_zero_tol, G, rel_tol, start, near)
                         if slice_on_miss else None)
            if recovered is not None:
                return (*recovered, n_neg)
            found = "did not converge;" if n_found is None else f"found {n_found} eigenvalues below -zero_tol,"
            raise SpectralError(f"Lanczos below the spectrum {found} the inertia counts {n_neg}")
        if sigma < -4.0 * lam_scale:  # below any eigenvalue of a matrix of spectral radius ~lam_scale
            break
        del G  # freed before the next shift's factor is made (13+ MB each at N = 4096)
        sigma *= 2.0
    raise SpectralError(f"no shift below the lowest eigenvalue found (last {sigma:.3g})")


ZERO_ROW_REL = 1e-9  # a Hessian row at most this fraction of the Gershgorin bound of max |lambda| is zero (rounding)


@dataclass(frozen=True)
class Backbone:
    """The free DOF on which the index is counted, and the zero modes expected there.

    ``keep``: positions (into the free DOF) of the block. The free DOF of a rattler are removed: the index is
    counted on the rigid backbone (the jamming convention). A rattler with no contact has zero rows; one with
    one contact at a stationary point touches at zero force (r = sigma), so it keeps a finite radial stiffness
    but has a zero mode across the contact -- counting its DOF one row at a time would leave that zero mode
    unexplained (measured: disks N = 64, phi = 0.84, a one-contact rattler). The exception is a *gate*: a
    particle held between two collinear contacts at a finite force f, whose curvature across them is -f/r per
    contact, a real negative mode (a particle squeezed through a gap: disks N = 64, phi = 0.86, the saddle at
    E = 0.0148219 has lambda_min = -1.6 there and was counted as index 0 when its DOF were removed). A rattler
    whose own dim x dim diagonal Hessian block has an eigenvalue below -tol is kept in the block.
    ``translation_axes``: the axes along which the block translates rigidly (periodic box, and no non-rattler
    particle pinned along that axis). ``pinned_rattlers``: pinned particles that are rattlers (they hold
    nothing). ``gates``: rattler particles kept in the block (negative curvature of their own)."""

    keep: np.ndarray
    n_removed: int
    translation_axes: tuple[int, ...]
    pinned_rattlers: tuple[int, ...]
    n_rattler_dof: int  # free DOF of rattlers, removed or not
    gates: tuple[int, ...] = ()

    @property
    def everything(self) -> bool:
        return self.n_removed == 0

    @property
    def n_translations(self) -> int:
        return len(self.translation_axes)

    def describe(self) -> str:
        text = f"{self.n_removed} rattler DOF removed"
        if self.n_translations:
            text += f", {self.n_translations} rigid translations"
        if self.gates:
            text += f"; under-coordinated particle(s) {list(self.gates)} kept: curved downhill across their contacts"
        if self.pinned_rattlers:
            text += f"; pinned particle(s) {list(self.pinned_rattlers)} are rattlers and hold nothing"
        return text


def backbone(potential, x, H, rows_only: bool = False) -> Backbone:
    """Zero-mode accounting at x on the free-DOF Hessian ``H`` (dense or sparse): the backbone block, the rigid
    translations expected there, and the pinned rattlers. By default (verification: the index is the
    backbone's) every rattler DOF is removed but a gate's (see Backbone). ``rows_only``: only the rattler DOF
    whose rows are zero to rounding are removed (Newton steps: a rattler that touches at a small force still
    has a gradient to remove)."""
    dim, n = potential.dim, potential.n_particles
    free = np.asarray(potential.free_mask, dtype=bool).reshape(n, dim)
    rattler = np.asarray(potential.rattler_mask(x), dtype=bool)
    n_rattler_dof = 0
    pinned_rattlers: tuple[int, ...] = ()
    gates: tuple[int, ...] = ()
    keep = np.arange(potential.nfree)
    if rattler.any():  # else kept cheap: verification of paper24 runs thousands of times
        rattler_dof = np.repeat(rattler, dim)[potential.free_index]
        absH = abs(H)
        tol = ZERO_ROW_REL * float(np.asarray(absH.sum(axis=1)).max())  # of the Gershgorin bound of max |lambda|
        if rows_only:
            row_max = absH.max(axis=1).toarray().ravel() if sparse.issparse(H) else absH.max(axis=1)
            keep = np.flatnonzero(~(rattler_dof & (row_max <= tol)))
        else:
            removed = rattler_dof.copy()
            particle_of = np.asarray(potential.free_index) // dim
            for i in np.flatnonzero(rattler):
                rows = np.flatnonzero(particle_of == i)
                if rows.size == 0:
                    continue
                block = H[rows][:, rows]
                block = block.toarray() if sparse.issparse(block) else block
                if np.linalg.eigvalsh(block)[0] < -tol:
                    removed[rows] = False
                    gates += (int(i),)
            keep = np.flatnonzero(~removed)
        n_rattler_dof = int(np.count_nonzero(rattler_dof))
        pinned_rattlers = tuple(int(i) for i in np.flatnonzero(~free.any(axis=1) & rattler))
    axes: tuple[int, ...] = ()
    if getattr(potential, "periodic", False) and keep.size:
        structural = ~rattler
        structural[list(gates)] = True
        held = ~free[structural] if n_rattler_dof or pinned_rattlers else ~free
        axes = tuple(int(a) for a in range(dim) if not held[:, a].any())
    return Backbone(keep, int(potential.nfree - keep.size), axes, pinned_rattlers, n_rattler_dof, gates)


def pseudo_logdet(H, bb: Backbone, potential) -> float:
    """sum of ln|lambda| over the non-zero eigenvalues of the block H (sparse), whose only zero modes are its
    rigid translations. With translations, the DOF of one particle along those axes are dropped: for a kernel
    with orthonormal basis K, det(H with rows/cols S removed) = pdet(H) det(K_S)^2; the translation along axis a
    is 1/sqrt(N_a) on each of the N_a block DOF along a, so pdet = prod_a N_a * det(reduced)."""
    if bb.n_translations == 0:
        return ShiftedFactor(H, 0.0).logabsdet
    dim = potential.dim
    pos = np.full(potential.ndof, -1, dtype=np.int64)  # row of each DOF in the block, -1 outside
    pos[potential.free_index[bb.keep]] = np.arange(bb.keep.size)
    per_particle = pos.reshape(-1, dim)[:, list(bb.translation_axes)]
    complete = np.flatnonzero(np.all(per_particle >= 0, axis=1))
    if complete.size == 0:
        raise SpectralError("no particle of the block moves along every translation axis")
    drop = per_particle[complete[0]]
    counts = np.count_nonzero(per_particle >= 0, axis=0)
    rest = np.setdiff1d(np.arange(H.shape[0]), drop)
    H = sparse.csr_matrix(H)[rest][:, rest]
    return ShiftedFactor(H, 0.0).logabsdet + float(np.sum(np.log(counts)))

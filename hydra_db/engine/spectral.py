"""Sparse spectral tools for large free-DOF Hessians: inertia by factorisation, lowest eigenpairs, and the
backbone block on which the index and the zero modes are counted.

Inertia. SuperLU with diagonal pivoting only (``diag_pivot_thresh=0``, symmetric ordering, no equilibration)
factors P (H - sigma I) P^T = L U with L unit lower triangular; for a symmetric matrix U = D L^T, so
P (H - sigma I) P^T = L D L^T is a congruence and, by Sylvester's law of inertia, the number of negative
entries of D = diag(U) is exactly the number of eigenvalues of H below sigma. No eigensolver is involved, so
no negative eigenvalue can be missed; the factor is checked to really be symmetric-pivoted (perm_r == perm_c).
The same factor gives log|det(H - sigma I)| and the solves of shift-invert Lanczos.

Lowest eigenpairs. Shift-invert Lanczos (ARPACK) returns the eigenvalues nearest the shift. With a shift
certified (by the inertia) to lie below every eigenvalue, the nearest ones are the lowest ones.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.sparse.linalg import LinearOperator, eigsh, splu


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


MAX_SHIFT_TRIES = 60  # halvings of the shift below the lowest eigenvalue: from -zero_tol to -lam_max takes ~30


def factor_below_spectrum(H, zero_tol: float, lam_scale: float, guess: float | None = None,
                          at_zero_tol: ShiftedFactor | None = None) -> tuple[ShiftedFactor, int]:
    """A factor of H - sigma I with sigma certified below the lowest eigenvalue (inertia 0), and the exact
    number of eigenvalues below -zero_tol. ``guess``: an estimate of the lowest eigenvalue (e.g. from the last
    iteration) to put sigma close under it, which makes shift-invert Lanczos converge in a few steps."""
    F = at_zero_tol if at_zero_tol is not None else ShiftedFactor(H, -zero_tol)
    n_neg = F.n_below
    if n_neg == 0:
        return F, 0
    if guess is None or not guess < -zero_tol:
        vals = eigsh(H, k=min(n_neg + 1, H.shape[0] - 1), sigma=F.sigma, which="LM", OPinv=F.operator(),
                     v0=_start_vector(H.shape[0]), return_eigenvectors=False)
        guess = float(np.min(vals))
    sigma = min(1.25 * guess, -2.0 * zero_tol)
    for _ in range(MAX_SHIFT_TRIES):
        G = ShiftedFactor(H, sigma)
        if G.n_below == 0:
            return G, n_neg
        if sigma < -4.0 * lam_scale:  # below any eigenvalue of a matrix of spectral radius ~lam_scale
            break
        sigma *= 2.0
    raise SpectralError(f"no shift below the lowest eigenvalue found (last {sigma:.3g})")


def lowest_eigenpairs(H, k: int, F_below: ShiftedFactor) -> tuple[np.ndarray, np.ndarray]:
    """The k lowest eigenpairs of H (ascending) by shift-invert Lanczos with a factor whose shift lies below
    the spectrum (``factor_below_spectrum``)."""
    n = H.shape[0]
    k = max(1, min(k, n - 1))
    vals, vecs = eigsh(H, k=k, sigma=F_below.sigma, which="LM", OPinv=F_below.operator(), v0=_start_vector(n))
    order = np.argsort(vals)
    return vals[order], vecs[:, order]


@dataclass(frozen=True)
class Backbone:
    """The free DOF on which the index is counted, and the zero modes expected there.

    ``keep``: positions (into the free DOF) of the block; the free DOF of rattlers whose Hessian rows are ~0
    (at most the zero tolerance: true zero modes, decoupled) are removed. ``n_translations``: rigid
    translations of the block (periodic box, and no particle of the block is pinned along that axis).
    ``pinned_rattlers``: pinned particles that are rattlers (they hold nothing)."""

    keep: np.ndarray
    n_removed: int
    n_translations: int
    pinned_rattlers: tuple[int, ...]
    block_particles: np.ndarray  # particles with DOF in the block

    def describe(self) -> str:
        text = f"{self.n_removed} rattler DOF removed"
        if self.n_translations:
            text += f", {self.n_translations} rigid translations"
        if self.pinned_rattlers:
            text += f"; pinned particle(s) {list(self.pinned_rattlers)} are rattlers and hold nothing"
        return text


def backbone(potential, x, row_max: np.ndarray, zero_tol: float) -> Backbone:
    """Zero-mode accounting at x. ``row_max``: max |H_ij| per free DOF row."""
    dim, n = potential.dim, potential.n_particles
    free = np.asarray(potential.free_mask, dtype=bool).reshape(n, dim)
    rattler = np.asarray(potential.rattler_mask(x), dtype=bool)
    row_full = np.zeros(n * dim)
    row_full[potential.free_index] = row_max
    quiet = np.all(row_full.reshape(n, dim) <= zero_tol, axis=1)  # pinned DOF count as quiet
    removed = rattler & quiet
    in_block = np.repeat(~removed, dim)[potential.free_index]
    keep = np.flatnonzero(in_block)
    pinned = ~free.any(axis=1)
    block = ~removed
    n_trans = 0
    if getattr(potential, "periodic", False) and keep.size:
        n_trans = int(np.count_nonzero(np.all(free[block], axis=0)))
    pinned_rattlers = tuple(int(i) for i in np.flatnonzero(pinned & rattler))
    return Backbone(keep, int(potential.nfree - keep.size), n_trans, pinned_rattlers,
                    np.flatnonzero(block & free.any(axis=1)))


def sparse_row_max(H) -> np.ndarray:
    H = sparse.csr_matrix(H)
    return np.asarray(abs(H).max(axis=1).todense()).ravel() if H.shape[0] else np.empty(0)


def pseudo_logdet(H, bb: Backbone, potential) -> float:
    """sum of ln|lambda| over the non-zero eigenvalues of the block H (sparse), whose only zero modes are
    ``bb.n_translations`` rigid translations. With translations, one particle's DOF along those axes are
    dropped: for a kernel with orthonormal basis K, det(H with rows/cols S removed) = pdet(H) det(K_S)^2, and
    K_S = I / sqrt(N_block) for translations, so pdet = N_block^t det(reduced)."""
    if bb.n_translations == 0:
        return ShiftedFactor(H, 0.0).logabsdet
    dim = potential.dim
    free = np.asarray(potential.free_mask, dtype=bool).reshape(-1, dim)
    axes = np.flatnonzero(np.all(free[bb.block_particles], axis=0))
    first = int(bb.block_particles[0])
    pos = np.full(potential.ndof, -1, dtype=np.int64)
    pos[potential.free_index[bb.keep]] = np.arange(bb.keep.size)
    drop = pos[first * dim + axes]
    rest = np.setdiff1d(np.arange(H.shape[0]), drop)
    H = sparse.csr_matrix(H)[rest][:, rest]
    return ShiftedFactor(H, 0.0).logabsdet + axes.size * math.log(bb.block_particles.size)

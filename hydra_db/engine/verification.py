"""Index of a stationary point from the free-DOF Hessian, with explicit zero-mode accounting.

The index is counted on the backbone block (spectral.backbone): the free DOF of rattlers whose Hessian rows
are ~0 are removed (they are decoupled zero modes), and the block's remaining zero modes must be exactly its
rigid translations (periodic box, no pinned particle in the backbone). Any other number of zero modes is the
status ZERO_MODES: a flat direction the accounting cannot explain, never "converged".

Below linalg.SPARSE_MIN_FREE_DOF the block is diagonalised densely; above it, nothing dense is built: the index
and the zero-mode count come from the inertia of two sparse factorisations (at -zero_tol and +zero_tol,
Sylvester's law: exact counts, no eigenvalue can be missed), the lowest eigenpairs from shift-invert Lanczos,
and ln prod(lambda) from the factorisation's log|det|.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from scipy.sparse.linalg import ArpackNoConvergence, eigsh

from .linalg import eigh, eigvalsh, use_sparse
from .results import Status, Verification
from .spectral import Backbone, ShiftedFactor, SpectralError, backbone, lowest_eigenpairs, pseudo_logdet

# |lambda| <= ZERO_REL * max |lambda| counts as a zero mode. Rounding in an analytic Hessian and in a backward-stable
# eigensolver or factorisation is ~ n * 1e-16 * max |lambda| (<= 1e-12 of it at n = 8190): true zero modes land
# there, three orders below the threshold, while the soft modes of jammed packings lie many orders above it.
# No absolute floor: scaling epsilon scales the spectrum and the threshold alike.
ZERO_REL = 1e-9
# Status of a point whose number of (near-)zero Hessian modes differs from the rattler DOF plus rigid
# translations it should have (a plain string until the lead adds it to results.Status).
ZERO_MODES = Status.ZERO_MODES
LOWEST_REPORTED = 6  # sparse: eigenvalues computed and reported at least (callers read eigenvalues[:6])


def zero_threshold(eigenvalues: np.ndarray) -> float:
    """The zero-mode threshold for a spectrum: ZERO_REL * max |lambda| (0 for an empty or zero spectrum)."""
    return ZERO_REL * float(np.max(np.abs(eigenvalues))) if np.size(eigenvalues) else 0.0


@numba.njit(cache=True)
def compiled_zero_threshold(eigenvalues):
    """zero_threshold for compiled callers: the same ZERO_REL * max |lambda|, bit for bit, on a finite spectrum."""
    top = 0.0
    for i in range(eigenvalues.shape[0]):
        top = max(top, abs(eigenvalues[i]))
    return ZERO_REL * top


def free_grad_max(potential, g: np.ndarray) -> float:
    return float(np.max(np.abs(g[potential.free_index]))) if potential.nfree else 0.0


def rattler_dof(potential, x: np.ndarray) -> int:
    """Number of free DOF that belong to rattler particles (their Hessian rows are zero: true zero modes)."""
    mask = np.asarray(potential.rattler_mask(x), dtype=bool)
    if not mask.any():
        return 0
    per_dof = np.repeat(mask, potential.dim)
    return int(np.count_nonzero(per_dof[potential.free_index]))


@dataclass(frozen=True)
class _Spectrum:
    eigenvalues: np.ndarray  # what Verification reports
    n_negative: int
    n_zero_block: int  # zero modes of the backbone block
    n_block: int
    zero_tol: float
    mode: np.ndarray | None  # lowest eigenvector over the block
    ln_prod_eig: float | None
    unstable_eig: float | None
    backbone: Backbone


def _block_mode_to_full(potential, bb: Backbone, v: np.ndarray) -> np.ndarray:
    mode = np.zeros(potential.ndof)
    mode[potential.free_index[bb.keep]] = v
    return mode


def _dense_spectrum(potential, x, want_mode: bool) -> _Spectrum | None:
    H = potential.hessian(x)
    if not np.all(np.isfinite(H)):
        return None
    bb = backbone(potential, x, H)
    Hb = H if bb.everything else H[np.ix_(bb.keep, bb.keep)]
    mode = None
    if want_mode:
        lam, vec = eigh(Hb)
        mode = vec[:, 0] if lam.size else None
    else:  # a minimum needs no eigenvectors (eigvalsh is ~2x cheaper)
        lam = eigvalsh(Hb)
    tol = zero_threshold(lam)
    n_neg = int(np.count_nonzero(lam < -tol))
    n_zero = int(np.count_nonzero(np.abs(lam) <= tol))
    # harmonic data only for an accounted spectrum (as the sparse path, whose log-determinant needs it)
    ln_prod = float(np.sum(np.log(lam[lam > tol]))) if n_zero == bb.n_translations else None
    unstable = float(lam[0]) if n_neg else None
    reported = lam if bb.everything else np.sort(np.concatenate([lam, np.zeros(bb.n_removed)]))
    return _Spectrum(reported, n_neg, n_zero, lam.size, tol, mode, ln_prod, unstable, bb)


def _largest_magnitude(H) -> float:
    """max |lambda| of a sparse symmetric H by Lanczos (to 1e-10 relative, as exact as the dense path's)."""
    if H.shape[0] <= 2:
        return float(np.max(np.abs(np.linalg.eigvalsh(H.toarray())))) if H.shape[0] else 0.0
    try:
        val = eigsh(H, k=1, which="LM", tol=1e-10, v0=np.ones(H.shape[0]), return_eigenvectors=False)
    except ArpackNoConvergence as exc:  # a RuntimeError no caller catches; verify reports a SpectralError
        raise SpectralError(f"Lanczos for the largest |eigenvalue| did not converge ({exc})") from None
    return float(abs(val[0]))


def _sparse_spectrum(potential, x, want_mode: bool) -> _Spectrum | None:
    H = potential.hessian_sparse(x)
    if not np.all(np.isfinite(H.data)):
        return None
    bb = backbone(potential, x, H)
    Hb = H if bb.everything else H[bb.keep][:, bb.keep]
    nb = Hb.shape[0]
    if nb <= LOWEST_REPORTED + 1:  # too small for Lanczos; and dense is cheap there anyway
        return _dense_spectrum(potential, x, want_mode)
    lam_max = _largest_magnitude(Hb)
    tol = ZERO_REL * lam_max
    below = ShiftedFactor(Hb, -tol)
    n_neg = below.n_below
    n_zero = ShiftedFactor(Hb, tol).n_below - n_neg
    lam, vec, _ = lowest_eigenpairs(Hb, max(LOWEST_REPORTED, n_neg + n_zero + 1), tol, lam_max, below)
    # certificate: Lanczos found the zero modes the inertia counts in [-tol, tol]
    found_zero = int(np.count_nonzero(np.abs(lam) <= tol))
    if lam.size > n_neg + n_zero and found_zero != n_zero:
        raise SpectralError(f"Lanczos found {found_zero} zero eigenvalues, the inertia counts {n_zero}")
    ln_prod = None
    if n_zero == bb.n_translations and n_neg <= lam.size:
        ln_prod = pseudo_logdet(Hb, bb, potential) - float(np.sum(np.log(-lam[:n_neg])))
    unstable = float(lam[0]) if n_neg else None
    reported = np.concatenate([np.sort(np.concatenate([lam, np.zeros(bb.n_removed)])), [lam_max]])
    return _Spectrum(reported, n_neg, n_zero, nb, tol, vec[:, 0] if want_mode else None, ln_prod, unstable, bb)


def verify(potential, x, expected_index: int, grad_tol: float | None = None,
           sparse: bool | None = None) -> Verification:
    """Index and zero modes of the free-DOF Hessian at x; ``ok`` when exactly ``expected_index`` eigenvalues
    are negative, the zero modes are exactly the removed rattler DOF plus the rigid translations, and (if
    ``grad_tol`` is given) max |grad V| over free DOF is at most grad_tol. ``sparse``: force the sparse (True)
    or dense (False) path; default by size (linalg.use_sparse)."""
    x = np.asarray(x, dtype=np.float64)
    energy, g = potential.energy_gradient(x)
    gmax = free_grad_max(potential, g)
    want_mode = expected_index != 0
    use = use_sparse(potential) if sparse is None else bool(sparse)
    spec = None
    if np.isfinite(energy) and np.isfinite(gmax):
        try:
            spec = (_sparse_spectrum if use else _dense_spectrum)(potential, x, want_mode)
        except SpectralError as exc:
            return Verification(Status.NOT_CONVERGED, f"sparse spectrum not trustworthy: {exc}", expected_index,
                                -1, -1, -1, rattler_dof(potential, x), gmax, float("nan"), np.empty(0))
    if spec is None:
        return Verification(Status.RUNAWAY, "non-finite energy, gradient or Hessian", expected_index, -1, -1, -1, 0,
                            gmax, float("nan"), np.full(potential.nfree, np.nan))
    bb = spec.backbone
    n_neg = spec.n_negative
    n_zero = bb.n_removed + spec.n_zero_block
    expected_zero = bb.n_removed + bb.n_translations
    n_pos = spec.n_block - n_neg - spec.n_zero_block
    mode = None if spec.mode is None else _block_mode_to_full(potential, bb, spec.mode)
    problems = []
    if n_neg != expected_index:
        problems.append(f"{n_neg} negative Hessian eigenvalues, expected {expected_index}")
    if spec.n_zero_block != bb.n_translations:
        problems.append(f"{n_zero} zero modes, expected {expected_zero} ({bb.describe()})")
    if grad_tol is not None and gmax > grad_tol:
        problems.append(f"max |grad V| = {gmax:.3g} > {grad_tol:.3g}")
    if problems:
        if n_neg != expected_index:
            status = Status.INDEX_NOT_ONE if expected_index == 1 else (
                Status.NOT_MINIMUM if expected_index == 0 else Status.NOT_CONVERGED)
        elif spec.n_zero_block != bb.n_translations:
            status = ZERO_MODES
        else:
            status = Status.NOT_CONVERGED
        message = "; ".join(problems)
    else:
        status = Status.CONVERGED
        message = f"index {n_neg}, {n_zero} zero modes as expected ({bb.describe()}), max |grad V| = {gmax:.3g}"
    return Verification(status, message, expected_index, n_neg, n_zero, n_pos, bb.n_rattler_dof, gmax,
                        spec.zero_tol, spec.eigenvalues, mode, spec.ln_prod_eig, spec.unstable_eig)

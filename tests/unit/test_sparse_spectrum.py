"""Sparse verification and refinement against the dense ones: inertia counts (Sylvester), index, zero modes,
ln prod(lambda), the unstable eigenpair, min-mode following and sparse Newton."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
from scipy import sparse

from hydra_db.engine import Status, climb, descend, verify
from hydra_db.engine import spectral
from hydra_db.engine.linalg import eigh
from hydra_db.engine.refine import refine_minimum, refine_saddle
from hydra_db.engine.spectral import ShiftedFactor, lowest_eigenpairs
from hydra_db.engine.verification import ZERO_REL
from hydra_db.params import HSMParams
from hydra_db.potentials.softdisks import SoftDisks
from hydra_db.systems import get_system

FAST = HSMParams()


@pytest.fixture(scope="module")
def disks64():
    """disks N = 64, phi = 0.9: its minimum and an index-1 saddle linked to it."""
    system = get_system("disks", n=64, phi=0.9, seed=1)
    pot = system.potential
    res = descend(pot, system.start, FAST)
    assert res.status == Status.CONVERGED, res.message
    c = climb(pot, res.x, FAST, 0)
    assert c.status == Status.CONVERGED, c.message
    return pot, res.x, c.saddle


def _agree(pot, x, index, ok=True):
    dense = verify(pot, x, index, sparse=False)
    sp = verify(pot, x, index, sparse=True)
    assert dense.ok == sp.ok == ok, (dense.message, sp.message)
    assert sp.status == dense.status and sp.message == dense.message
    assert (sp.n_negative, sp.n_zero, sp.n_positive) == (dense.n_negative, dense.n_zero, dense.n_positive)
    assert sp.zero_tol == pytest.approx(dense.zero_tol, rel=1e-12)
    assert (dense.ln_prod_eig is None) == (sp.ln_prod_eig is None) == (not ok)  # only for an accounted spectrum
    if ok:
        assert sp.ln_prod_eig == pytest.approx(dense.ln_prod_eig, rel=1e-10)
    np.testing.assert_allclose(sp.eigenvalues[:6], dense.eigenvalues[:6], rtol=1e-9,
                               atol=1e-9 * dense.eigenvalues[-1])
    return dense, sp


def test_inertia_of_the_factorisation_counts_eigenvalues_below_the_shift(disks64):
    pot, _, saddle = disks64
    H = pot.hessian_sparse(saddle)
    lam = np.linalg.eigvalsh(H.toarray())
    for sigma in (lam[0] - 1.0, 0.5 * lam[0], 0.5 * (lam[1] + lam[2]), 0.5 * (lam[9] + lam[10]), 0.5 * lam[-1]):
        F = ShiftedFactor(H, sigma)
        assert F.n_below == int(np.count_nonzero(lam < sigma))
        assert F.logabsdet == pytest.approx(float(np.sum(np.log(np.abs(lam - sigma)))), rel=1e-10)


def test_lowest_eigenpairs_with_a_certified_shift(disks64):
    pot, _, saddle = disks64
    H = pot.hessian_sparse(saddle)
    lam, V = eigh(H.toarray())
    tol = ZERO_REL * np.abs(lam).max()
    scale = float(np.abs(lam).max())
    at_tol = ShiftedFactor(H, -tol)
    got, vec, n_neg = lowest_eigenpairs(H, 4, tol, scale, at_tol)
    assert n_neg == 1
    np.testing.assert_allclose(got, lam[:4], rtol=1e-10)
    assert abs(vec[:, 0] @ V[:, 0]) == pytest.approx(1.0, abs=1e-10)
    # a negative eigenvalue far below the others is not among the few nearest -tol: the shift is moved below
    # the spectrum (certified by its inertia) and the lowest ones come out all the same
    shifted = H - 0.5 * scale * sparse.diags(np.where(np.arange(H.shape[0]) == 0, 1.0, 0.0))
    lam2, V2 = eigh(shifted.toarray())
    got2, vec2, n2 = lowest_eigenpairs(shifted, 2, tol, scale, ShiftedFactor(shifted, -tol))
    assert n2 == int(np.count_nonzero(lam2 < -tol)) == 2 and lam2[0] < -10 * abs(lam2[1])
    np.testing.assert_allclose(got2, lam2[: got2.size], rtol=1e-9)


@pytest.mark.parametrize("n_soft", [40, 10], ids=["none-found-near-zero", "some-found-near-zero"])
def test_lowest_eigenpairs_recover_the_negative_ones_the_run_below_the_spectrum_misses(n_soft):
    """Many negative eigenvalues over five decades beside positive soft modes next to zero (a ridge near
    jamming, as at disks N = 4096, phi 0.86). Asked for all 31 lowest at once below the spectrum, ARPACK does
    not converge on the spectrum with 40 soft modes, since the far shift maps the negative eigenvalues next to
    zero onto the soft modes. With slice_on_miss, only the negative ones the run nearest -zero_tol missed are computed there
    (spectral._below_the_window). The result is then the 31 lowest, as np.linalg.eigvalsh gives them, with
    orthonormal eigenvectors."""
    from hydra_db.engine.spectral import SpectralError

    rng = np.random.default_rng(5)
    lam = np.concatenate([-np.geomspace(1e-3, 1e2, 30), np.geomspace(1e-6, 1e-4, n_soft),
                          np.geomspace(1e-2, 1e3, 300)])
    Q, _ = np.linalg.qr(rng.standard_normal((lam.size, lam.size)))
    H = sparse.csr_matrix((Q * lam) @ Q.T)
    exact = np.linalg.eigvalsh(H.toarray())
    scale = float(np.abs(exact).max())
    tol = ZERO_REL * scale
    got, vec, n_neg = lowest_eigenpairs(H, 4, tol, scale, ShiftedFactor(H, -tol), slice_on_miss=True)
    if n_soft == 40:  # ARPACK's non-convergence comes back as the SpectralError every caller handles
        with pytest.raises(SpectralError, match="did not converge"):
            lowest_eigenpairs(H, 4, tol, scale, ShiftedFactor(H, -tol))
    else:  # fewer soft modes: the run below the spectrum finds them all, and slice_on_miss changes nothing
        plain, plain_vec, _ = lowest_eigenpairs(H, 4, tol, scale, ShiftedFactor(H, -tol))
        np.testing.assert_array_equal(got, plain)
        np.testing.assert_array_equal(vec, plain_vec)
    assert n_neg == 30 and got.size == 31
    np.testing.assert_allclose(got, exact[:31], rtol=1e-6, atol=1e-12 * scale)
    np.testing.assert_allclose(H @ vec, vec * got, rtol=0, atol=1e-10 * scale)
    np.testing.assert_allclose(vec.T @ vec, np.eye(31), atol=1e-6)


def test_sparse_verify_equals_dense_at_minimum_and_saddle(disks64):
    pot, x_min, saddle = disks64
    _agree(pot, x_min, 0)
    dense, sp = _agree(pot, saddle, 1)
    assert sp.unstable_eig < 0 and sp.unstable_eig == pytest.approx(dense.unstable_eig, rel=1e-10)
    assert abs(sp.lowest_mode @ dense.lowest_mode) == pytest.approx(1.0, abs=1e-10)
    assert sp.lowest_mode[~pot.free_mask].tolist() == [0.0] * int((~pot.free_mask).sum())
    # ln prod over the positive modes: the unstable one is left out
    assert dense.ln_prod_eig == pytest.approx(float(np.sum(np.log(dense.eigenvalues[1:]))), rel=1e-12)


def test_sparse_verify_reports_a_largest_eigenvalue_run_that_does_not_converge(disks64, monkeypatch):
    """ARPACK's ArpackNoConvergence from the max |lambda| run is a not_converged verification naming it, not a
    traceback (seen raised by the other eigsh calls on a constructed spectrum; here forced)."""
    from scipy.sparse.linalg import ArpackNoConvergence

    from hydra_db.engine import verification

    def no_convergence(*args, **kwargs):
        raise ArpackNoConvergence("ARPACK error -1: No convergence", np.empty(0), np.empty((0, 0)))

    pot, x_min, _ = disks64
    monkeypatch.setattr(verification, "eigsh", no_convergence)
    v = verify(pot, x_min, 0, sparse=True)
    assert v.status == Status.NOT_CONVERGED and not v.ok
    assert "largest |eigenvalue| did not converge" in v.message
    assert verify(pot, x_min, 0, sparse=False).ok  # the dense path does not use it


def test_sparse_verify_with_translations_and_rattler(disks64):
    """Nothing pinned in a periodic box: 2 rigid translations, the log-determinant taken on the reduced block;
    plus a small disk in a void, whose 2 DOF are removed as a rattler."""
    pot, x_min, _ = disks64
    free = SoftDisks(pot.radii, pot.box, pinned=[])
    dense, sp = _agree(free, x_min, 0)
    assert sp.n_zero == 2 and "2 rigid translations" in sp.message
    centres = pot.wrap(x_min).reshape(-1, 2)
    grid = (np.stack(np.meshgrid(*[np.arange(100) / 100 + 0.005] * 2), -1)).reshape(-1, 2)
    d = grid[:, None, :] - centres[None]
    d -= np.round(d)
    clear = np.all(np.linalg.norm(d, axis=-1) > pot.radii + 0.005, axis=1)
    big = SoftDisks(np.append(pot.radii, 0.004), pot.box, pinned=[0])
    xr = np.append(x_min, grid[np.flatnonzero(clear)[0]])
    dense, sp = _agree(big, xr, 0)
    assert sp.n_zero == 2 and sp.n_rattler_dof == 2 and "2 rattler DOF removed" in sp.message


@pytest.mark.parametrize("pinned", [[0], []], ids=["pinned", "translations"])
def test_sparse_refine_saddle_reaches_the_dense_saddle(disks64, pinned):
    """Min-mode following with sparse solves lands on the dense P-RFO's saddle; with nothing pinned the block has
    two exact translation zero modes, which the Levenberg shift of the factorisation keeps finite."""
    pot0, _, saddle = disks64
    pot = SoftDisks(pot0.radii, pot0.box, pinned=pinned)
    mode = verify(pot, saddle, 1).lowest_mode
    rng = np.random.default_rng(3)
    kick = rng.normal(size=pot.ndof)
    kick[~pot.free_mask] = 0.0
    x0 = saddle + 5e-4 * kick / np.linalg.norm(kick) + 5e-4 * mode
    args = dict(tol=1e-10, trust=0.05 * FAST.dist_ext, max_trust=0.1 * FAST.dist_ext)
    dense = refine_saddle(pot, x0, mode, sparse=False, **args)
    sp = refine_saddle(pot, x0, mode, sparse=True, **args)
    assert dense.converged and sp.converged, (dense.message, sp.message)
    assert np.linalg.norm(pot.displacement(sp.x, dense.x)) < 1e-9
    assert sp.iterations <= dense.iterations + 3
    assert verify(pot, sp.x, 1, sparse=True).ok


def test_sparse_refine_minimum_and_negative_curvature(disks64):
    pot, x_min, saddle = disks64
    rng = np.random.default_rng(5)
    kick = rng.normal(size=pot.ndof)
    kick[~pot.free_mask] = 0.0
    x0 = x_min + 2e-3 * kick / np.linalg.norm(kick)
    for use in (False, True):
        ref = refine_minimum(pot, x0, 1e-10, trust=0.1 * FAST.dist_ext, sparse=use)
        assert ref.converged and ref.mode is None, ref.message
        assert np.linalg.norm(pot.displacement(ref.x, x_min)) < 1e-9
    ver = verify(pot, saddle, 1)
    for use in (False, True):  # at the saddle: stop, and hand the unstable mode to the caller
        ref = refine_minimum(pot, saddle, 1e-14, trust=0.1 * FAST.dist_ext, sparse=use)
        assert not ref.converged and ref.message == "negative curvature"
        assert ref.mode.shape == (pot.ndof,) and abs(ref.mode @ ver.lowest_mode) == pytest.approx(1.0, abs=1e-9)


@pytest.mark.parametrize("boundary", ["periodic", "walls"])
def test_sparse_verify_equals_dense_in_3d_with_many_negative_modes(boundary):
    """An unrelaxed random sphere packing: many negative modes, all counted by the inertia and found, and the
    same zero modes on both paths. Its under-coordinated spheres carry forces there, so they are kept in the
    block as gates (spectral.Backbone); in the walled box a small cluster of them touching no wall floats, and
    its three rigid translations are counted as zero modes by both paths alike."""
    system = get_system("disks", n=60, phi=0.8, dim=3, boundary=boundary, alpha=2.5, seed=2)
    pot, x = system.potential, np.asarray(system.start, dtype=np.float64).ravel()
    n_neg = verify(pot, x, 0, sparse=False).n_negative
    assert n_neg >= 2
    dense, sp = _agree(pot, x, n_neg, ok=boundary == "periodic")  # walls: the floating cluster's zero modes
    assert sp.n_zero == dense.n_zero == (3 if boundary == "walls" else 0)
    assert sp.message == dense.message
    assert sp.unstable_eig == pytest.approx(dense.unstable_eig, rel=1e-10)


def test_refine_saddle_stops_at_too_many_negative_modes(disks64):
    """max_negative: a hand-off point with more negative modes than allowed stops at once, dense and sparse."""
    system = get_system("disks", n=64, phi=0.9, seed=1)
    pot, x = system.potential, np.asarray(system.start, dtype=np.float64).ravel()  # unrelaxed: many negative
    n_neg = verify(pot, x, 1).n_negative
    assert n_neg > 3
    tangent = np.ones(pot.ndof)
    for use in (False, True):
        ref = refine_saddle(pot, x, tangent, 1e-10, 0.01, 0.02, sparse=use, max_negative=3)
        assert not ref.converged and ref.iterations == 0
        # counted over every free DOF (the refinement moves rattlers too), so at least the backbone's count
        count = int(ref.message.split()[0])
        assert count >= n_neg and ref.message == f"{count} negative Hessian modes > max_negative = 3"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt: Linux only")
def test_the_mmap_threshold_is_fixed_unless_the_user_set_it():
    """spectral fixes glibc's M_MMAP_THRESHOLD at import (big SuperLU blocks are mapped and handed back when
    freed), and leaves it alone when MALLOC_MMAP_THRESHOLD_ is set: the user's choice wins."""
    probe = "import hydra_db.engine.spectral as s; print(s.MMAP_THRESHOLD_FIXED)"
    env = {k: v for k, v in os.environ.items() if k != "MALLOC_MMAP_THRESHOLD_"}
    fixed = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, check=True)
    user = subprocess.run([sys.executable, "-c", probe], env={**env, "MALLOC_MMAP_THRESHOLD_": "131072"},
                          capture_output=True, text=True, check=True)
    assert fixed.stdout.strip() == str(spectral._GLIBC is not None)
    assert user.stdout.strip() == "False"

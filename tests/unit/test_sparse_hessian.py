"""The sparse free-DOF Hessian: equal to the dense one, a derivative of the gradient, O(N) memory at N = 4096;
the sparse spectral radius (stiffness) equal to the dense one."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from scipy import sparse

from hydra_db.engine.linalg import SPARSE_MIN_FREE_DOF, eigvalsh, spectral_radius, stiffness
from hydra_db.potentials.analytic import MullerBrown, Paper2D
from hydra_db.potentials.softdisks import SoftDisks
from hydra_db.systems import get_system

# random (unrelaxed) packings: many overlaps of all depths, walls touched, 2-D and 3-D, alpha from 1.5 to 3
CASES = [
    dict(n=40, phi=1.0, alpha=2.0, boundary="periodic", dim=2),
    dict(n=40, phi=1.0, alpha=2.5, boundary="walls", dim=2),
    dict(n=30, phi=0.9, alpha=1.5, boundary="periodic", dim=2),
    dict(n=30, phi=0.9, alpha=3.0, boundary="walls", dim=2),
    dict(n=60, phi=0.8, alpha=2.0, boundary="periodic", dim=3),
    dict(n=40, phi=0.8, alpha=2.5, boundary="walls", dim=3),
]


def _case(kw, seed=4):
    system = get_system("disks", seed=seed, **kw)
    return system.potential, np.asarray(system.start, dtype=np.float64).ravel()


@pytest.mark.parametrize("kw", CASES, ids=lambda kw: f"{kw['dim']}d-{kw['boundary']}-a{kw['alpha']}")
def test_sparse_hessian_equals_dense(kw):
    pot, x = _case(kw)
    H = pot.hessian(x)
    Hs = pot.hessian_sparse(x)
    assert sparse.isspmatrix_csr(Hs) and Hs.shape == (pot.nfree, pot.nfree)
    assert pot.contact_pairs(x).shape[0] > pot.n_particles  # a test with contacts to get right
    scale = np.abs(H).max()
    assert np.abs(Hs.toarray() - H).max() <= 1e-12 * scale
    assert abs(Hs - Hs.T).max() <= 1e-14 * scale


@pytest.mark.parametrize("kw", CASES, ids=lambda kw: f"{kw['dim']}d-{kw['boundary']}-a{kw['alpha']}")
def test_own_hessian_blocks_are_the_diagonal_blocks_of_the_hessian(kw):
    """SoftDisks.own_hessian_blocks (from the contacts alone) against the dense Hessian's diagonal blocks and
    against the generic default, which slices the sparse Hessian."""
    from hydra_db.potentials.base import Potential

    pot, x = _case(kw)
    d = pot.dim
    row = np.full(pot.ndof, -1)
    row[pot.free_index] = np.arange(pot.nfree)  # each DOF's row among the free DOF
    particles = np.array([i for i in range(1, pot.n_particles, 3) if (row[i * d:(i + 1) * d] >= 0).all()])
    blocks = pot.own_hessian_blocks(x, particles)
    H = pot.hessian(x)
    scale = np.abs(H).max()
    assert blocks.shape == (particles.size, d, d) and particles.size >= 10
    for s, i in enumerate(particles):
        rows = row[i * d:(i + 1) * d]
        np.testing.assert_allclose(blocks[s], H[np.ix_(rows, rows)], rtol=0, atol=1e-12 * scale)
    assert np.abs(blocks).max() > 1e-3 * scale  # contacts (and, walled, walls) among the listed particles
    np.testing.assert_allclose(Potential.own_hessian_blocks(pot, x, particles), blocks, rtol=0, atol=1e-12 * scale)


def test_sparse_hessian_with_pinned_particles_drops_their_dof():
    system = get_system("disks", n=30, phi=1.0, seed=2)
    base = system.potential
    pot = SoftDisks(base.radii, base.box, pinned=[0, 7, 29])
    x = np.asarray(system.start, dtype=np.float64).ravel()
    assert pot.nfree == pot.ndof - 6
    H = pot.hessian(x)
    np.testing.assert_allclose(pot.hessian_sparse(x).toarray(), H, rtol=0, atol=1e-12 * np.abs(H).max())


@pytest.mark.parametrize("kw", [CASES[1], CASES[3], CASES[4]], ids=["2d-walls-a2.5", "2d-walls-a3", "3d-periodic-a2"])
def test_sparse_hessian_is_the_derivative_of_the_gradient(kw):
    """H v against central differences of the analytic gradient along random directions."""
    pot, x = _case(kw)
    Hs = pot.hessian_sparse(x)
    rng = np.random.default_rng(0)
    length = float(np.mean(pot.radii))
    h = 1e-6 * length
    free = pot.free_index
    for _ in range(3):
        v = np.zeros(pot.ndof)
        v[free] = rng.normal(size=free.size)
        v /= np.linalg.norm(v)
        fd = (pot.gradient(x + h * v) - pot.gradient(x - h * v))[free] / (2 * h)
        hv = Hs @ v[free]
        assert np.linalg.norm(hv - fd) <= 1e-6 * np.linalg.norm(hv)


def test_analytic_surfaces_get_the_csr_of_the_dense_hessian():
    for pot, x in ((Paper2D(), np.array([0.3, -0.2])), (MullerBrown(), np.array([-0.5, 1.4]))):
        Hs = pot.hessian_sparse(x)
        assert sparse.isspmatrix_csr(Hs)
        np.testing.assert_array_equal(Hs.toarray(), pot.hessian(x))


@pytest.mark.parametrize("kw", [CASES[0], CASES[4]], ids=["2d", "3d"])
def test_sparse_spectral_radius_equals_dense(kw):
    pot, x = _case(kw)
    H = pot.hessian(x)
    dense = spectral_radius(H)
    assert spectral_radius(pot.hessian_sparse(x)) == pytest.approx(dense, rel=1e-12)
    exact = float(np.max(np.abs(eigvalsh(H))))
    # power iteration approaches max |lambda| from below: a slight underestimate (documented)
    assert 0.9 * exact <= dense <= exact * (1 + 1e-12)
    assert stiffness(pot, x) == pytest.approx(dense, rel=1e-12)  # below the crossover: the dense Hessian
    assert pot.nfree < SPARSE_MIN_FREE_DOF


def test_sparse_hessian_n4096_has_no_dense_array():
    """N = 4096 (8190 free DOF; a dense Hessian would be 537 MB): the build's peak RSS growth is a few MB, and the
    matrix is the derivative of the gradient. Run in a fresh process so that its peak RSS starts low."""
    script = textwrap.dedent("""
        import json, resource, numpy as np
        from hydra_db.systems import get_system
        from hydra_db.engine.linalg import use_sparse, stiffness
        system = get_system("disks", n=4096, phi=0.9, seed=1)
        pot = system.potential
        x = np.asarray(system.start, dtype=np.float64).ravel()
        pot.hessian_sparse(x[:].copy())  # compile / load from cache
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        H = pot.hessian_sparse(x)
        lam = stiffness(pot, x)
        after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        v = np.random.default_rng(0).normal(size=pot.ndof); v[~pot.free_mask] = 0; v /= np.linalg.norm(v)
        h = 1e-6 * float(np.mean(pot.radii))
        fd = (pot.gradient(x + h * v) - pot.gradient(x - h * v))[pot.free_index] / (2 * h)
        hv = H @ v[pot.free_index]
        print(json.dumps(dict(shape=H.shape, nnz=int(H.nnz), grow_kb=after - before, sparse=use_sparse(pot),
                              lam=lam, err=float(np.linalg.norm(hv - fd) / np.linalg.norm(hv)))))
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300, check=True)
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["shape"] == [8190, 8190] and res["sparse"]
    assert res["nnz"] <= 30 * 8190  # O(N): ~ (1 + contacts per disk) * dim^2 entries per row block
    assert res["grow_kb"] < 50_000  # a dense 8190^2 array alone is 524,000 kB
    assert res["err"] <= 1e-6
    assert res["lam"] > 0

"""The protocol every potential meets.

Coordinates are flat float64 arrays of length ``ndof = n_particles * dim`` (full positions, pinned
particles included); a string of ``m`` images is an ``(m, ndof)`` array. Gradients are returned at full
length with the components of pinned DOF set to zero, so an integrator can step every DOF and pinned
particles never move. Hessians are over the free DOF only (``free_index``), which is where the index of a
critical point is counted.

Positions of periodic systems may be unwrapped: the potential applies the minimum image itself, and
:meth:`displacement` gives the minimum-image difference of two configurations, which is what tangents,
arclengths and distances must use.
"""

from __future__ import annotations

from typing import Any

import numpy as np


class Potential:
    """Base class: subclasses implement ``_energy_gradient_batch`` and ``hessian``; the rest follows."""

    dim: int
    n_particles: int
    kind: str = "abstract"

    def __init__(self, dim: int, n_particles: int, free_mask: np.ndarray | None = None) -> None:
        self.dim = int(dim)
        self.n_particles = int(n_particles)
        mask = np.ones(self.ndof, dtype=bool) if free_mask is None else np.asarray(free_mask, dtype=bool).copy()
        if mask.shape != (self.ndof,):
            raise ValueError(f"free_mask must have shape ({self.ndof},), got {mask.shape}")
        mask.setflags(write=False)
        self.free_mask = mask
        self.free_index = np.flatnonzero(mask)
        self.free_index.setflags(write=False)

    @property
    def energy_scale(self) -> float:
        """The energy unit of the surface (epsilon for particle systems; 1 for the analytic surfaces, which are
        given in their own units). Every engine threshold on energies is relative to it."""
        return 1.0

    @property
    def length_scale(self) -> float:
        """The length unit of the surface (the mean contact distance for particle systems; 1 for the analytic
        surfaces). Every engine threshold on lengths and gradients (energy_scale / length_scale) uses it."""
        return 1.0

    @property
    def bounded_curvature(self) -> bool:
        """Whether the Hessian stays bounded near every configuration (True for smooth surfaces). The engine's
        long descent steps rely on it: where it is False, a stiffness measured at one point does not bound the
        curvature a step away (soft contacts with alpha < 2, whose curvature diverges as a contact opens)."""
        return True

    @property
    def ndof(self) -> int:
        return self.n_particles * self.dim

    @property
    def nfree(self) -> int:
        return int(self.free_index.size)

    # -- batched evaluation: the one thing a subclass must supply -------------------------------
    def _energy_gradient_batch(self, X: np.ndarray, E: np.ndarray, G: np.ndarray) -> None:
        """Fill E (m,) and G (m, ndof) in place for images X (m, ndof); G zero on pinned DOF."""
        raise NotImplementedError

    def energy_gradient_batch(self, X: np.ndarray, out: tuple[np.ndarray, np.ndarray] | None = None):
        X = np.ascontiguousarray(X, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != self.ndof:
            raise ValueError(f"images must have shape (m, {self.ndof}), got {X.shape}")
        if out is None:
            out = (np.empty(X.shape[0]), np.empty_like(X))
        self._energy_gradient_batch(X, out[0], out[1])
        return out

    def energy_batch(self, X: np.ndarray) -> np.ndarray:
        return self.energy_gradient_batch(X)[0]

    def gradient_batch(self, X: np.ndarray) -> np.ndarray:
        return self.energy_gradient_batch(X)[1]

    def energy_gradient(self, x: np.ndarray) -> tuple[float, np.ndarray]:
        E, G = self.energy_gradient_batch(np.asarray(x, dtype=np.float64).reshape(1, -1))
        return float(E[0]), G[0]

    def energy(self, x: np.ndarray) -> float:
        return self.energy_gradient(x)[0]

    def gradient(self, x: np.ndarray) -> np.ndarray:
        return self.energy_gradient(x)[1]

    def free_state(self, x: np.ndarray) -> tuple[float, np.ndarray, float, np.ndarray]:
        """(energy, gradient over the free DOF, its max |.|, rattler_mask) at x: what a refinement judges at
        every trial point (a subclass may answer in one compiled call)."""
        energy, g = self.energy_gradient(x)
        gf = g[self.free_index]
        return energy, gf, (float(np.max(np.abs(gf))) if gf.size else 0.0), self.rattler_mask(x)

    def numba_kernel(self):
        """``(fn, args)`` such that ``fn(X, E, G, args)`` fills E (m,) and G (m, ndof) for images X and can be
        called from nopython code, so an engine loop can be compiled end to end. G is zero on pinned DOF."""
        raise NotImplementedError(f"{type(self).__name__} has no numba kernel")

    # -- second derivatives ------------------------------------------------------------------------
    def hessian(self, x: np.ndarray) -> np.ndarray:
        """Analytic Hessian over the free DOF, shape (nfree, nfree)."""
        raise NotImplementedError

    def hessian_sparse(self, x: np.ndarray):
        """The free-DOF Hessian as a scipy.sparse CSR matrix (nfree, nfree). This default converts the dense
        :meth:`hessian` (fine for the few-DOF analytic surfaces); particle systems build it in O(N) memory."""
        from scipy import sparse

        return sparse.csr_matrix(self.hessian(x))

    # -- geometry ----------------------------------------------------------------------------------
    def displacement(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """a - b, taking the minimum image per particle where the box is periodic. Works on (..., ndof)."""
        return np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)

    def period(self, dof: int) -> float | None:
        """The period of coordinate ``dof`` under :meth:`displacement` (None: not periodic)."""
        return None

    def wrap(self, x: np.ndarray) -> np.ndarray:
        """Positions mapped into the primary box (identity for non-periodic systems)."""
        return np.array(x, dtype=np.float64, copy=True)

    def contact_pairs(self, x: np.ndarray) -> np.ndarray:
        """Pairs (i, j), i < j, of particles in contact; none for systems without particles in contact."""
        return np.empty((0, 2), dtype=np.int64)

    def marginal_rattlers(self, x: np.ndarray, rel: float, rattlers=None) -> np.ndarray:
        """True for rattlers that only touch: every contact's overlap at most ``rel`` times the median overlap of
        the packing's contacts (none for systems without particles in contact). ``rattlers``: rattler_mask at x,
        if the caller has it."""
        return np.zeros(self.n_particles, dtype=bool)

    def own_hessian_blocks(self, x: np.ndarray, particles) -> np.ndarray:
        """(k, dim, dim): the diagonal dim x dim block of the Hessian of each listed particle (every DOF of a
        listed particle free). This default slices :meth:`hessian_sparse`; particle systems answer from the
        contacts alone."""
        H = self.hessian_sparse(x)
        free_pos = np.full(self.ndof, -1, dtype=np.int64)
        free_pos[self.free_index] = np.arange(self.nfree)
        out = np.empty((len(particles), self.dim, self.dim))
        for s, i in enumerate(np.asarray(particles, dtype=np.int64)):
            rows = free_pos[i * self.dim:(i + 1) * self.dim]
            out[s] = H[rows][:, rows].toarray()
        return out

    def rattler_mask(self, x: np.ndarray) -> np.ndarray:
        """True for particles that are rattlers (fewer than dim+1 contacts, removed recursively)."""
        return np.zeros(self.n_particles, dtype=bool)

    def spec(self) -> dict[str, Any]:
        """The JSON system-file description of this potential (without positions)."""
        raise NotImplementedError

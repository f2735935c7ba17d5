"""Soft repulsive disks (2-D) or spheres (3-D) in a periodic or walled rectangular box.

The paper's Eq. 2 (Moakler & Newhall) with kappa = epsilon:

    V = sum_{i<j} epsilon (1 - r_ij / sigma_ij)**alpha   for r_ij < sigma_ij,   sigma_ij = R_i + R_j

alpha = 2 is the harmonic law of the paper; alpha = 5/2 is Hertzian. Any alpha > 1 gives a continuous
force. For alpha = 2 the Hessian jumps at contact (phi'' goes from 2 epsilon/sigma**2 to 0), and for
1 < alpha < 2 it diverges there, so Hessian-based checks of configurations with a contact at r ~ sigma
need care.

In a periodic box every pair interacts through its nearest image (minimum-image convention), which is the
full periodic potential as long as every box side is at least twice the largest sigma. In a walled box
(walls at 0 and L on each axis) every disk also feels epsilon (1 - D/R_i)**alpha from each wall at
distance D < R_i from its centre.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..errors import HydraInputError
from . import kernels
from .base import Potential

BOUNDARIES = ("periodic", "walls")
# The smallest contact exponent the engine supports (issue 10: the hand-off works from alpha = 1.5 to 3).
MIN_ALPHA = 1.5
NEIGHBOR_METHODS = ("auto", "all_pairs", "cells", "verlet_lists")
# Above this many particles "auto" uses Verlet lists, at or below it all pairs. Measured (2026-12-16, CPU time,
# benchmarks/bench_kernels.py and a fast descent + 4 climbs): N = 64 1.9 vs 6.1 us per image, 0.38 vs 0.60 s per
# run; paper24 (24) 0.045 s either way. Verlet lists give the all-pairs result bit for bit, so the choice only
# changes speed.
VERLET_MIN_PARTICLES = 32
# Verlet skin as a fraction of the largest contact distance 2*max(R): a list holds the pairs within sigma_ij + skin
# and is rebuilt once a particle has moved skin/2 (benchmarks/bench_kernels.py).
VERLET_SKIN_FRACTION = 0.2
# Verlet lists kept per potential, one per row of a batch (a climbing string has n_images - 1 moving rows); rows
# beyond share slots (row % slots) and then rebuild more often, with the same result.
VERLET_SLOTS = 16
# Two centres closer than this fraction of their contact distance coincide: no force direction between them.
COINCIDENT_REL = 1e-12


def _finite_positive(value: Any, name: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise HydraInputError(f"{name} must be a positive number, got {value!r}") from None
    if not math.isfinite(v) or v <= 0.0:
        raise HydraInputError(f"{name} must be a finite number > 0, got {value!r}")
    return v


def _positive_vector(value: Any, name: str, what: str, size_ok) -> np.ndarray:
    """A 1-D float64 array of finite entries > 0 whose size passes ``size_ok``."""
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise HydraInputError(f"{name} must be {what}, got {value!r}") from None
    if arr.ndim != 1 or not size_ok(arr.size):
        raise HydraInputError(f"{name} must be {what}, got shape {arr.shape}")
    bad = np.flatnonzero(~np.isfinite(arr) | (arr <= 0.0))
    if bad.size:
        raise HydraInputError(f"{name} must be finite and > 0; bad entries at indices {bad[:10].tolist()}")
    return arr


class SoftDisks(Potential):
    """Soft disks of the given radii in a rectangular box.

    Parameters
    ----------
    radii : (n,) radii R_i > 0.
    box : (dim,) side lengths, dim 2 (disks) or 3 (spheres).
    boundary : "periodic" (minimum image) or "walls" (hard-soft walls at 0 and L on each axis).
    alpha : contact exponent >= MIN_ALPHA = 1.5 (2 harmonic, 2.5 Hertzian).
    epsilon : energy scale > 0.
    pinned : indices of particles held fixed. Default: [0] for periodic boxes (removes the dim zero modes of
        rigid translation), none for walled boxes. Pass [] for none.
    neighbor : "auto" (all pairs up to 32 particles, else Verlet lists), "all_pairs", "cells" (a cell list per
        image and call) or "verlet_lists" (Verlet lists kept between calls, rebuilt through a cell list). A
        periodic box with fewer than 3 cells per side has a single cell: "cells" is then all pairs, and
        "verlet_lists" rebuilds its lists by all pairs.
    """

    kind = "soft_disks"

    def __init__(
        self,
        radii: Sequence[float] | np.ndarray,
        box: Sequence[float] | np.ndarray,
        boundary: str = "periodic",
        alpha: float = 2.0,
        epsilon: float = 1.0,
        pinned: Sequence[int] | None = None,
        neighbor: str = "auto",
    ) -> None:
        radii_arr = self._validate_radii(radii)
        box_arr = self._validate_box(box)
        if boundary not in BOUNDARIES:
            raise HydraInputError(f"boundary must be one of {BOUNDARIES}, got {boundary!r}")
        self.alpha = _finite_positive(alpha, "alpha")
        if self.alpha <= 1.0:
            raise HydraInputError(f"alpha must be > 1 (2 harmonic, 2.5 Hertzian), got {alpha!r}")
        if self.alpha < MIN_ALPHA:
            raise HydraInputError(
                f"alpha = {alpha!r} is not supported: allowed alpha >= {MIN_ALPHA} (2 harmonic, 2.5 Hertzian). Below "
                f"{MIN_ALPHA} the contact curvature diverges as overlap**(alpha - 2) so fast that descents stop at "
                "non-minima (measured at alpha = 1.2)")
        self.epsilon = _finite_positive(epsilon, "epsilon")
        if neighbor not in NEIGHBOR_METHODS:
            raise HydraInputError(f"neighbor must be one of {NEIGHBOR_METHODS}, got {neighbor!r}")
        diameter = 2.0 * float(radii_arr.max())
        if np.any(box_arr < diameter):
            raise HydraInputError(
                f"box sides must be at least the largest particle diameter 2*max(radii) = {diameter:g}, got {box_arr.tolist()}"
            )
        if boundary == "periodic" and np.any(box_arr < 2.0 * diameter):
            # The minimum image sees one copy of each neighbour only when the contact range 2*max(R) <= L/2;
            # a smaller periodic box would silently drop a particle's overlaps with its other images.
            raise HydraInputError(
                f"periodic box sides must be at least twice the largest contact distance 2*(2*max(radii)) = "
                f"{2.0 * diameter:g} for the minimum-image convention, got {box_arr.tolist()}"
            )
        n = radii_arr.size
        dim = box_arr.size
        pinned_list = self._validate_pinned(pinned, n, boundary)
        if len(pinned_list) == n:
            raise HydraInputError(f"pinned holds all {n} particles: the system has no free degrees of freedom "
                                  "(pin at most n - 1 particles)")

        free = np.ones((n, dim), dtype=bool)
        free[pinned_list] = False
        super().__init__(dim=dim, n_particles=n, free_mask=free.ravel())

        radii_arr.setflags(write=False)
        box_arr.setflags(write=False)
        self.radii = radii_arr
        self.box = box_arr
        self.boundary = boundary
        self.periodic = boundary == "periodic"
        self.pinned = tuple(pinned_list)
        self.neighbor = neighbor
        self.method = self._choose_method(neighbor)
        # every pair the search must find lies within the largest sigma (plus the skin for Verlet lists), so with
        # cells at least that wide it is in the same or an adjacent cell
        self._skin = VERLET_SKIN_FRACTION * diameter if self.method == "verlet_lists" else 0.0
        self._n_cells = self._cell_grid(diameter + self._skin)
        self.uses_cells = bool(np.prod(self._n_cells) > 1)
        if self.method == "cells" and not self.uses_cells:
            self.method = "all_pairs"
        self._strides = kernels.row_major_strides(self._n_cells)
        self._cell_table = kernels.neighbour_cell_table(self._n_cells, self.periodic)
        self._sides_all = np.tile(self.box, n)  # box side per DOF (_sides)
        self._sides_all.setflags(write=False)
        self._free_pos = np.full(self.ndof, -1, dtype=np.int64)  # row of each DOF among the free DOF (-1: pinned)
        self._free_pos[self.free_index] = np.arange(self.nfree)
        slots, capacity = (VERLET_SLOTS, self._verlet_capacity(diameter + self._skin)) if self.method == "verlet_lists" else (1, 1)
        method_code = {"all_pairs": kernels.ALL_PAIRS, "cells": kernels.CELLS, "verlet_lists": kernels.VERLET}[self.method]
        self._kernel_args = (self.radii, self.box, self.periodic, not self.periodic, self.alpha, self.epsilon,
                             self.free_mask, method_code, self._n_cells, self._strides, self._cell_table, self._skin,
                             np.empty(self.ndof), kernels.cell_scratch(n, dim, self._cell_table.shape[0]),
                             kernels.verlet_state(n, dim, slots, capacity))

    # -- validation ----------------------------------------------------------------------------
    @staticmethod
    def _validate_radii(radii) -> np.ndarray:
        return _positive_vector(radii, "radii", "a non-empty list of radii", lambda size: size >= 1)

    @staticmethod
    def _validate_box(box) -> np.ndarray:
        return _positive_vector(box, "box", "a list of 2 or 3 side lengths (dim 2 or 3)", lambda size: size in (2, 3))

    @staticmethod
    def _validate_pinned(pinned, n: int, boundary: str) -> list[int]:
        if pinned is None:
            return [0] if boundary == "periodic" else []
        try:
            items = list(pinned)
        except TypeError:
            raise HydraInputError(f"pinned must be a list of particle indices in [0, {n}), got {pinned!r}") from None
        out: list[int] = []
        for p in items:
            if isinstance(p, (bool, np.bool_)) or not isinstance(p, (int, np.integer)):
                raise HydraInputError(f"pinned must be a list of integer particle indices in [0, {n}), got {p!r}")
            if not 0 <= int(p) < n:
                raise HydraInputError(f"pinned index {int(p)} out of range: must be in [0, {n})")
            if int(p) in out:
                raise HydraInputError(f"pinned index {int(p)} given twice")
            out.append(int(p))
        return sorted(out)

    def _choose_method(self, neighbor: str) -> str:
        if neighbor == "auto":
            return "verlet_lists" if self.n_particles > VERLET_MIN_PARTICLES else "all_pairs"
        return neighbor

    def _cell_grid(self, reach: float) -> np.ndarray:
        """Cells per side, each side >= reach; a single cell when a periodic side would have fewer than 3 (the
        half-shell search would visit a neighbour cell twice) or for all pairs."""
        n_cells = np.maximum(np.floor(self.box / reach).astype(np.int64), 1)
        if self.method == "all_pairs" or (self.periodic and np.any(n_cells < 3)):
            return np.ones(self.dim, dtype=np.int64)
        return n_cells

    def _verlet_capacity(self, reach: float) -> int:
        """Pairs one Verlet list can hold: twice the count expected at the system's number density within the
        largest reach (a uniform packing), at least 8 per particle, at most all pairs. A denser configuration
        overflows and is evaluated through the cell path instead (same energy, to rounding)."""
        n = self.n_particles
        ball = math.pi * reach**2 if self.dim == 2 else 4.0 / 3.0 * math.pi * reach**3
        per_particle = max(8.0, n / float(np.prod(self.box)) * ball)  # twice the expected n*rho*ball/2
        return int(min(n * (n - 1) // 2 + 1, math.ceil(n * per_particle)))

    # -- scales --------------------------------------------------------------------------------
    @property
    def energy_scale(self) -> float:
        return self.epsilon

    @property
    def bounded_curvature(self) -> bool:
        # phi'' ~ overlap**(alpha - 2): bounded for alpha >= 2 (harmonic: a jump at contact), divergent below
        return self.alpha >= 2.0

    @property
    def length_scale(self) -> float:
        """Mean contact distance sigma_ij = R_i + R_j over all pairs (2 * mean radius): a property of the system
        alone, so every configuration and every worker of a run uses the same unit."""
        return 2.0 * float(np.mean(self.radii))

    # -- evaluation ----------------------------------------------------------------------------
    def numba_kernel(self):
        """``(fn, args)``: ``fn(X, E, G, args)`` fills energies and gradients from nopython code."""
        return kernels.soft_disks_kernel, self._kernel_args

    def _energy_gradient_batch(self, X, E, G):
        kernels.soft_disks_kernel(X, E, G, self._kernel_args)

    def free_state(self, x) -> tuple[float, np.ndarray, float, np.ndarray]:
        # one compiled call instead of four Python-level ones (~30 -> ~14 us on paper24, every trial point)
        X = self._flat(x).reshape(1, -1)
        E = np.empty(1)
        G = np.empty((1, self.ndof))
        gf, gmax, rattlers = kernels._free_state_at(X, E, G, self._kernel_args, self.free_index, self.radii, self.box,
                                                    self.periodic, self._n_cells, self._strides, self._cell_table)
        return float(E[0]), gf, float(gmax), rattlers

    def _flat(self, x) -> np.ndarray:
        x = np.ascontiguousarray(x, dtype=np.float64).reshape(-1)
        if x.size != self.ndof:
            raise HydraInputError(f"positions must have {self.ndof} = n_particles*dim entries, got {x.size}")
        return x

    def _pairs(self, x) -> np.ndarray:
        # contact_pairs in the cell search's order: what only counts contacts needs no sort
        return kernels._contacts_cells(x, self.radii, self.box, self.periodic, self._n_cells, self._strides,
                                       self._cell_table)

    def contact_pairs(self, x) -> np.ndarray:
        """(k, 2) int array of pairs i < j with r_ij < sigma_ij, sorted lexicographically."""
        return kernels._sorted_pairs(self._pairs(self._flat(x)), self.n_particles)

    def wall_contacts(self, x) -> np.ndarray:
        """(k, 3) int rows (particle, axis, side) of disks touching a wall (side 0: wall at 0, 1: wall at L).
        Empty for periodic boxes."""
        x = self._flat(x)
        if self.periodic:
            return np.empty((0, 3), dtype=np.int64)
        return kernels._wall_contacts(x, self.radii, self.box)

    def rattler_mask(self, x) -> np.ndarray:
        """True for rattlers: fewer than dim+1 contacts (wall contacts count), removed recursively."""
        return kernels._rattlers_at(self._flat(x), self.radii, self.box, self.periodic, self._n_cells, self._strides,
                                    self._cell_table)

    def marginal_rattlers(self, x, rel: float, rattlers=None) -> np.ndarray:
        """True for rattlers (rattler_mask) whose every contact overlaps by at most ``rel`` times the median
        relative overlap 1 - r/sigma of the packing's contacts, and that touch no wall: particles coming free.
        A gate (a rattler squeezed between two contacts at the packing's own force, a real negative mode) is
        not one."""
        x = self._flat(x)
        out = self.rattler_mask(x) if rattlers is None else np.asarray(rattlers, dtype=bool).copy()
        if not out.any():
            return out
        pressed = np.zeros(self.n_particles, dtype=bool)
        pressed[self.wall_contacts(x)[:, 0]] = True
        pairs = self._pairs(x)
        if pairs.shape[0]:
            P = x.reshape(-1, self.dim)
            gap = self.displacement(P[pairs[:, 0]], P[pairs[:, 1]])
            overlap = 1.0 - np.linalg.norm(gap, axis=1) / (self.radii[pairs[:, 0]] + self.radii[pairs[:, 1]])
            big = overlap > rel * float(np.median(overlap))
            pressed[pairs[big, 0]] = True
            pressed[pairs[big, 1]] = True
        return out & ~pressed

    def hessian(self, x) -> np.ndarray:
        """Analytic Hessian over the free DOF, shape (nfree, nfree)."""
        return kernels._dense_hessian(self._flat(x), self.radii, self.box, self.periodic, self.alpha, self.epsilon,
                                      self._free_pos, self.nfree, self._n_cells, self._strides, self._cell_table)

    def _hessian_triplets(self, x):
        x = self._flat(x)
        return kernels._hessian_coo(x, self.contact_pairs(x), self.radii, self.box, self.periodic, not self.periodic,
                                    self.alpha, self.epsilon, self._free_pos)

    def own_hessian_blocks(self, x, particles) -> np.ndarray:
        """(k, dim, dim): each listed particle's diagonal block of the Hessian (its own curvature), from its
        contacts alone (kernels._own_blocks); the same numbers as the full Hessian's blocks."""
        x = self._flat(x)
        particles = np.asarray(particles, dtype=np.int64)
        return kernels._own_blocks(x, self._pairs(x), particles, self.radii, self.box, self.periodic,
                                   not self.periodic, self.alpha, self.epsilon)

    def hessian_sparse(self, x):
        """The free-DOF Hessian as scipy.sparse CSR (nfree, nfree), built from the contact list in O(N) memory:
        no ndof x ndof array (the dense one is 537 MB at N = 4096)."""
        from scipy import sparse

        rows, cols, vals = self._hessian_triplets(x)
        return sparse.csr_matrix((vals, (rows, cols)), shape=(self.nfree, self.nfree))

    # -- geometry ------------------------------------------------------------------------------
    def _sides(self, shape) -> np.ndarray:
        # box side per entry of a (..., k*dim) array of flat positions (k = n_particles or any subset)
        if len(shape) == 0 or shape[-1] % self.dim:
            raise HydraInputError(f"positions need a last axis that is a multiple of dim={self.dim}, got shape {shape}")
        if shape[-1] == self.ndof:  # the common case, kept: np.tile was half of a displacement's time
            return self._sides_all
        return np.tile(self.box, shape[-1] // self.dim)

    def period(self, dof: int) -> float | None:
        return float(self.box[int(dof) % self.dim]) if self.periodic else None

    def displacement(self, a, b) -> np.ndarray:
        """a - b with the minimum image per particle coordinate (periodic); plain difference for walls.
        Works on (..., ndof) arrays, and on (..., k*dim) slices of particles."""
        a = np.asarray(a, dtype=np.float64)
        b = np.asarray(b, dtype=np.float64)
        if self.periodic and a.shape == b.shape == (self.ndof,):  # two configurations: the engine's common case
            return kernels._min_image_difference(a, b, self._sides_all)
        d = a - b
        if not self.periodic:
            return d
        side = self._sides(d.shape)
        shift = d / side  # in place from here: dedup calls this on thousands of candidates at once
        shift += 0.5
        np.floor(shift, out=shift)
        shift *= side
        d -= shift
        return d

    def wrap(self, x) -> np.ndarray:
        """Positions mapped into [0, L) per axis (periodic); a copy unchanged for walls."""
        x = np.array(x, dtype=np.float64, copy=True)
        if not self.periodic:
            return x
        side = self._sides(x.shape)
        wrapped = x - side * np.floor(x / side)
        # x slightly below 0 can round to exactly L; keep the half-open interval
        return np.where(wrapped >= side, wrapped - side, wrapped)

    def spec(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "radii": self.radii.tolist(),
            "box": self.box.tolist(),
            "boundary": self.boundary,
            "alpha": self.alpha,
            "epsilon": self.epsilon,
            "pinned": list(self.pinned),
        }

    def __repr__(self) -> str:
        return (f"SoftDisks(n={self.n_particles}, dim={self.dim}, box={self.box.tolist()}, boundary={self.boundary!r}, "
                f"alpha={self.alpha}, epsilon={self.epsilon}, pinned={list(self.pinned)}, neighbor={self.method!r})")


def check_positions(potential: Potential, x) -> np.ndarray:
    """Validate a configuration for ``potential``; return it as a flat float64 array.

    Raises HydraInputError for a wrong size, NaN/inf coordinates, coincident particles (distance below
    1e-12 sigma, minimum image) and, for walled boxes, centres outside the box. Periodic positions outside
    the box are fine (they wrap).
    """
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise HydraInputError("positions must be an array of numbers") from None
    if arr.size != potential.ndof or arr.ndim not in (1, 2) or (arr.ndim == 2 and arr.shape[1] != potential.dim):
        raise HydraInputError(
            f"positions must have shape ({potential.ndof},) or ({potential.n_particles}, {potential.dim}), got {arr.shape}"
        )
    flat = np.ascontiguousarray(arr.reshape(-1))
    if not np.all(np.isfinite(flat)):
        bad = np.flatnonzero(~np.isfinite(flat)) // potential.dim
        raise HydraInputError(f"positions must be finite; NaN/inf for particles {np.unique(bad)[:10].tolist()}")
    if isinstance(potential, SoftDisks):
        pts = flat.reshape(potential.n_particles, potential.dim)
        if not potential.periodic:
            outside = np.flatnonzero(np.any((pts < 0.0) | (pts > potential.box), axis=1))
            if outside.size:
                raise HydraInputError(
                    f"positions outside the walled box [0, L] for particles {outside[:10].tolist()} (box {potential.box.tolist()})"
                )
        _check_coincident(potential, flat)
    return flat


def _check_coincident(potential: SoftDisks, flat: np.ndarray) -> None:
    # only pairs in contact can be closer than COINCIDENT_REL sigma, so the contact list is a complete candidate
    # set; sorted, so that the message names the first such pair (one compiled pass: every API call checks its
    # input, and the numpy version was ~60 us on paper24, a few percent of a fast string)
    pairs = potential.contact_pairs(flat)
    p = kernels._first_coincident(flat, pairs, potential.radii, potential.box, potential.periodic, COINCIDENT_REL)
    if p < 0:
        return
    i, j = (int(k) for k in pairs[p])
    dim = potential.dim
    r = float(np.linalg.norm(potential.displacement(flat[i * dim:(i + 1) * dim], flat[j * dim:(j + 1) * dim])))
    raise HydraInputError(f"positions: particles {i} and {j} coincide (distance {r:.3g})")

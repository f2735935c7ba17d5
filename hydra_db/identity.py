"""When are two configurations the same state? Distances and contact-network hashes.

Every difference goes through ``potential.displacement`` (minimum image per particle), so a disk at
x = 0.001 and the same disk at x = 0.999 in a unit periodic box are 0.002 apart. Rattlers (particles
with too few contacts to be held in place) can sit anywhere in their cage without changing the state, so
callers exclude them, typically the union of both states' rattler masks.
"""

from __future__ import annotations

import hashlib

import numpy as np

from .errors import HydraInputError
from .potentials.base import Potential

NO_CONTACTS_HASH = "none"


def rattler_mask(potential: Potential, x: np.ndarray) -> np.ndarray:
    """(n_particles,) bool: True for rattlers (fewer than dim+1 contacts, removed recursively)."""
    return np.asarray(potential.rattler_mask(x), dtype=bool)


def _exclude_mask(potential: Potential, exclude) -> np.ndarray:
    if exclude is None:
        return np.zeros(potential.n_particles, dtype=bool)
    mask = np.asarray(exclude)
    if mask.dtype != bool or mask.shape != (potential.n_particles,):
        raise HydraInputError(
            f"exclude must be a bool mask of shape ({potential.n_particles},) (one entry per particle), "
            f"got dtype {mask.dtype} shape {mask.shape}"
        )
    return mask


def state_distance(potential: Potential, a: np.ndarray, b: np.ndarray, exclude=None,
                   permutation_invariant: bool = False) -> float:
    """Euclidean norm of the minimum-image displacement a - b over particles not in ``exclude``.

    With ``permutation_invariant=True`` (soft disks only), identical disks (same radius) may be relabelled:
    each species' free, non-excluded particles of ``b`` are matched to those of ``a`` by the assignment
    minimising the summed squared minimum-image distance (Hungarian algorithm,
    ``scipy.optimize.linear_sum_assignment``). Pinned particles keep their labels: they define the frame.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.shape != (potential.ndof,) or b.shape != (potential.ndof,):
        raise HydraInputError(f"state_distance needs two configurations of shape ({potential.ndof},), got {a.shape} and {b.shape}")
    mask = _exclude_mask(potential, exclude)
    d = potential.displacement(a, b).reshape(potential.n_particles, potential.dim)
    if not permutation_invariant:
        return float(np.sqrt(np.sum(d[~mask] ** 2)))
    radii = getattr(potential, "radii", None)
    if radii is None:
        raise HydraInputError("permutation_invariant=True needs a particle system with radii (soft_disks)")
    return _matched_distance(potential, a, b, mask, np.asarray(radii))


def _matched_distance(potential, a, b, mask, radii) -> float:
    from scipy.optimize import linear_sum_assignment

    n, dim = potential.n_particles, potential.dim
    pa = a.reshape(n, dim)
    pb = b.reshape(n, dim)
    # pinned particles keep their labels
    pinned = ~potential.free_mask.reshape(n, dim).all(axis=1)
    keep = ~mask
    total = float(np.sum(potential.displacement(a, b).reshape(n, dim)[keep & pinned] ** 2))
    movable = keep & ~pinned
    for radius in np.unique(radii[movable]):
        idx = np.flatnonzero(movable & (radii == radius))
        # (k, k, dim) pairwise minimum-image differences between a's and b's particles of this species
        diff = _min_image_pairs(potential, pa[idx][:, None, :] - pb[idx][None, :, :])
        cost = np.sum(diff**2, axis=2)
        rows, cols = linear_sum_assignment(cost)
        total += float(cost[rows, cols].sum())
    return float(np.sqrt(total))


def _min_image_pairs(potential, diff: np.ndarray) -> np.ndarray:
    """Minimum image of (..., dim) particle differences."""
    box = getattr(potential, "box", None)
    if box is None or not getattr(potential, "periodic", False):
        return diff
    return diff - box * np.floor(diff / box + 0.5)


def contact_hash(potential: Potential, x: np.ndarray) -> str:
    """Short stable hex hash of the contact network with rattlers removed.

    Hashes the sorted (i, j) contact pairs between non-rattlers (and, for walled boxes, the non-rattlers'
    wall contacts (particle, axis, side)), with n_particles and dim. Invariant under wrapping periodic
    positions; changes when a contact forms or breaks. Systems without contacts (analytic surfaces)
    hash to ``"none"``.
    """
    if potential.kind != "soft_disks":
        return NO_CONTACTS_HASH
    rattlers = rattler_mask(potential, x)
    pairs = np.asarray(potential.contact_pairs(x), dtype=np.int64).reshape(-1, 2)
    pairs = pairs[~(rattlers[pairs[:, 0]] | rattlers[pairs[:, 1]])]
    pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
    h = hashlib.sha256()
    h.update(np.array([potential.n_particles, potential.dim], dtype="<i8").tobytes())
    h.update(np.ascontiguousarray(pairs, dtype="<i8").tobytes())
    walls_fn = getattr(potential, "wall_contacts", None)
    if walls_fn is not None:
        walls = np.asarray(walls_fn(x), dtype=np.int64).reshape(-1, 3)
        walls = walls[~rattlers[walls[:, 0]]]
        walls = walls[np.lexsort((walls[:, 2], walls[:, 1], walls[:, 0]))]
        h.update(b"walls")
        h.update(np.ascontiguousarray(walls, dtype="<i8").tobytes())
    return h.hexdigest()[:16]

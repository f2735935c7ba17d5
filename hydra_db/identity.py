"""When are two configurations the same state? Distances, contact networks, and the identity rule.

Every difference goes through ``potential.displacement`` (minimum image per particle), so a disk at
x = 0.001 and the same disk at x = 0.999 in a unit periodic box are 0.002 apart. Rattlers (particles
with too few contacts to be held in place) can sit anywhere in their cage without changing the state, so
callers exclude them, typically the union of both states' rattler masks.

**The identity rule** (:func:`identity_verdict`; the store's dedup, the engine's within-step dedup and the
early stop into a known saddle all call it). Two verified critical points ``p`` and ``q`` are one state when

1. their state distance (minimum image, rattlers of either state excluded) is at most ``tol``
   (``tol_min`` / ``tol_sad``); in ``paper`` mode (``strict=False``) that is all: the paper's saddles are
   accurate only to |grad V| ~ 1e-5, and its tolerance was designed for that;
2. (``fast``) their energies agree within what their accuracy allows, and
3. (``fast``, particle systems) their contact networks do not clearly differ.

*Accuracy of a critical point.* A point x with gradient g near the stationary point s it approximates,
with H the Hessian there and lambda the softest curvature of H over its non-zero modes, lies at
x - s = H^+ g + O(|g|^2) and has

    |x - s|  <= |g|_2 / lambda <= sqrt(nfree) g_max / lambda                       (offset)
    |E(x) - E(s)| = 1/2 g^T H^+ g <= nfree g_max^2 / (2 lambda)                    (energy error)

to second order, where g_max = max |dV/dx_i| over the free DOF (the stored ``grad_max``) and lambda comes
from the stored lowest eigenvalues (:func:`softest_curvature`). Both are scale-free: they follow from the
state's own gradient and curvature. Two copies p, q of one s therefore have

    |E_p - E_q| <= nfree (g_p^2 / lambda_p + g_q^2 / lambda_q) / 2 + ROUNDING_TERMS * u * E_unit,

the last term the rounding of a computed energy (u = 2.2e-16, E_unit = n_particles * epsilon for soft
particles, whose energy is a sum of O(n) pair terms each at most epsilon; max(|E_p|, |E_q|) for analytic
surfaces); ``ROUNDING_TERMS`` = 64 covers the ~2-6 contacts per particle of the pair sum and the
wrapped-versus-unwrapped evaluation, with room. A larger energy difference proves two distinct states.
On disks N = 64, phi = 0.9 two saddles 0.008 apart (< tol_sad = 0.01) with |grad V| <= 1e-12 differ by
2.2e-5 in energy against a bound of ~1e-12: two states (they also swap one contact).

*Contacts at the edge.* Pair distances of two copies differ by at most |Delta x_i - Delta x_j| <=
sqrt(2) (offset_p + offset_q) (a wall distance by at most offset_p + offset_q), so a pair (or a
particle-wall contact) that is at r < sigma - beta in one and r > sigma + beta in the other, 2 beta apart,
with the band

    beta = offset_p + offset_q + ROUNDING_TERMS * u * L          (L the largest box side: coordinate rounding)

cannot belong to two copies of one state: that is a clear contact change and makes two states. Pairs
inside the band (a marginal contact at r ~ sigma that one copy counts and the other does not, which flips
the contact hash) decide nothing. Equal contact hashes mean equal networks and skip the comparison; pairs
with a particle that rattles in *both* states are not compared (it sits anywhere in its cage), whereas a
particle that rattles in one state only is (if clear contacts hold it in the other, the states differ).

A state whose softest curvature is unknown (no non-zero mode among its stored lowest eigenvalues, e.g. with
three rattlers or more) and cannot be measured (``CriticalPoint.measure`` False) borrows the other state's:
copies of one stationary point share its Hessian. A pair with an unknown gradient, or with both curvatures
unknown, is compared by distance only: there is no bound to test against. Only the energy window of the
store's candidate query (dedup.py) limits what can match.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .errors import HydraInputError

if TYPE_CHECKING:  # (a runtime import would load the compiled kernels into every store client)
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
    if not permutation_invariant:
        return float(state_distances(potential, a, b[None, :], mask)[0])
    radii = getattr(potential, "radii", None)
    if radii is None:
        raise HydraInputError("permutation_invariant=True needs a particle system with radii (soft_disks)")
    return _matched_distance(potential, a, b, mask, np.asarray(radii))


def state_distances(potential: Potential, a: np.ndarray, others: np.ndarray, exclude=None,
                    exclude_others=None) -> np.ndarray:
    """(k,) Euclidean norms of the minimum-image displacements ``a - others[i]``: the batched kernel every
    identity distance is computed by (engine, store dedup, analyses).

    ``a`` (ndof,), ``others`` (k, ndof). A particle is left out of pair i when ``exclude`` (n_particles,) bool
    or ``exclude_others[i]`` ((k, n_particles) bool) marks it: pass both states' rattler masks to get the
    identity distance of each pair."""
    a = np.asarray(a, dtype=np.float64)
    others = np.asarray(others, dtype=np.float64)
    n, dim = potential.n_particles, potential.dim
    if a.shape != (potential.ndof,) or others.ndim != 2 or others.shape[1] != potential.ndof:
        raise HydraInputError(f"state_distances needs a configuration of shape ({potential.ndof},) and a stack of "
                              f"shape (k, {potential.ndof}), got {a.shape} and {others.shape}")
    d = potential.displacement(a[None, :], others).reshape(len(others), n, dim)
    sq = np.einsum("kpd,kpd->kp", d, d)  # (pairs, particles) squared per-particle distances
    left_out = _exclude_mask(potential, exclude)[None, :]
    if exclude_others is not None:
        theirs = np.asarray(exclude_others)
        if theirs.dtype != bool or theirs.shape != (len(others), n):
            raise HydraInputError(f"exclude_others must be a bool mask of shape ({len(others)}, {n}) (one row per "
                                  f"configuration), got dtype {theirs.dtype} shape {theirs.shape}")
        left_out = left_out | theirs
    if left_out.any():
        sq = np.where(left_out, 0.0, sq)
    return np.sqrt(sq.sum(axis=1))


def identity_distance(potential: Potential, a: np.ndarray, b: np.ndarray, rattlers_a=None, rattlers_b=None) -> float:
    """The identity distance of two states: :func:`state_distance` with the rattlers of either state excluded
    (computed here unless given as (n_particles,) bool masks). On surfaces without contacts (analytic
    surfaces) nothing is excluded and this is the minimum-image Euclidean distance."""
    ra = rattler_mask(potential, a) if rattlers_a is None else np.asarray(rattlers_a, dtype=bool)
    rb = rattler_mask(potential, b) if rattlers_b is None else np.asarray(rattlers_b, dtype=bool)
    return state_distance(potential, a, b, exclude=ra | rb)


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


# -- the identity rule -----------------------------------------------------------------------------------
ROUNDING_TERMS = 64.0  # rounding of a computed energy / pair distance in units of u * scale (module docstring)
UNIT_ROUNDOFF = float(np.finfo(np.float64).eps)

SAME = "same"
FAR = "distance"  # farther apart than tol
ENERGY = "energy"  # energies differ by more than the two states' accuracy allows
CONTACTS = "contacts"  # a contact clearly present in one and clearly absent in the other


def softest_curvature(eigenvalues, n_zero) -> float | None:
    """Smallest |lambda| over the non-zero modes among a state's stored lowest eigenvalues, or None when it is
    not among them (or they are not stored).

    The ``n_zero`` zero modes are the n_zero eigenvalues of smallest magnitude (every other mode lies above the
    zero threshold), so they are dropped by magnitude; the rest of the *lowest* eigenvalues (ascending, as
    stored) hold the softest non-zero mode only if a positive one remains after the negatives and zeros."""
    if eigenvalues is None or n_zero is None:
        return None
    lam = np.asarray(eigenvalues, dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(lam)):
        return None
    rest = lam[np.argsort(np.abs(lam), kind="stable")[int(n_zero):]]  # the stored non-zero modes
    # the eigenvalues not stored all lie above the stored ones: without a stored positive non-zero mode the
    # softest positive one is unknown
    if not np.any(rest > 0):
        return None
    return float(np.min(np.abs(rest)))


@dataclass
class CriticalPoint:
    """One verified critical point as the identity rule sees it.

    ``grad_max``: max |dV/dx| over the free DOF; ``softest``: :func:`softest_curvature` (None: unknown);
    ``rattlers`` and ``contact_hash`` are computed when first needed if not given. ``measure``: an unknown
    accuracy may be *measured* when the rule needs it (gradient and free-DOF Hessian eigenvalues at
    ``coords``, engine.verification); the store leaves it False and never computes inside its write
    transaction."""

    coords: np.ndarray
    energy: float
    grad_max: float | None = None
    softest: float | None = None
    rattlers: np.ndarray | None = None
    contact_hash: str | None = None
    measure: bool = False

    @classmethod
    def of(cls, coords, energy, grad_max=None, eigenvalues=None, n_zero=None, **kwargs) -> "CriticalPoint":
        """From what the engine reports and the store keeps: gradient, lowest eigenvalues, zero-mode count."""
        return cls(np.asarray(coords, dtype=np.float64), float(energy),
                   None if grad_max is None else float(grad_max), softest_curvature(eigenvalues, n_zero), **kwargs)

    def rattler_mask(self, potential) -> np.ndarray:
        if self.rattlers is None:
            self.rattlers = rattler_mask(potential, self.coords)
        return np.asarray(self.rattlers, dtype=bool)

    def hash(self, potential) -> str:
        if self.contact_hash is None:
            self.contact_hash = contact_hash(potential, self.coords)
        return self.contact_hash

    def accuracy_known(self, potential) -> bool:
        """True when grad_max and softest are known (measuring them first if ``measure`` allows)."""
        if (self.grad_max is None or self.softest is None) and self.measure:
            from .engine.verification import verify

            # expected index 0: the eigenvalues alone (no eigenvectors); the index itself is not checked here
            ver = verify(potential, self.coords, 0)
            self.grad_max = float(ver.grad_max)
            self.softest = softest_curvature(ver.eigenvalues, ver.n_zero)
            self.measure = False  # measured once
        return self.gradient_known() and self.softest is not None and self.softest > 0

    def gradient_known(self) -> bool:
        return self.grad_max is not None and bool(np.isfinite(self.grad_max))


def pair_curvatures(potential, p: CriticalPoint, q: CriticalPoint) -> tuple[float, float] | None:
    """The softest curvatures the bounds use for ``p`` and ``q``, or None when the pair's accuracy is unknown.

    Each state's own; a state whose curvature is unknown (its softest non-zero mode is not among its stored
    eigenvalues: many rattler zero modes) takes the other's: the rule asks whether the two could be copies of
    one stationary point, and copies share its Hessian. Both gradients must be known."""
    known_p, known_q = p.accuracy_known(potential), q.accuracy_known(potential)
    if not (p.gradient_known() and q.gradient_known()) or not (known_p or known_q):
        return None
    return (p.softest if known_p else q.softest), (q.softest if known_q else p.softest)


def _offset(potential, grad_max: float, softest: float) -> float:
    """Bound on |x - s|, the distance to the stationary point (module docstring)."""
    return float(np.sqrt(potential.nfree) * grad_max / softest)


def _energy_error(potential, grad_max: float, softest: float) -> float:
    """Bound on |E(x) - E(s)| to second order (module docstring)."""
    return float(potential.nfree * grad_max**2 / (2.0 * softest))


def _energy_unit(potential, p: CriticalPoint, q: CriticalPoint) -> float:
    """The scale of the terms that make up a computed energy (module docstring)."""
    if potential.kind == "soft_disks":
        return potential.n_particles * float(potential.epsilon)
    return max(abs(p.energy), abs(q.energy))


def energy_tolerance(potential, p: CriticalPoint, q: CriticalPoint) -> float:
    """Largest |E_p - E_q| two copies of one stationary point can show (the pair's accuracy must be known:
    :func:`pair_curvatures`)."""
    lam_p, lam_q = pair_curvatures(potential, p, q)
    rounding = ROUNDING_TERMS * UNIT_ROUNDOFF * _energy_unit(potential, p, q)
    return _energy_error(potential, p.grad_max, lam_p) + _energy_error(potential, q.grad_max, lam_q) + rounding


def contact_band(potential, p: CriticalPoint, q: CriticalPoint) -> float:
    """Half-width beta of the contact edge r = sigma inside which a pair decides nothing (module docstring;
    the pair's accuracy must be known)."""
    lam_p, lam_q = pair_curvatures(potential, p, q)
    box = getattr(potential, "box", None)
    length = float(np.max(box)) if box is not None else 0.0
    return (_offset(potential, p.grad_max, lam_p) + _offset(potential, q.grad_max, lam_q)
            + ROUNDING_TERMS * UNIT_ROUNDOFF * length)


def clear_contact_change(potential, a: np.ndarray, b: np.ndarray, band: float, exclude=None) -> tuple | None:
    """The first contact of soft disks that is clearly made in one configuration and clearly broken in the
    other: a pair ``(i, j)`` with r < sigma - band in one and r > sigma + band in the other, or a wall contact
    ``("wall", i, axis, side)`` with its distance D against R_i the same way; None when there is none.
    Particles in ``exclude`` (bool mask) are left out. Only pairs in contact (r < sigma) in at least one of the
    two can change, so only those are measured."""
    mask = _exclude_mask(potential, exclude)
    n, dim = potential.n_particles, potential.dim
    pa = np.asarray(a, dtype=np.float64).reshape(n, dim)
    pb = np.asarray(b, dtype=np.float64).reshape(n, dim)
    radii = np.asarray(potential.radii, dtype=np.float64)

    def clear(ra, rb, sigma):
        return ((ra < sigma - band) & (rb > sigma + band)) | ((rb < sigma - band) & (ra > sigma + band))

    pairs = np.concatenate([np.asarray(potential.contact_pairs(x), dtype=np.int64).reshape(-1, 2) for x in (a, b)])
    code = np.unique(pairs[:, 0] * n + pairs[:, 1])  # the union of both contact sets (1-D unique is fast)
    pairs = np.stack([code // n, code % n], axis=1)
    pairs = pairs[~(mask[pairs[:, 0]] | mask[pairs[:, 1]])]
    if pairs.size:
        i, j = pairs[:, 0], pairs[:, 1]
        ra = np.linalg.norm(potential.displacement(pa[i], pa[j]), axis=1)
        rb = np.linalg.norm(potential.displacement(pb[i], pb[j]), axis=1)
        hit = np.flatnonzero(clear(ra, rb, radii[i] + radii[j]))
        if hit.size:
            return int(i[hit[0]]), int(j[hit[0]])
    walls_fn = getattr(potential, "wall_contacts", None)
    if walls_fn is None or getattr(potential, "periodic", False):
        return None
    walls = np.concatenate([np.asarray(walls_fn(x), dtype=np.int64).reshape(-1, 3) for x in (a, b)])
    code = np.unique((walls[:, 0] * dim + walls[:, 1]) * 2 + walls[:, 2])
    walls = np.stack([code // (2 * dim), (code // 2) % dim, code % 2], axis=1)
    walls = walls[~mask[walls[:, 0]]]
    if walls.size:
        i, axis, side = walls[:, 0], walls[:, 1], walls[:, 2]
        box = np.asarray(potential.box, dtype=np.float64)[axis]
        da = np.where(side == 0, pa[i, axis], box - pa[i, axis])
        db = np.where(side == 0, pb[i, axis], box - pb[i, axis])
        hit = np.flatnonzero(clear(da, db, radii[i]))
        if hit.size:
            k = hit[0]
            return "wall", int(i[k]), int(axis[k]), int(side[k])
    return None


def identity_verdict(potential, p: CriticalPoint, q: CriticalPoint, tol: float, strict: bool,
                     distance: float | None = None) -> str:
    """:data:`SAME` when ``p`` and ``q`` are one state under the identity rule (module docstring), else why
    not: :data:`FAR`, :data:`ENERGY` or :data:`CONTACTS`. ``strict``: the ``fast`` rule (distance, energy,
    contacts); False is ``paper``'s (distance only). ``distance``: their state distance when the caller has it
    already (the store computes all candidates' at once)."""
    if distance is None:
        distance = identity_distance(potential, p.coords, q.coords, p.rattler_mask(potential), q.rattler_mask(potential))
    if not distance <= tol:
        return FAR
    if not strict:
        return SAME
    if pair_curvatures(potential, p, q) is None:
        return SAME  # no accuracy, no bound to test: distance only
    if abs(p.energy - q.energy) > energy_tolerance(potential, p, q):
        return ENERGY
    if potential.kind != "soft_disks" or p.hash(potential) == q.hash(potential):
        return SAME
    both = p.rattler_mask(potential) & q.rattler_mask(potential)
    if clear_contact_change(potential, p.coords, q.coords, contact_band(potential, p, q), exclude=both) is not None:
        return CONTACTS
    return SAME


def same_state(potential, p: CriticalPoint, q: CriticalPoint, tol: float, strict: bool,
               distance: float | None = None) -> bool:
    """True when :func:`identity_verdict` says :data:`SAME`."""
    return identity_verdict(potential, p, q, tol, strict, distance) == SAME


def first_same(potential, p: CriticalPoint, known: list[CriticalPoint], tol: float, strict: bool) -> int | None:
    """Index of the first of ``known`` that is the same state as ``p`` (:func:`same_state`), or None: the
    in-memory dedup of a list of states, first one wins (engine.hydra_step's saddles and minima)."""
    return next((j for j, other in enumerate(known) if same_state(potential, p, other, tol, strict)), None)


def strict_identity(method: str | None) -> bool:
    """The identity rule of a method: ``paper`` compares by distance only (module docstring); any other method,
    or an unknown one (None: a run row the caller did not write), gets the full rule."""
    return method != "paper"

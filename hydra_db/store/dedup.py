"""Uniqueness of minima and saddles: indexed energy-window candidates, then the identity rule.

Two states of one run and kind are duplicates when the identity rule says so (``identity.identity_verdict``,
the same rule the engine uses): their ``identity.state_distance`` (per-particle minimum image, rattlers
excluded) is at most ``tol_min`` (minima) or ``tol_sad`` (saddles) and, unless the run's method is
``paper``, their energies agree within the accuracy their stored ``grad_max`` and eigenvalues allow and
their contact networks (the stored ``contact_hash``, then the coordinates) do not clearly differ.

**Candidates** come from an indexed energy range ``|E - E_new| <= w`` on ``(run_id, energy, dedup_key)`` (on
SQLite a covering index that also holds the coordinates; both read through the raw DB-API cursor), narrowed by
the **key**: ``dedup_key`` is one coordinate (:func:`key_dof`, wrapped into the box) of one particle, NULL in a
state where that particle is a rattler. If it is a rattler in neither state, two states within ``tol`` have
keys within ``tol`` of each other (minimum image), since the distance bounds every non-rattler particle's
displacement; so the candidates are the window's states with a key in ``[key - tol, key + tol]`` (two ranges
where that wraps) plus those without a key, and all of them when the new state's own key particle is a
rattler. The index checks the key on its entries, so only those rows are read: at 10^5 paper24-like minima
about 30 of the window's 1400. Nothing scans a table. All the states a worker's batch stores are looked up
in one statement per kind (:func:`read_candidates`: the probes joined to the table, statements.py), not one
per state: on PostgreSQL that lookup rides the pipeline of the batch's fence and locks (results.py).
Both states compared are critical points (refined to ``|grad V| <= g``), and for two critical points
the energy difference is *third* order in their distance: writing ``E(b) - E(a)`` as the integral of
``grad V . d`` along ``d = b - a`` and applying the trapezoid rule (whose end values are ``<= g |d|``),

    |E(b) - E(a)| <= g |d| + M3 |d|^3 / 12,          M3 = max over unit u of |V'''[u, u, u]|,

which is far tighter than the ``g tol + 1/2 lambda_max tol^2`` bound for an arbitrary point within ``tol``
(that one is 0.013 on paper24, so every stored minimum would be a candidate). We take

    w = 2.3e-5 F * tol + 10 * M3 * tol^3 / 12 + 1e-9 * max(N epsilon, |E_0|)

with ``M3`` estimated at the run's first minimum as the largest spectral norm of the finite-difference
Hessian derivative ``(H(x + h u) - H(x - h u)) / 2h`` over 8 seeded random directions ``u`` (``h = tol/10``).
with F = energy_scale / length_scale the force unit (4.37 on paper24, so 2.3e-5 F = 1e-4 there): it bounds the
gradient of stored states (``fast`` refines to 1e-10 F; ``paper`` stops near
``tol_diff / (dt * paper_grad_scale) = 2e-5``), the factor 10 leaves room for states stiffer than the first
minimum, and the last term is float rounding. On paper24 this gives w = 3.8e-4 (M3 about 450); on paper2d
1.3e-5. Caveat: for harmonic contacts V''' is singular where a contact opens, so two *distinct* minima within
``tol`` that differ by a contact change could fall outside the window and both be kept; two copies of the
*same* critical point differ in energy by about ``g^2 / lambda_min`` and are always found.
The window is fixed per run (stored on ``runs``) because the PostgreSQL locks below depend on it.

**Identity of the candidates.** The candidates within ``tol`` (few: usually none or one) are then judged by
the identity rule, closest first, the first one it calls the same state wins. What the rule needs beyond
the distance (``grad_max``, ``eigenvalues``, ``n_zero``, ``contact_hash``) comes with the candidates on
PostgreSQL (whose heap row is read anyway) and is read for those within ``tol`` only, by id, in a second
query on SQLite (whose covering index does not hold it); the run's method (which rule) comes from the
caller (results.RunInfo) or is read once when a comparison needs it.
The contact hash does not pick candidates: it is constant on surfaces without contacts and flips when a
marginal contact breaks; within the rule, equal hashes skip the coordinate comparison of the networks.

**Race-freedom.** The check and the insert run in the caller's single write transaction. On SQLite that
transaction began with ``BEGIN IMMEDIATE`` (db.py), so writers are serialized. On PostgreSQL
:func:`lock_energy_bins` takes ``pg_advisory_xact_lock`` on bins ``floor(E/delta)`` and ``floor(E/delta)+1``
in ascending key order with ``delta = w``: two duplicates differ by at most ``w`` in energy, so their bins
are equal or adjacent and the two lock pairs always share one lock. A transaction that stores several states
(a worker's batch) takes all their bin locks first, in one ascending pass (:func:`lock_keys`).
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

import numpy as np
from sqlalchemy.orm import Session

from ..engine.linalg import free_hessian, spectral_radius
from ..engine.scales import force_scale
from ..identity import CriticalPoint, contact_hash, same_state, state_distances, strict_identity
from .arrays import from_bytes, to_bytes
from .models import Minimum, Saddle
from .statements import UNBOUNDED_KEY, Pending, probe_params, send, stmts, write_many

CONTENT_KEY_GRID = 1e-6  # coordinate rounding of the content key (far above refinement noise, far below tol)


@dataclass
class StateRecord:
    """A refined, verified critical point ready to be stored (coordinates already wrapped)."""

    coords: np.ndarray
    energy: float
    eigenvalues: np.ndarray | None = None
    n_negative: int | None = None
    n_zero: int | None = None
    grad_max: float | None = None
    unstable_mode: np.ndarray | None = None
    # harmonic data from the verification (models.Minimum/Saddle): None when not computed
    ln_prod_eig: float | None = None
    unstable_eig: float | None = None


def gershgorin_bound(hessian: np.ndarray) -> float:
    """Upper bound on the largest |eigenvalue|: the largest absolute row sum."""
    h = np.asarray(hessian, dtype=np.float64)
    return float(np.max(np.sum(np.abs(h), axis=1))) if h.size else 0.0


def third_derivative_bound(potential, x: np.ndarray, h: float, n_directions: int = 8, seed: int = 0) -> float:
    """Estimate of M3 = max |V'''[u, u, u]| over unit u: the largest spectral norm of the central difference
    (H(x + h u) - H(x - h u)) / 2h over ``n_directions`` seeded random free-DOF directions."""
    x = np.asarray(x, dtype=np.float64)
    rng = np.random.default_rng(seed)
    best = 0.0
    for _ in range(n_directions):
        u = np.zeros(potential.ndof)
        u[potential.free_index] = rng.normal(size=potential.nfree)
        u /= np.linalg.norm(u)
        # sparse above the crossover (a dense N = 4096 Hessian is 537 MB); power iteration on the difference
        dh = (free_hessian(potential, x + h * u) - free_hessian(potential, x - h * u)) / (2.0 * h)
        best = max(best, spectral_radius(dh))
    return best


# |grad V| of any stored state, in force units (energy_scale / length_scale; 1e-4 on paper24, module docstring)
GRADIENT_BOUND_REL = 2.3e-5
M3_SAFETY = 10.0


def energy_window(potential, x_ref: np.ndarray, energy_ref: float, tol: float) -> float:
    """Half-width of the dedup energy window for critical points within ``tol`` (module docstring)."""
    m3 = third_derivative_bound(potential, x_ref, tol / 10.0)
    rounding = 1e-9 * max(potential.n_particles * float(potential.energy_scale), abs(float(energy_ref)))
    return GRADIENT_BOUND_REL * force_scale(potential) * tol + M3_SAFETY * m3 * tol**3 / 12.0 + rounding


def content_key(coords: np.ndarray) -> int:
    """A 63-bit key of the coordinates rounded to ``CONTENT_KEY_GRID``; independent of insertion order.

    Two duplicates refined to |grad V| <= 1e-10 differ by far less than the grid, so they share the key
    unless a coordinate sits within that difference of a rounding boundary (probability ~ ndof * 1e-4 for
    unrefined states, far less for refined ones)."""
    q = np.round(np.asarray(coords, dtype=np.float64) / CONTENT_KEY_GRID).astype("<i8")
    return int.from_bytes(hashlib.blake2b(q.tobytes(), digest_size=8).digest(), "little") & ((1 << 63) - 1)


def _bin_lock_key(run_id: int, kind: str, bin_index: int) -> int:
    h = hashlib.blake2b(f"{run_id}:{kind}:{bin_index}".encode(), digest_size=8).digest()
    return int.from_bytes(h, "little", signed=True)


def energy_bin_keys(run_id: int, kind: str, energy: float, delta: float) -> list[int]:
    """The advisory-lock keys of bins floor(E/delta) and +1 for a state of ``kind`` at ``energy``."""
    b = math.floor(energy / delta)
    return [_bin_lock_key(run_id, kind, b), _bin_lock_key(run_id, kind, b + 1)]


def lock_keys(session: Session, keys) -> Pending:
    """PostgreSQL: take transaction advisory locks on ``keys`` in ascending order, in one statement (no-op on
    SQLite, whose BEGIN IMMEDIATE already serializes writers). Every transaction takes all the bin locks it
    needs at once, in the same global order, so two of them can never wait on each other in a cycle. Sent
    with statements.send: inside a pipeline the locks are held before the pipeline's later statements run."""
    if session.get_bind().dialect.name != "postgresql" or not keys:
        return Pending(rows=[])
    return send(session.connection(), "advisory_locks", {"keys": sorted(set(keys))})


def lock_energy_bins(session: Session, run_id: int, kind: str, energy: float, delta: float) -> None:
    """PostgreSQL: transaction-scoped advisory locks on bins floor(E/delta) and +1 (no-op on SQLite)."""
    lock_keys(session, energy_bin_keys(run_id, kind, energy, delta)).rows()


def key_dof(potential) -> int:
    """The coordinate behind ``dedup_key``: the first coordinate of the first particle with no pinned DOF."""
    free = np.asarray(potential.free_mask, dtype=bool).reshape(potential.n_particles, potential.dim).all(axis=1)
    return int(np.argmax(free)) * potential.dim


def dedup_key(potential, coords: np.ndarray, rattlers: np.ndarray) -> float | None:
    """The key column of a state: coordinate :func:`key_dof` (wrapped), None when its particle is a rattler."""
    k = key_dof(potential)
    if rattlers[k // potential.dim]:
        return None
    x = float(np.asarray(coords, dtype=np.float64)[k])
    period = potential.period(k)
    return x % period if period else x


def key_ranges(potential, coords: np.ndarray, rattlers: np.ndarray, tol: float):
    """The two key ranges that hold the key of every keyed state within ``tol`` of ``coords`` (the second one
    empty unless a periodic range wraps), or None when the key cannot narrow the search (the key particle is
    a rattler here, or the range covers the whole period)."""
    key = dedup_key(potential, coords, rattlers)
    if key is None:
        return None
    period = potential.period(key_dof(potential))
    lo, hi = key - tol, key + tol
    empty = (1.0, 0.0)
    if not period:
        return (lo, hi), empty
    if 2.0 * tol >= period:
        return None
    if lo < 0.0:
        return (0.0, hi), (lo + period, period)
    if hi >= period:
        return (lo, period), (0.0, hi - period)
    return (lo, hi), empty


def find_duplicate(session: Session, model, run_id: int, potential, coords: np.ndarray, energy: float,
                   window: float, tol: float, rattlers: np.ndarray | None = None,
                   point: CriticalPoint | None = None, strict: bool | None = None) -> int | None:
    """Id of the closest stored state of ``model`` that is the same state as ``coords`` under the identity rule
    (None if none); candidates from the indexed energy range only. The distance is identity.state_distance's
    (per-particle minimum image, rattlers of either state excluded), computed for all candidates at once.
    ``point`` carries the new state's accuracy (without it, it is compared by distance only); ``strict``:
    the rule of the method (None: the run's)."""
    mine = np.asarray(potential.rattler_mask(coords) if rattlers is None else rattlers, dtype=bool)
    coords = np.asarray(coords, dtype=np.float64)
    point = point if point is not None else CriticalPoint(coords, float(energy), rattlers=mine)
    near, = _stored_within(session, model, potential, [(coords, float(energy), mine)], tol,
                           read_candidates(session, model, run_id, potential, [(coords, float(energy), mine)],
                                           window, tol))
    if not near:
        return None
    strict = run_is_strict(session, run_id) if strict is None else strict
    best = _first_same(potential, point, near, tol, strict)
    return None if best is None else best[0]


def read_candidates(session: Session, model, run_id: int, potential, states: list[tuple], window: float,
                    tol: float) -> Pending:
    """Send the one query for the stored candidates of all ``states`` (``(coords, energy, rattlers)`` each):
    per state its energy window ``|E - E_j| <= window`` narrowed by its key ranges (:func:`key_ranges`; both
    unbounded when the key cannot narrow). Rows ``(state index, id, coords, rattlers, energy[, identity
    columns])``; read them with :func:`_stored_within` (on PostgreSQL after the pipeline it was sent in)."""
    if not states:
        return Pending(rows=[])
    probes = []
    for i, (coords, energy, rattlers) in enumerate(states):
        ranges = key_ranges(potential, coords, rattlers, tol) or ((-UNBOUNDED_KEY, UNBOUNDED_KEY), (1.0, 0.0))
        (k1lo, k1hi), (k2lo, k2hi) = ranges
        probes.append((i, energy - window, energy + window, k1lo, k1hi, k2lo, k2hi))
    conn = session.connection()
    return send(conn, f"candidates_{model.__tablename__}", probe_params(conn.dialect.name, run_id, probes))


def candidates_of(candidates: Pending, keep: list[int]) -> Pending:
    """The rows of a :func:`read_candidates` answer that belong to the states at positions ``keep``,
    renumbered as if only those states had been sent (a batch whose fence dropped some tasks)."""
    position = {k: j for j, k in enumerate(keep)}
    return Pending(rows=[(position[r[0]], *r[1:]) for r in candidates.rows() if r[0] in position])


def _stored_within(session: Session, model, potential, states: list[tuple], tol: float,
                   candidates: Pending) -> list[list[tuple[int, float, float, CriticalPoint]]]:
    """For each of ``states`` (as given to :func:`read_candidates`, whose answer ``candidates`` is), the stored
    candidates within ``tol``, closest first, as ``(id, energy, distance, identity-rule view)``. What the
    identity rule needs of them comes with the candidates (PostgreSQL) or is read for those within ``tol``
    only, all states' at once (SQLite: one more query, only when one is that close)."""
    rows = candidates.rows()
    by_state: list[list] = [[] for _ in states]
    for r in rows:
        by_state[int(r[0])].append(r)
    n = potential.n_particles
    none = bytes(n)
    near_rows = []  # per state: (row, coords, rattlers, distance) within tol, closest first
    for (coords, _, mine), mine_rows in zip(states, by_state):
        if not mine_rows:
            near_rows.append([])
            continue
        stored = np.frombuffer(b"".join([r[2] for r in mine_rows]), dtype="<f8").reshape(len(mine_rows), potential.ndof)
        theirs = np.frombuffer(b"".join([r[3] or none for r in mine_rows]), dtype=np.uint8).reshape(len(mine_rows), n)
        dist = state_distances(potential, coords, stored, mine, theirs.astype(bool))
        near = np.flatnonzero(dist <= tol)
        near = near[np.argsort(dist[near], kind="stable")]
        near_rows.append([(mine_rows[k], stored[k], theirs[k].astype(bool), float(dist[k])) for k in near])
    ids = sorted({int(r[1]) for near in near_rows for r, *_ in near})
    if not ids:
        return [[] for _ in states]
    if len(rows[0]) > 5:  # the identity columns came with the candidates
        cols = {int(r[1]): r[5:] for near in near_rows for r, *_ in near}
    else:
        cols = {int(r[0]): r[1:] for r in session.connection().execute(
            stmts(session).identity_columns[model.__tablename__], {"ids": ids}).all()}
    out = []
    for near in near_rows:
        views = []
        for r, coords, rattlers, dist in near:
            grad_max, eigenvalues, n_zero, chash = cols[int(r[1])]
            views.append((int(r[1]), float(r[4]), dist, CriticalPoint.of(
                coords, float(r[4]), grad_max, from_bytes(eigenvalues), n_zero, rattlers=rattlers, contact_hash=chash)))
        out.append(views)
    return out


def _first_same(potential, point: CriticalPoint, near: list, tol: float,
                strict: bool) -> tuple[int, float, float] | None:
    """``(id, energy, distance)`` of the first of ``near`` (closest first, from :func:`_stored_within`) that
    the identity rule calls the same state as ``point``, or None."""
    for sid, energy, dist, other in near:
        if same_state(potential, point, other, tol, strict, distance=dist):
            return sid, energy, dist
    return None


def run_is_strict(session: Session, run_id: int) -> bool:
    """The identity rule of the run's method (identity.strict_identity)."""
    return strict_identity(session.connection().execute(stmts(session).run_method, {"run_id": run_id}).scalar())


def store_unique(session: Session, model, run_id: int, potential, states: list["PreparedState"], *, tol: float,
                 window: float, values: list[dict], strict: bool | None = None,
                 candidates: Pending | None = None, ids: list[int] | None = None) -> list[tuple[int, bool, float]]:
    """Dedup-insert several states of one kind in the caller's write transaction, which holds their bin locks
    (PostgreSQL): for each, ``(id, is_new, stored energy)``.

    The stored candidates of all of them are read in one statement (:func:`read_candidates`; ``candidates``
    when the caller sent it already). Each state is compared with its candidates and with the new states of
    this call before it, and is a duplicate of the closest one within ``tol`` that the identity rule calls
    the same state (``strict``: the rule of the method; None reads the run's when a comparison needs it); the
    new ones are inserted together, in one multi-row statement, with ``values[j]`` (run-specific columns)
    added to their columns. ``ids``: ids taken for them already (at least one per new state, used in order;
    PostgreSQL's ``allocate_<table>``), so the insert reads nothing back and may ride the caller's pipeline
    (statements.one_round_trip) -- which then must not need a read here: pass ``strict`` and ``candidates``."""
    if not states:
        return []
    table = model.__table__
    lookups = [(st.coords, st.energy, st.rattlers) for st in states]
    if candidates is None:
        candidates = read_candidates(session, model, run_id, potential, lookups, window, tol)
    near_all = _stored_within(session, model, potential, lookups, tol, candidates)
    new: list[int] = []  # indices of the states to insert
    found: list[tuple] = []  # per state: ("stored", id, energy) or ("new", index into states)
    for j, (st, near) in enumerate(zip(states, near_all)):
        batch = [i for i in new if abs(states[i].energy - st.energy) <= window]
        if batch:
            dist = state_distances(potential, st.coords, np.array([states[i].coords for i in batch]), st.rattlers,
                                   np.array([states[i].rattlers for i in batch]))
            batch = [(float(d), i) for d, i in sorted(zip(dist, batch)) if d <= tol]
        if (near or batch) and strict is None:
            strict = run_is_strict(session, run_id)
        best = _first_same(potential, st.point, near, tol, strict) if near else None
        twin = next((i for d, i in batch if (best is None or d < best[2])
                     and same_state(potential, st.point, states[i].point, tol, strict, distance=d)), None)
        if twin is not None:
            found.append(("new", twin))
        elif best is not None:
            found.append(("stored", best[0], best[1]))
        else:
            found.append(("new", j))
            new.append(j)
    new_ids = {}
    if new:
        columns = set(table.c.keys())  # (content_key is a minimum's column, unstable_mode/unstable_eig a saddle's)
        rows = [{**{k: v for k, v in states[j].columns.items() if k in columns}, **values[j]} for j in new]
        if ids is None:
            inserted = session.connection().execute(stmts(session).insert_states[table.name], rows).scalars().all()
        else:
            inserted = [int(k) for k in ids[:len(new)]]
            write_many(session.connection(), f"insert_{table.name}_with_ids",
                       [{**row, "id": k} for row, k in zip(rows, inserted)])
        new_ids = dict(zip(new, inserted))
    return [(f[1], False, f[2]) if f[0] == "stored" else (new_ids[f[1]], f[1] == j, states[f[1]].energy)
            for j, f in enumerate(found)]


def pack_mask(mask: np.ndarray) -> bytes:
    return np.asarray(mask, dtype=bool).astype(np.uint8).tobytes()


def unpack_mask(blob: bytes | None, n: int) -> np.ndarray:
    if blob is None:
        return np.zeros(n, dtype=bool)
    return np.frombuffer(blob, dtype=np.uint8).astype(bool)


@dataclass
class PreparedState:
    """A StateRecord with everything the database needs computed up front (wrapped coordinates, rattler
    mask, contact hash, content key, byte columns), so the write transaction holds its lock only for SQL."""

    coords: np.ndarray
    energy: float
    rattlers: np.ndarray
    columns: dict
    point: CriticalPoint | None = None  # what the identity rule compares (coordinates, energy, accuracy, contacts)

    def __post_init__(self) -> None:
        if self.point is None:
            c = self.columns
            self.point = CriticalPoint.of(self.coords, self.energy, c.get("grad_max"), from_bytes(c.get("eigenvalues")),
                                          c.get("n_zero"), rattlers=self.rattlers, contact_hash=c.get("contact_hash"))


def prepare_state(potential, rec: StateRecord | PreparedState) -> PreparedState:
    if isinstance(rec, PreparedState):
        return rec
    coords = potential.wrap(np.asarray(rec.coords, dtype=np.float64))
    mask = np.asarray(potential.rattler_mask(coords), dtype=bool)
    columns = {
        "energy": float(rec.energy),
        "coords": to_bytes(coords),
        "n_particles": potential.n_particles,
        "dim": potential.dim,
        "eigenvalues": None if rec.eigenvalues is None else to_bytes(rec.eigenvalues),
        "n_negative": None if rec.n_negative is None else int(rec.n_negative),
        "n_zero": None if rec.n_zero is None else int(rec.n_zero),
        "grad_max": None if rec.grad_max is None else float(rec.grad_max),
        "contact_hash": contact_hash(potential, coords),
        "n_rattlers": int(np.count_nonzero(mask)),
        "rattlers": pack_mask(mask),
        "dedup_key": dedup_key(potential, coords, mask),
        "content_key": content_key(coords),
        "unstable_mode": None if rec.unstable_mode is None else to_bytes(rec.unstable_mode),
        "ln_prod_eig": None if rec.ln_prod_eig is None else float(rec.ln_prod_eig),
        "unstable_eig": None if rec.unstable_eig is None else float(rec.unstable_eig),
    }
    return PreparedState(coords=coords, energy=float(rec.energy), rattlers=mask, columns=columns)


def insert_unique_minimum(session: Session, run, potential, rec: StateRecord | PreparedState, *, depth: int,
                          found_by_saddle_id: int | None = None, tol: float, locked: bool = False) -> tuple[int, bool]:
    """Dedup-insert a minimum inside the caller's write transaction: ``(id, is_new)``. A duplicate reached
    along a shorter path gets its depth lowered. ``run`` needs ``id`` and ``energy_window_min``; ``locked``:
    the caller already holds the energy-bin locks (``lock_keys`` of ``energy_bin_keys``)."""
    st = prepare_state(potential, rec)
    if not locked:
        lock_energy_bins(session, run.id, "minimum", st.energy, run.energy_window_min)
    (mid, is_new, _), = store_unique(session, Minimum, run.id, potential, [st], tol=tol, window=run.energy_window_min,
                                     strict=_run_strict(run),
                                     values=[minimum_values(run.id, depth, found_by_saddle_id)])
    if not is_new:
        session.connection().execute(stmts(session).lower_depth, [{"b_id": mid, "b_depth": depth}])
    return mid, is_new


def _run_strict(run) -> bool | None:
    """The identity rule of ``run`` when it carries its method (a Run row), else None (read from ``runs``)."""
    method = getattr(run, "method", None)
    return None if method is None else strict_identity(method)


def minimum_values(run_id: int, depth: int, found_by_saddle_id: int | None) -> dict:
    """The run-specific columns of a new minimum (store_unique's ``values``)."""
    return dict(run_id=run_id, depth=depth, explore_state="new", climbs_left=0, opened_seq=None,
                found_by_saddle_id=found_by_saddle_id)


def saddle_values(run_id: int, found_from_minimum_id: int | None) -> dict:
    """The run-specific columns of a new saddle (store_unique's ``values``)."""
    return dict(run_id=run_id, found_from_minimum_id=found_from_minimum_id, descent_state="pending",
                descent_minimum_id=None)


def insert_unique_saddle(session: Session, run, potential, rec: StateRecord | PreparedState, *,
                         found_from_minimum_id: int | None, tol: float, locked: bool = False) -> tuple[int, bool]:
    """Dedup-insert a saddle inside the caller's write transaction: ``(id, is_new)``. ``run`` needs ``id``
    and ``energy_window_sad``."""
    st = prepare_state(potential, rec)
    if not locked:
        lock_energy_bins(session, run.id, "saddle", st.energy, run.energy_window_sad)
    (sid, is_new, _), = store_unique(session, Saddle, run.id, potential, [st], tol=tol, window=run.energy_window_sad,
                                     strict=_run_strict(run),
                                     values=[saddle_values(run.id, found_from_minimum_id)])
    return sid, is_new

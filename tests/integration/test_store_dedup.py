"""Uniqueness of stored states and the query plans of every hot-path statement."""

from __future__ import annotations

import re
from types import SimpleNamespace

import numpy as np
import pytest
from sqlalchemy import event, select

from hydra_db.store import open_db
from hydra_db.store.dedup import (
    StateRecord,
    content_key,
    energy_window,
    gershgorin_bound,
    insert_unique_minimum,
    insert_unique_saddle,
    GRADIENT_BOUND_REL,
    third_derivative_bound,
)
from hydra_db.store.models import Minimum
from hydra_db.store.queue import claim_task, heartbeat, reap_expired, run_finished, task_counts
from hydra_db.store.read import iter_graph, page_edges, page_minima
from hydra_db.store.status import run_status
from hydra_db.store.results import ClimbRecord, DescentRecord, complete_climb, complete_descend
from hydra_db.systems import get_system

from test_queue import make_run

TOL = 1e-2


def _run(run_id, window=1e-3):
    return SimpleNamespace(id=run_id, energy_window_min=window, energy_window_sad=window)


def test_energy_window_formula_and_cubic_bound():
    """w = 2.3e-5 F tol + 10 M3 tol^3 / 12 + 1e-9 max(N epsilon, |E0|) (F the force unit, 1 on paper2d); on
    paper2d the trapezoid remainder
    |E(x) - E(a) - 1/2 grad E(x).(x - a)| for x within tol of the minimum a stays below the cubic term."""
    system = get_system("paper2d")
    pot, a = system.potential, system.start
    e0 = pot.energy(a)
    w = energy_window(pot, a, e0, TOL)
    m3 = third_derivative_bound(pot, a, TOL / 10)
    # paper2d: the third derivative is diagonal, entries -pi^3 cos(pi x) and pi^3 sin(pi y): M3 <= pi^3
    assert 0.2 * np.pi**3 < m3 <= np.pi**3 + 1e-6
    assert w == pytest.approx(GRADIENT_BOUND_REL * TOL + 10 * m3 * TOL**3 / 12 + 1e-9 * max(1.0, abs(e0)))
    rng = np.random.default_rng(0)
    cubic = 10 * m3 * TOL**3 / 12
    for _ in range(500):
        u = rng.normal(size=2)
        d = TOL * rng.uniform() * u / np.linalg.norm(u)
        remainder = pot.energy(a + d) - e0 - 0.5 * pot.gradient(a + d) @ d
        assert abs(remainder) <= cubic
    assert gershgorin_bound(pot.hessian(a)) >= np.max(np.abs(np.linalg.eigvalsh(pot.hessian(a)))) - 1e-12


def test_copies_of_one_minimum_fall_inside_the_window():
    """Descents from 12 perturbed starts reach the same minimum: within tol and within the window."""
    from hydra_db.engine import descend
    from hydra_db.params import HSMParams

    system = get_system("paper24")
    pot, params = system.potential, HSMParams()
    ref = descend(pot, system.start, params)
    w = energy_window(pot, ref.x, ref.energy, params.tol_min)
    assert w < 1e-3  # tight enough that lookups touch few rows (the 1/2 lambda_max tol^2 bound is 0.013)
    rng = np.random.default_rng(3)
    same = 0
    for _ in range(12):
        r = descend(pot, ref.x + 1e-3 * rng.normal(size=pot.ndof) * pot.free_mask, params)
        if np.linalg.norm(pot.displacement(r.x, ref.x)) <= params.tol_min:
            same += 1
            assert abs(r.energy - ref.energy) <= w
    assert same >= 6


def test_batched_distance_equals_identity_state_distance(sqlite_url):
    """find_duplicate's vectorized distance is identity.state_distance (minimum image, rattlers excluded), and
    the key that narrows the candidates (stored as prepare_state stores it) never hides a duplicate."""
    from hydra_db.identity import state_distance
    from hydra_db.store.dedup import dedup_key, find_duplicate, pack_mask

    system = get_system("disks", n=16, phi=0.9, seed=1)  # a random packing: half its disks are rattlers
    pot = system.potential
    db = open_db(sqlite_url, create=True)
    run_id = make_run(db, n_minima=0)
    rng = np.random.default_rng(5)
    x = np.array(system.start, dtype=float)
    assert 0 < np.count_nonzero(pot.rattler_mask(x)) < pot.n_particles
    for trial in range(30):
        y = x + rng.normal(scale=0.004, size=x.size) + rng.integers(-1, 2, size=x.size)  # periodic images
        mask = rng.uniform(size=pot.n_particles) < 0.2
        expected = state_distance(pot, x, y, exclude=mask | np.asarray(pot.rattler_mask(x), dtype=bool))
        assert 1e-3 < expected < 0.1

        def store(s):
            s.query(Minimum).delete()
            s.add(Minimum(run_id=run_id, energy=0.0, coords=np.asarray(y).tobytes(), n_particles=pot.n_particles,
                          dim=pot.dim, content_key=0, contact_hash="", rattlers=pack_mask(mask), depth=0,
                          dedup_key=dedup_key(pot, pot.wrap(y), mask)))

        db.write(store)
        for tol in (expected * 0.999, expected * 1.001):
            hit = db.read(find_duplicate, Minimum, run_id, pot, x, 0.0, 1e-3, tol)
            assert (hit is not None) == (tol >= expected)
    db.dispose()


def test_duplicates_within_tol_and_energy_window(db_url):
    db = open_db(db_url, create=True)
    pot = get_system("paper2d").potential
    run_id = make_run(db, n_minima=0)
    run = _run(run_id, window=1e-3)
    x = np.array([0.3, -0.2])
    a, new_a = db.write(insert_unique_minimum, run, pot, StateRecord(coords=x, energy=1.0), depth=0, tol=TOL)
    # within tol and energy window: the same minimum
    b, new_b = db.write(insert_unique_minimum, run, pot, StateRecord(coords=x + [0.006, 0.006], energy=1.0009),
                        depth=0, tol=TOL)
    # same energy, 2 tol away: a new minimum
    c, new_c = db.write(insert_unique_minimum, run, pot, StateRecord(coords=x + [0.02, 0.0], energy=1.0), depth=0, tol=TOL)
    assert (new_a, new_b, new_c) == (True, False, True) and b == a and c != a
    # saddles are deduplicated separately from minima
    s, new_s = db.write(insert_unique_saddle, run, pot, StateRecord(coords=x, energy=1.0), found_from_minimum_id=a, tol=TOL)
    assert new_s
    assert db.read(lambda q: q.execute(select(Minimum.id)).scalars().all()) == sorted([a, c])
    db.dispose()


def test_duplicate_lowers_depth(sqlite_url):
    db = open_db(sqlite_url, create=True)
    pot = get_system("paper2d").potential
    run = _run(make_run(db, n_minima=0))
    x = np.array([0.5, 0.5])
    a, _ = db.write(insert_unique_minimum, run, pot, StateRecord(coords=x, energy=0.0), depth=4, tol=TOL)
    db.write(insert_unique_minimum, run, pot, StateRecord(coords=x, energy=0.0), depth=2, tol=TOL)
    db.write(insert_unique_minimum, run, pot, StateRecord(coords=x, energy=0.0), depth=3, tol=TOL)
    assert db.read(lambda s: s.get(Minimum, a).depth) == 2
    db.dispose()


def test_periodic_images_are_duplicates(sqlite_url):
    system = get_system("paper24")  # periodic unit box; its start has no rattlers
    pot = system.potential
    db = open_db(sqlite_url, create=True)
    run = _run(make_run(db, n_minima=0))
    x = np.array(system.start, dtype=float)
    assert not pot.rattler_mask(x).any()
    y = x.copy()
    y[2] += 1.0  # particle 1 one box length away (unit box): the same configuration
    y[7] -= 1.0
    z = x.copy()
    z[2] += 0.05  # particle 1 moved by 5 tol: another state
    a, _ = db.write(insert_unique_minimum, run, pot, StateRecord(coords=x, energy=0.5), depth=0, tol=TOL)
    b, new = db.write(insert_unique_minimum, run, pot, StateRecord(coords=y, energy=0.5), depth=0, tol=TOL)
    assert b == a and not new
    c, new_c = db.write(insert_unique_minimum, run, pot, StateRecord(coords=z, energy=0.5), depth=0, tol=TOL)
    assert new_c and c != a
    stored = db.read(lambda s: np.frombuffer(s.get(Minimum, a).coords))
    np.testing.assert_allclose(stored, pot.wrap(x))
    assert content_key(pot.wrap(x)) == content_key(pot.wrap(y))
    db.dispose()


# -- query plans ---------------------------------------------------------------------------------
def _capture(engine):
    statements = []

    @event.listens_for(engine, "before_cursor_execute")
    def grab(conn, cursor, statement, parameters, context, executemany):
        statements.append((statement, parameters))

    return statements


def _workflow(db, run_id, pot):
    """One climb with a new saddle, one duplicate, a descent, heartbeat, reap, status, paging."""
    rec_saddle = StateRecord(coords=np.array([0.4, 0.0]), energy=0.7, eigenvalues=np.array([-1.0, 2.0]),
                             n_negative=1, n_zero=0, grad_max=1e-12, unstable_mode=np.array([1.0, 0.0]))
    path = np.array([[0.0, 0.0], [0.2, 0.0], [0.4, 0.0]])
    t = db.write(claim_task, run_id, "w", 30.0)
    db.write(heartbeat, t, 30.0)
    db.write(complete_climb, pot, t, ClimbRecord(outcome="not_converged", saddle=rec_saddle, path_images=path,
                                                   path_energies=np.array([0.0, 0.3, 0.7])), worker_id="w", tol_sad=TOL)
    t = db.write(claim_task, run_id, "w", 30.0)  # the descend task comes first
    assert t.kind == "descend"
    db.write(complete_descend, pot, t, DescentRecord(minimum=StateRecord(coords=np.array([0.9, 0.0]), energy=0.1),
                                                       path_images=np.array([[0.4, 0.0], [0.65, 0.0], [0.9, 0.0]]), path_energies=np.array([0.7, 0.3, 0.1])),
             tol_min=TOL)
    t = db.write(claim_task, run_id, "w", 30.0)
    db.write(complete_climb, pot, t, ClimbRecord(outcome="not_converged", saddle=rec_saddle, path_images=path,
                                                   path_energies=np.array([0.0, 0.3, 0.7])), worker_id="w", tol_sad=TOL)
    db.write(reap_expired, run_id)
    db.read(run_finished, run_id)
    db.read(task_counts, run_id)
    page_minima(db, run_id, 0, 10, with_coords=True)
    page_edges(db, run_id, 0, 10, with_paths=True)
    list(iter_graph(db, run_id, page=2))


def test_no_hot_path_statement_scans_a_table(sqlite_url):
    db = open_db(sqlite_url, create=True)
    pot = get_system("paper2d").potential
    run_id = make_run(db, n_minima=1, n_strings=3)
    w_statements = _capture(db.writer)
    r_statements = _capture(db.reader)
    _workflow(db, run_id, pot)
    seen, scans = 0, []
    with db.reader.connect() as conn:
        for statement, params in w_statements + r_statements:
            if not re.match(r"\s*(SELECT|UPDATE|DELETE|INSERT)", statement, re.I) or "sqlite_master" in statement:
                continue
            seen += 1
            plan = conn.exec_driver_sql("EXPLAIN QUERY PLAN " + statement, params).all()
            for row in plan:
                detail = row[-1]
                # any SCAN (even "USING INDEX": a walk over the whole index) reads a whole table; only
                # SEARCH (an index range/equality lookup) is allowed, and constant rows
                if detail.startswith("SCAN") and "CONSTANT ROW" not in detail:
                    scans.append((statement.split()[0:6], detail))
    assert seen > 20
    assert scans == [], scans
    db.dispose()


def test_status_and_pages_after_workflow(db_url):
    db = open_db(db_url, create=True)
    pot = get_system("paper2d").potential
    run_id = make_run(db, n_minima=1, n_strings=3)
    _workflow(db, run_id, pot)
    st = run_status(db, run_id)
    assert st.minima.total == 2 and st.saddles == 1 and st.edges == 2
    assert st.strings.outcomes == {"new_saddle": 1, "duplicate": 1} and st.strings.total == 2
    assert st.lowest_energy == min(m["energy"] for m in page_minima(db, run_id, 0, 10))
    edges = page_edges(db, run_id, 0, 10, with_paths=True)
    assert len(edges) == 2
    for e in edges:
        # every path runs from the minimum to the saddle
        mins = {m["id"]: m for m in page_minima(db, run_id, 0, 10, with_coords=True)}
        np.testing.assert_allclose(e["path"][0], np.ravel(mins[e["minimum_id"]]["coords"]))
        np.testing.assert_allclose(e["path"][-1], [0.4, 0.0])
        assert e["path_energies"][-1] == pytest.approx(0.7)
        assert e["barrier"] == pytest.approx(0.7 - mins[e["minimum_id"]]["energy"])
    db.dispose()


def test_key_ranges_wrap_at_the_box_edge_and_step_aside_for_rattlers():
    """The key of a state within tol lies in key_ranges (periodic: the ranges wrap); a rattling key particle
    or a tolerance as wide as the box turns the key off."""
    from hydra_db.store.dedup import dedup_key, key_dof, key_ranges

    pot = get_system("paper24").potential  # particle 0 is pinned: the key is particle 1's x
    k = key_dof(pot)
    assert k == pot.dim and pot.period(k) == 1.0
    none = np.zeros(pot.n_particles, dtype=bool)
    x = np.array(get_system("paper24").start, dtype=float)
    for xk, expected in ((0.5, ((0.49, 0.51), (1.0, 0.0))), (0.004, ((0.0, 0.014), (0.994, 1.0))),
                         (0.995, ((0.985, 1.0), (0.0, 0.005)))):
        x[k] = xk
        got = key_ranges(pot, x, none, 0.01)
        assert np.allclose(np.ravel(got), np.ravel(expected)), (xk, got)
    x[k] = 1.003  # unwrapped input: the key is wrapped
    assert dedup_key(pot, x, none) == pytest.approx(0.003)
    rattling = none.copy()
    rattling[k // pot.dim] = True
    assert dedup_key(pot, x, rattling) is None and key_ranges(pot, x, rattling, 0.01) is None
    assert key_ranges(pot, x, none, 0.6) is None
    pot2 = get_system("paper2d").potential  # not periodic: one plain range
    assert key_ranges(pot2, np.array([-2.5, 0.3]), np.zeros(1, dtype=bool), 0.1) == ((-2.6, -2.4), (1.0, 0.0))


def test_duplicate_across_the_box_edge_is_found_through_the_key(db_url):
    """The issue's example: the key particle at x = 0.999 in the stored state and 0.001 in the new one (same
    state otherwise) is a duplicate. (Stored states whose key particle rattles, with no key, are in
    test_batched_distance_equals_identity_state_distance.)"""
    from hydra_db.store.dedup import StateRecord, insert_unique_minimum

    db = open_db(db_url, create=True)
    pot = get_system("paper24").potential
    run_id = make_run(db, n_minima=0)
    run = _run(run_id, window=1e-3)
    x = np.array(get_system("paper24").start, dtype=float)
    x[2] = 0.999
    a, new_a = db.write(insert_unique_minimum, run, pot, StateRecord(coords=x, energy=0.25), depth=0, tol=TOL)
    y = x.copy()
    y[2] = 0.001
    b, new_b = db.write(insert_unique_minimum, run, pot, StateRecord(coords=y, energy=0.25), depth=0, tol=TOL)
    assert new_a and not new_b and b == a
    z = x.copy()
    z[2] = 0.5  # far: a new state
    c, new_c = db.write(insert_unique_minimum, run, pot, StateRecord(coords=z, energy=0.25), depth=0, tol=TOL)
    assert new_c
    db.dispose()


# -- the identity rule in the store ---------------------------------------------------------------
def _saddle_record(pot, point, coords=None):
    """A StateRecord as the worker builds it from a climb: coordinates, energy, gradient, lowest eigenvalues."""
    from hydra_db.engine.verification import free_grad_max, verify

    x = point.coords if coords is None else coords
    ver = verify(pot, x, 1)
    energy, g = pot.energy_gradient(x)
    return StateRecord(coords=x, energy=energy, eigenvalues=ver.eigenvalues[:6].copy(), n_negative=ver.n_negative,
                       n_zero=ver.n_zero, grad_max=free_grad_max(pot, g))


def test_nearby_distinct_saddles_are_two_rows_and_a_copy_within_accuracy_is_one(db_url, twin_saddles):
    """The issue's measured case in the store: the two saddles of disks N = 64, phi = 0.9 (0.008 apart, inside
    tol_sad and inside the run's energy window) are two rows under the fast rule, the run's method read from
    ``runs``; a copy perturbed within its accuracy is a duplicate, found through the same rule."""
    from hydra_db.store.models import Saddle

    pot, x_min, (a, b) = twin_saddles
    db = open_db(db_url, create=True)
    run_id = make_run(db, n_minima=0)  # method fast
    window = energy_window(pot, x_min, pot.energy(x_min), TOL)
    assert abs(a.energy - b.energy) < window  # the window alone does not tell them apart
    run = _run(run_id, window=window)  # no method: store_unique reads it from runs
    rng = np.random.default_rng(2)
    u = rng.normal(size=pot.ndof) * pot.free_mask
    copy = a.coords + 1e-7 * u / np.linalg.norm(u)
    rec_a, rec_b, rec_copy = (_saddle_record(pot, a), _saddle_record(pot, b), _saddle_record(pot, a, copy))
    assert rec_copy.grad_max > 1e3 * rec_a.grad_max  # the copy is much less accurate than a
    ia, new_a = db.write(insert_unique_saddle, run, pot, rec_a, found_from_minimum_id=None, tol=TOL)
    ib, new_b = db.write(insert_unique_saddle, run, pot, rec_b, found_from_minimum_id=None, tol=TOL)
    ic, new_c = db.write(insert_unique_saddle, run, pot, rec_copy, found_from_minimum_id=None, tol=TOL)
    assert (new_a, new_b, new_c) == (True, True, False) and ic == ia and ib != ia
    assert db.read(lambda s: s.query(Saddle).filter_by(run_id=run_id).count()) == 2
    db.dispose()


def test_paper_runs_merge_within_tol(db_url, twin_saddles):
    from sqlalchemy import update

    from hydra_db.store.models import Run, Saddle

    pot, x_min, (a, b) = twin_saddles
    db = open_db(db_url, create=True)
    run_id = make_run(db, n_minima=0)
    db.write(lambda s: s.execute(update(Run).where(Run.id == run_id).values(method="paper")))
    run = _run(run_id, window=energy_window(pot, x_min, pot.energy(x_min), TOL))
    ia, _ = db.write(insert_unique_saddle, run, pot, _saddle_record(pot, a), found_from_minimum_id=None, tol=TOL)
    ib, new_b = db.write(insert_unique_saddle, run, pot, _saddle_record(pot, b), found_from_minimum_id=None, tol=TOL)
    assert ib == ia and not new_b  # the paper's tolerance: distance only
    assert db.read(lambda s: s.query(Saddle).filter_by(run_id=run_id).count()) == 1
    db.dispose()


def test_one_batch_with_both_saddles_and_a_copy(sqlite_url, twin_saddles):
    """store_unique within one batch (a worker's completion): the batch's earlier new states are judged by the
    same rule as the stored ones."""
    from hydra_db.store.dedup import prepare_state, saddle_values, store_unique
    from hydra_db.store.models import Saddle

    pot, x_min, (a, b) = twin_saddles
    db = open_db(sqlite_url, create=True)
    run_id = make_run(db, n_minima=0)
    window = energy_window(pot, x_min, pot.energy(x_min), TOL)
    rng = np.random.default_rng(4)
    u = rng.normal(size=pot.ndof) * pot.free_mask
    states = [prepare_state(pot, r) for r in (_saddle_record(pot, a), _saddle_record(pot, b),
                                              _saddle_record(pot, b, b.coords + 1e-8 * u / np.linalg.norm(u)))]
    out = db.write(lambda s: store_unique(s, Saddle, run_id, pot, states, tol=TOL, window=window,
                                          values=[saddle_values(run_id, None)] * 3))
    assert [is_new for _, is_new, _ in out] == [True, True, False]
    assert out[2][0] == out[1][0] != out[0][0]
    db.dispose()

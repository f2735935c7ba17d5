"""The dedup race through the workers' own path: 8 processes released together by a barrier commit batches of
climbs (``results.complete_tasks``: fence, ``lock_keys``, ``store_unique``) whose saddles are near-duplicates
of the other processes' and whose energies straddle a lock-bin edge; exactly one saddle per contested state
must be stored, and every process must agree which (SQLite and PostgreSQL).

Each round every process commits one batch holding one state of each of ``GROUPS`` contested groups, in its
own random order (so the bin locks are requested in different orders and the batch's candidate lookups run
against different partial states). docs/queue.md: random chaos never hits this race; only a targeted
barrier test does. The last tests disable the locks and show that the same test then sees duplicates:
PostgreSQL without its advisory bin locks; SQLite, whose lock is the write transaction itself (BEGIN
IMMEDIATE, and the fence's UPDATE comes first anyway), with the candidate lookups read from a snapshot taken
before the lock (docs/queue.md: "check in one read, insert later").
"""

from __future__ import annotations

import multiprocessing as mp
import os

import numpy as np
import pytest
from sqlalchemy import select, text
from sqlalchemy.orm import Session

from hydra_db.store import open_db
from hydra_db.store.dedup import StateRecord
from hydra_db.store.models import Run, Saddle, StringAttempt
from hydra_db.store.queue import claim_tasks
from hydra_db.store.results import ClimbRecord, Finished, RunInfo, complete_tasks
from hydra_db.systems import get_system

from test_queue import make_run

N_PROCS = 8
GROUPS = 3  # contested states per batch
WINDOW = 1e-3  # the run's energy window = bin width delta (make_run)
TOL = 1e-2
ROUNDS = int(os.environ.get("HYDRA_RACE_ROUNDS", "60"))
CTX = mp.get_context("spawn")


def _state(r: int, g: int, p: int) -> StateRecord:
    """Group g of round r, as process p finds it: states 1e-4 apart (distance << TOL) around (3 k, 0), k = r
    GROUPS + g; energies straddle the bin edge 100 k delta (offsets of +-3.5e-5 << WINDOW). Their stored
    gradient, 1e-2, makes that energy spread within the states' accuracy (identity rule: nfree g^2 / (2 |lambda|)
    = 1e-4 with the softest |lambda| = 1), so each group is one state."""
    k = r * GROUPS + g
    return StateRecord(coords=np.array([3.0 * k + 1e-4 * p, 0.0]), energy=(100 * k) * WINDOW + (p - 3.5) * 1e-5,
                       eigenvalues=np.array([-1.0, 2.0]), n_negative=1, n_zero=0, grad_max=1e-2,
                       unstable_mode=np.array([1.0, 0.0]))


def _group_of(energy: float) -> int:
    return int(round(energy / WINDOW / 100))


def _racer(url, run_id, rounds, barrier, p, broken, out):
    pot = get_system("paper2d").potential
    db = open_db(url)
    if broken == "no_bin_locks":  # PostgreSQL: one READ COMMITTED transaction, no pg_advisory_xact_lock
        import hydra_db.store.dedup as dedup

        from hydra_db.store.statements import Pending

        dedup.lock_keys = lambda *args, **kwargs: Pending(rows=[])
    elif broken == "check_before_lock":  # candidates read from a snapshot taken before the write lock
        import hydra_db.store.dedup as dedup

        read, snapshot = dedup.read_candidates, {}
        dedup.read_candidates = lambda session, *args, **kwargs: read(snapshot["session"], *args, **kwargs)
    info = db.read(lambda s: RunInfo.of(s.get(Run, run_id)))
    worker = f"racer-{p}"
    tasks = []
    while len(tasks) < rounds * GROUPS:  # claimed before the race: only the commits race
        got = db.write(claim_tasks, run_id, worker, 3600.0, limit=rounds * GROUPS - len(tasks), reap=False)
        assert got, "the run has too few climb tasks"
        tasks += got
    rng = np.random.default_rng(1000 + p)
    new, ids = 0, {}
    for r in range(rounds):
        order = rng.permutation(GROUPS)
        batch = [Finished(tasks[r * GROUPS + j], ClimbRecord(outcome="converged", saddle=_state(r, int(g), p)),
                          minimum_energy=0.0) for j, g in enumerate(order)]
        if broken == "check_before_lock":
            snapshot["session"] = Session(db.reader)
            snapshot["session"].execute(text("SELECT count(*) FROM saddles")).scalar()  # the read snapshot starts
        barrier.wait()
        done = db.write(complete_tasks, pot, batch, worker_id=worker, run=info, tol_sad=TOL)
        if broken == "check_before_lock":
            snapshot.pop("session").close()
        assert all(c.committed for c in done)
        for c, g in zip(done, order):
            new += c.is_new
            ids[r * GROUPS + int(g)] = c.state_id
    db.dispose()
    out.put((new, ids))


def _race(url, rounds, broken=None):
    db = open_db(url, create=True)
    run_id = make_run(db, n_minima=1, n_strings=N_PROCS * rounds * GROUPS)
    db.write(lambda s: s.execute(Run.__table__.update().values(energy_window_sad=WINDOW)))
    barrier = CTX.Barrier(N_PROCS)
    out = CTX.Queue()
    procs = [CTX.Process(target=_racer, args=(url, run_id, rounds, barrier, p, broken, out)) for p in range(N_PROCS)]
    for pr in procs:
        pr.start()
    results = [out.get(timeout=300) for _ in procs]  # a racer that raised never reports: fail, do not hang
    for pr in procs:
        pr.join(60)
        assert pr.exitcode == 0
    energies = db.read(lambda s: s.execute(select(Saddle.energy).where(Saddle.run_id == run_id)).scalars().all())
    n_attempts = db.read(lambda s: len(s.execute(select(StringAttempt.id)).all()))
    db.dispose()
    counts: dict[int, int] = {}
    for e in energies:
        counts[_group_of(e)] = counts.get(_group_of(e), 0) + 1
    assert n_attempts == N_PROCS * rounds * GROUPS  # every climb committed
    return results, counts


def _duplicates(counts) -> int:
    return sum(n - 1 for n in counts.values())


def _assert_one_per_group(results, counts, rounds):
    n_groups = rounds * GROUPS
    print(f"\nrace through complete_tasks: {N_PROCS} processes x {rounds} rounds x {GROUPS} states: "
          f"stored {sum(counts.values())}, duplicates {_duplicates(counts)}")
    assert sorted(counts) == list(range(n_groups))
    assert all(n == 1 for n in counts.values()), {k: n for k, n in counts.items() if n != 1}
    assert sum(new for new, _ in results) == n_groups  # one process stored each state...
    for k in range(n_groups):  # ...and every process links its climb to that one
        assert len({ids[k] for _, ids in results}) == 1


def test_race_sqlite(sqlite_url):
    results, counts = _race(sqlite_url, ROUNDS)
    _assert_one_per_group(results, counts, ROUNDS)


@pytest.mark.postgres
def test_race_postgres(pg_url):
    results, counts = _race(pg_url, ROUNDS)
    _assert_one_per_group(results, counts, ROUNDS)


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def test_race_300_rounds(backend, sqlite_url, request):
    url = sqlite_url if backend == "sqlite" else request.getfixturevalue("pg_url")
    results, counts = _race(url, 300)
    _assert_one_per_group(results, counts, 300)


@pytest.mark.postgres
def test_postgres_race_needs_the_bin_locks(pg_url):
    """The same race without pg_advisory_xact_lock (check and insert still in one READ COMMITTED
    transaction): duplicates."""
    rounds = 20
    _, counts = _race(pg_url, rounds, broken="no_bin_locks")
    print(f"\nno advisory locks (postgres): {_duplicates(counts)} duplicates in {rounds * GROUPS} contested states")
    assert _duplicates(counts) > 0


def test_sqlite_race_needs_the_check_under_the_write_lock(sqlite_url):
    """The same race with the candidates read from a snapshot taken before the write lock: duplicates."""
    rounds = 20
    _, counts = _race(sqlite_url, rounds, broken="check_before_lock")
    print(f"\ncheck before the lock (sqlite): {_duplicates(counts)} duplicates in {rounds * GROUPS} contested states")
    assert _duplicates(counts) > 0

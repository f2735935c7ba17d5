"""The dedup race: 8 processes released together by a barrier insert near-duplicate minima whose energies
straddle a bin edge; exactly one row per round must be stored (SQLite and PostgreSQL).

RELIABILITY.md: random chaos never hits this race; only a targeted barrier test does. The last test runs a
deliberately broken variant (check in one transaction, insert in another) to show the test can see races.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from types import SimpleNamespace

import numpy as np
import pytest
from sqlalchemy import select

from hydra_db.store import open_db
from hydra_db.store.dedup import StateRecord, find_duplicate, insert_unique_minimum
from hydra_db.store.models import Minimum
from hydra_db.systems import get_system

from test_queue import make_run

N_PROCS = 8
WINDOW = 1e-3  # energy window = bin width delta
TOL = 1e-2
ROUNDS = int(os.environ.get("HYDRA_RACE_ROUNDS", "100"))
CTX = mp.get_context("spawn")


def _round_state(r: int, p: int):
    """Round r: states 1e-4 apart (distance << TOL) around (3 r, 0); energies straddle the bin edge
    100 r * delta (offsets of +-3.5e-5 << WINDOW)."""
    x = np.array([3.0 * r + 1e-4 * p, 0.0])
    energy = (100 * r) * WINDOW + (p - 3.5) * 1e-5
    return x, energy


def _racer(url, run_id, rounds, barrier, p, broken, out):
    pot = get_system("paper2d").potential
    db = open_db(url)
    run = SimpleNamespace(id=run_id, energy_window_min=WINDOW, energy_window_sad=WINDOW)
    if broken == "nolock":  # one transaction, but without the PostgreSQL bin locks
        import hydra_db.store.dedup as dedup

        dedup.lock_energy_bins = lambda *args, **kwargs: None
    new = 0
    for r in range(rounds):
        x, e = _round_state(r, p)
        rec = StateRecord(coords=x, energy=e)
        barrier.wait()
        if broken == "split":  # check in one transaction, insert in a later one: racy on purpose
            dup = db.read(find_duplicate, Minimum, run_id, pot, x, e, WINDOW, TOL)
            if dup is None:
                db.write(lambda s: s.add(Minimum(run_id=run_id, energy=e, coords=x.tobytes(), n_particles=1, dim=2,
                                                 content_key=0, contact_hash="none", depth=1)))
                new += 1
        else:
            _, is_new = db.write(insert_unique_minimum, run, pot, rec, depth=1, tol=TOL)
            new += is_new
    db.dispose()
    out.put(new)


def _race(url, rounds, broken=False):
    db = open_db(url, create=True)
    run_id = make_run(db, n_minima=0)
    barrier = CTX.Barrier(N_PROCS)
    out = CTX.Queue()
    procs = [CTX.Process(target=_racer, args=(url, run_id, rounds, barrier, p, broken, out)) for p in range(N_PROCS)]
    for pr in procs:
        pr.start()
    news = [out.get(timeout=600) for _ in procs]
    for pr in procs:
        pr.join(60)
        assert pr.exitcode == 0
    energies = db.read(lambda s: s.execute(select(Minimum.energy).where(Minimum.run_id == run_id)).scalars().all())
    db.dispose()
    counts: dict[int, int] = {}
    for e in energies:
        k = int(round(e / WINDOW / 100))
        counts[k] = counts.get(k, 0) + 1
    return news, counts


def _assert_one_per_round(news, counts, rounds):
    duplicates = sum(n - 1 for n in counts.values())
    print(f"\nrace: {N_PROCS} processes x {rounds} rounds: stored {sum(counts.values())}, duplicates {duplicates}")
    assert sorted(counts) == list(range(rounds))
    assert all(n == 1 for n in counts.values()), {k: n for k, n in counts.items() if n != 1}
    assert sum(news) == rounds  # every process agreed on who inserted


def test_race_sqlite(sqlite_url):
    news, counts = _race(sqlite_url, ROUNDS)
    _assert_one_per_round(news, counts, ROUNDS)


@pytest.mark.postgres
def test_race_postgres(pg_url):
    news, counts = _race(pg_url, ROUNDS)
    _assert_one_per_round(news, counts, ROUNDS)


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def test_race_300_rounds(backend, sqlite_url, request):
    url = sqlite_url if backend == "sqlite" else request.getfixturevalue("pg_url")
    news, counts = _race(url, 300)
    _assert_one_per_round(news, counts, 300)


@pytest.mark.parametrize("backend", ["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def test_broken_variant_is_caught(backend, sqlite_url, request):
    """Check-then-insert in separate transactions stores duplicates: the barrier test detects races."""
    url = sqlite_url if backend == "sqlite" else request.getfixturevalue("pg_url")
    rounds = 20
    _, counts = _race(url, rounds, broken="split")
    duplicates = sum(n - 1 for n in counts.values())
    print(f"\nbroken variant ({backend}): {duplicates} duplicates in {rounds} rounds")
    assert duplicates > 0


@pytest.mark.postgres
def test_postgres_needs_the_bin_locks(pg_url):
    """Check and insert in one READ COMMITTED transaction but without pg_advisory_xact_lock: duplicates."""
    rounds = 20
    _, counts = _race(pg_url, rounds, broken="nolock")
    duplicates = sum(n - 1 for n in counts.values())
    print(f"\nno advisory lock (postgres): {duplicates} duplicates in {rounds} rounds")
    assert duplicates > 0

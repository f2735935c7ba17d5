"""Chaos: workers SIGKILLed at random moments (claiming, computing, committing) during a real paper2d run.

At the end every minimum must be explored exactly once (one string attempt per (minimum, string index)),
no state stored twice, no task lost, and the SQLite file must pass ``PRAGMA integrity_check``.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import time

import numpy as np
import pytest
from sqlalchemy import select

from hydra_db.explore import prepare_run
from hydra_db.params import HSMParams
from hydra_db.store import open_db
from hydra_db.store.models import Minimum, Saddle, StringAttempt, Task
from hydra_db.store.queue import run_finished
from hydra_db.systems import get_system
from hydra_db.worker import run_worker

CTX = mp.get_context("spawn")
LEASE_S = 2.0
N_WORKERS = 3
MAX_KILLS = int(os.environ.get("HYDRA_CHAOS_KILLS", "12"))
MIN_KILLS = 5  # the run must last long enough for at least this many kills


def _worker(url, run_id):
    run_worker(url, run_id, lease_s=LEASE_S, poll_s=0.05)


def _pairwise_min(coords: list[np.ndarray]) -> float:
    a = np.array(coords)
    if len(a) < 2:
        return np.inf
    d = np.linalg.norm(a[:, None, :] - a[None, :, :], axis=2)
    return float(d[~np.eye(len(a), dtype=bool)].min())


def _chaos(url):
    params = HSMParams(n_strings=96)  # 388 tasks: long enough to kill workers many times
    db = open_db(url, create=True)
    run_id = prepare_run(db, get_system("paper2d"), params, max_attempts=50)
    rng = np.random.default_rng(2026)
    procs = [CTX.Process(target=_worker, args=(url, run_id)) for _ in range(N_WORKERS)]
    for p in procs:
        p.start()
    kills, started = 0, N_WORKERS
    deadline = time.monotonic() + 400
    while time.monotonic() < deadline:
        if kills < MAX_KILLS:
            time.sleep(rng.uniform(0.1, 0.5))  # short: the fast engine finishes paper2d in seconds
            alive = [p for p in procs if p.is_alive()]
            if alive:
                victim = alive[rng.integers(len(alive))]
                os.kill(victim.pid, signal.SIGKILL)
                victim.join()
                kills += 1
        else:
            time.sleep(0.2)
        # keep N workers running (dead or finished ones are replaced until the run is finished)
        finished = db.read(run_finished, run_id)
        procs = [p for p in procs if p.is_alive()]
        if finished:
            break
        while len(procs) < N_WORKERS and not finished:
            p = CTX.Process(target=_worker, args=(url, run_id))
            p.start()
            procs.append(p)
            started += 1
    for p in procs:
        p.join(60)
    assert db.read(run_finished, run_id), "chaos run did not finish in time"

    def facts(s):
        tasks = s.execute(select(Task.kind, Task.state, Task.attempts)).all()
        attempts = s.execute(select(StringAttempt.minimum_id, StringAttempt.string_index)).all()
        minima = s.execute(select(Minimum.id, Minimum.explore_state, Minimum.coords)).all()
        saddles = s.execute(select(Saddle.id, Saddle.descent_state, Saddle.coords)).all()
        return tasks, attempts, minima, saddles

    tasks, attempts, minima, saddles = db.read(facts)
    integrity = "ok"
    if db.is_sqlite:
        with db.reader.connect() as conn:
            integrity = conn.exec_driver_sql("PRAGMA integrity_check").scalar()
    db.dispose()
    re_executions = sum(a - 1 for _, _, a in tasks)
    lost = sum(1 for _, st, _ in tasks if st != "done") + (len(minima) * params.n_strings - len(set(attempts)))
    duplicated = len(attempts) - len(set(attempts))
    print(f"\nchaos ({url.split(':')[0]}): workers started {started}, kills {kills}, tasks {len(tasks)}, "
          f"re-executions {re_executions}, lost {lost}, duplicated {duplicated}, minima {len(minima)}, "
          f"saddles {len(saddles)}, integrity {integrity}")
    assert kills >= MIN_KILLS
    assert integrity == "ok"
    assert lost == 0 and duplicated == 0
    assert all(st == "explored" for _, st, _ in minima)
    assert all(st == "done" for _, st, _ in saddles)
    # no state stored twice: stored states are pairwise further apart than the tolerance
    assert _pairwise_min([np.frombuffer(c) for _, _, c in minima]) > params.tol_min
    assert _pairwise_min([np.frombuffer(c) for _, _, c in saddles]) > params.tol_sad
    assert (len(minima), len(saddles)) == (4, 4)  # the surface's analytic count (test_explore.py)
    return re_executions


def test_chaos_sqlite(sqlite_url):
    _chaos(sqlite_url)


@pytest.mark.postgres
def test_chaos_postgres(pg_url):
    _chaos(pg_url)


# -- targeted crash points (docs/queue.md: after claim, after compute, mid-commit, after commit) ---------
class CrashingExecutor:
    """The real engine, but the worker process SIGKILLs itself at ``point`` during its first climb task."""

    def __init__(self, potential, params, *, point: str):
        from hydra_db.worker import EngineExecutor

        self.inner, self.point = EngineExecutor(potential, params), point
        if point in ("before_commit", "after_commit"):
            from sqlalchemy import event
            from sqlalchemy.engine import Engine

            def on_commit(conn):
                if getattr(self, "armed", False) and point == "before_commit":
                    os.kill(os.getpid(), signal.SIGKILL)  # the completion transaction never commits

            def after_commit(session):
                if getattr(self, "armed", False) and point == "after_commit":
                    os.kill(os.getpid(), signal.SIGKILL)  # committed, then gone

            event.listen(Engine, "commit", on_commit)
            from sqlalchemy.orm import Session

            event.listen(Session, "after_commit", after_commit)

    def climb(self, inp):
        if self.point == "after_claim":
            os.kill(os.getpid(), signal.SIGKILL)
        rec = self.inner.climb(inp)
        if self.point == "after_compute":
            os.kill(os.getpid(), signal.SIGKILL)
        self.armed = True
        return rec

    def descend(self, inp):
        return self.inner.descend(inp)


def _crashing_worker(url, run_id, point):
    import functools

    # no heartbeat during the task (heartbeat_s > task time), so the first commit after arming is the completion
    run_worker(url, run_id, lease_s=1.0, heartbeat_s=60.0, poll_s=0.05,
               executor_factory=functools.partial(CrashingExecutor, point=point))


@pytest.mark.parametrize("point", ["after_claim", "after_compute", "before_commit", "after_commit"])
def test_crash_points(sqlite_url, point):
    params = HSMParams(n_strings=4)
    db = open_db(sqlite_url, create=True)
    run_id = prepare_run(db, get_system("paper2d"), params, max_minima=1)
    p = CTX.Process(target=_crashing_worker, args=(sqlite_url, run_id, point))
    p.start()
    p.join(120)
    assert p.exitcode == -signal.SIGKILL
    first = db.read(lambda s: s.execute(select(Task).where(Task.string_index == 0)).scalar_one())
    committed = first.state == "done"
    assert committed == (point == "after_commit")
    run_worker(sqlite_url, run_id, lease_s=1.0, poll_s=0.05)  # a healthy worker finishes the run
    tasks = db.read(lambda s: s.execute(select(Task).where(Task.kind == "climb")).scalars().all())
    attempts = db.read(lambda s: s.execute(select(StringAttempt.string_index)).scalars().all())
    db.dispose()
    assert sorted(attempts) == [0, 1, 2, 3]  # each string committed exactly once
    assert all(t.state == "done" for t in tasks)
    t0 = next(t for t in tasks if t.string_index == 0)
    assert t0.attempts == (1 if committed else 2)  # re-executed only when its result was not committed


# -- chaos with pauses past the lease (benchmarks/bench_chaos.py, scaled down) -----------------------
@pytest.mark.slow
@pytest.mark.parametrize("backend", ["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def test_chaos_with_pauses_past_the_lease(backend, sqlite_url, request):
    """4 forked workers, 20 SIGKILLs and 4 SIGSTOP/SIGCONT pauses of 1.5-2.5 leases (the benchmark runs 8
    workers, 100 kills, 12 pauses): nothing lost or duplicated, no stale commit, integrity ok, and at least one
    paused worker's task was taken over while it was stopped."""
    import sys

    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
    from benchmarks.bench_chaos import chaos_run, failures

    url = sqlite_url if backend == "sqlite" else request.getfixturevalue("pg_url")
    r = chaos_run(url, workers=4, kills=20, pauses=4, n_strings=250, time_limit_s=240.0)  # long enough on a loaded host
    print(f"\nchaos with pauses ({backend}): {r}")
    assert failures(r, kills=20, pauses=4) == []
    assert r["re_executions"] > 0  # the kills and pauses did cost work that was redone

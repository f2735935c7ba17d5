"""Heartbeats never starve (issue 10, item 6): a worker computing one string for longer than its lease keeps
the lease, because the compiled loops release the GIL (numba ``nogil``) and the heartbeat thread runs during
the call.

The task is a real engine climb: a ``paper`` string on paper24 with ``tol_diff`` too small ever to be met, so
the climb is one compiled call that runs to its step budget (measured to last about three leases) and ends
``not_converged``. While it runs, the test process plays a second worker that reclaims expired leases, and
records the task's lease expiry against the database clock."""

from __future__ import annotations

import multiprocessing as mp
import time

import pytest
from sqlalchemy import select

from hydra_db.engine import climb
from hydra_db.explore import first_minimum
from hydra_db.params import HSMParams
from hydra_db.store import open_db
from hydra_db.store.dedup import energy_window
from hydra_db.store.models import StringAttempt, Task
from hydra_db.store.queue import claim_task, now_expr
from hydra_db.store.runs import create_run
from hydra_db.systems import get_system
from hydra_db.worker import run_worker

CTX = mp.get_context("spawn")
LEASE_S = 2.0


def _paper_params(n_steps: int) -> HSMParams:
    # tol_diff too small ever to be met: the climb runs its n_step_max steps in one compiled call
    return HSMParams(method="paper", n_strings=1, n_step_max=n_steps, tol_diff=1e-300)


def _steps_lasting(seconds: float, system, x_min) -> int:
    """Steps of the paper climb that take about ``seconds`` on this machine now (measured, after a warm-up call
    that also fills the numba cache the worker loads)."""
    probe = _paper_params(5_000)
    climb(system.potential, x_min, probe, 0)
    t0 = time.perf_counter()
    steps = climb(system.potential, x_min, probe, 0).steps
    return int(seconds * steps / (time.perf_counter() - t0))


def _worker_proc(url, run_id, out):
    out.put(run_worker(url, run_id, lease_s=LEASE_S, poll_s=0.05))


def _task_row(session):
    task = session.execute(select(Task)).scalar_one_or_none()  # none until the worker opens the minimum
    now = float(session.execute(select(now_expr(session))).scalar_one())
    return (None, None, now) if task is None else (task.state, task.lease_expires_at, now)


@pytest.mark.slow  # ~10-30 s: a worker process's start-up plus a task of three leases
def test_string_longer_than_its_lease_keeps_the_lease(sqlite_url):
    db = open_db(sqlite_url, create=True, write=True)
    system = get_system("paper24")
    first = first_minimum(system, HSMParams())  # the climb's tol_diff would keep a descent from ever stopping
    n_steps = _steps_lasting(3 * LEASE_S, system, first.coords)
    params = _paper_params(n_steps)
    window = energy_window(system.potential, first.coords, first.energy, params.tol)
    run_id = db.write(lambda s: create_run(s, system=system, params=params, seed=0, first=first, max_minima=1,
                                           energy_window_min=window, energy_window_sad=window))
    out = CTX.Queue()
    proc = CTX.Process(target=_worker_proc, args=(sqlite_url, run_id, out))
    proc.start()
    samples, stolen = [], []
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline:
            state, expires, now = db.read(_task_row)
            if state == "running":
                samples.append((now, expires))
            elif state in ("done", "failed"):
                break
            # once the worker holds the task, take it over if its lease expires
            reclaimed = db.write(claim_task, run_id, "reaper", LEASE_S, True) if samples else None
            if reclaimed is not None:
                stolen.append(reclaimed)
                break
            time.sleep(0.1)
        summary = out.get(timeout=120)
    finally:
        proc.join(60)
        if proc.is_alive():
            proc.kill()
    assert not stolen, "the lease expired during the computation and another worker reclaimed the task"
    # the task really ran longer than its lease, in one engine call
    attempt = db.read(lambda s: s.execute(select(StringAttempt)).scalar_one())
    assert attempt.outcome == "not_converged" and attempt.steps == n_steps
    assert summary.busy_s > 1.25 * LEASE_S, f"the climb took {summary.busy_s:.2f} s, not longer than the lease"
    # the lease never ran out, and the heartbeat extended it again and again during the call
    assert samples and all(expires > now for now, expires in samples)
    extensions = sum(b[1] > a[1] for a, b in zip(samples, samples[1:]))
    assert extensions >= summary.busy_s / LEASE_S, (extensions, summary.busy_s)
    task = db.read(lambda s: s.execute(select(Task)).scalar_one())
    assert (task.state, task.attempts, task.lease_token) == ("done", 1, 1)  # completed once, never re-leased
    assert summary.done == 1 and summary.abandoned == 0 and summary.stopped_by == "finished"
    db.dispose()

"""Queue semantics: claim / heartbeat / fenced completion / retries / stop rules / signals, on SQLite and
PostgreSQL. The executors here are test fakes (they sleep or raise on purpose); exploration with the real
engine is tested in test_explore.py."""

from __future__ import annotations

import functools
import multiprocessing as mp
import os
import signal
import time

import pytest
from sqlalchemy import select, update

from hydra_db.params import HSMParams
from hydra_db.store import open_db
from hydra_db.store.arrays import to_bytes
from hydra_db.store.models import Minimum, Run, StringAttempt, Task
from hydra_db.store.queue import (
    LeaseLost,
    claim_task,
    heartbeat,
    now_expr,
    open_next_minimum,
    run_finished,
    task_counts,
    task_seed,
)
from hydra_db.store.results import ClimbRecord, complete_climb
from hydra_db.systems import get_system
from hydra_db.worker import run_worker

CTX = mp.get_context("spawn")


# -- test fakes (module level so spawned processes can import them) --------------------------------
class FakeExecutor:
    """Climbs 'fail to converge' after ``sleep_s`` (``slow_sleep_s`` for string ``slow_string``); string
    ``poison_string`` always raises."""

    def __init__(self, potential, params, *, sleep_s=0.0, slow_string=None, slow_sleep_s=0.0, poison_string=None):
        self.sleep_s, self.slow_string, self.slow_sleep_s, self.poison_string = sleep_s, slow_string, slow_sleep_s, poison_string

    def climb(self, inp):
        i = inp.task.string_index
        if i == self.poison_string:
            raise RuntimeError(f"poison string {i}")
        time.sleep(self.slow_sleep_s if i == self.slow_string else self.sleep_s)
        return ClimbRecord(outcome="not_converged", status="not_converged", message="fake", steps=1)

    def descend(self, inp):  # no saddles are ever found by this fake
        raise AssertionError("no descend task expected")


def make_run(db, *, n_minima=1, n_strings=3, max_attempts=3, energies=None, depths=None, **run_fields) -> int:
    system = get_system("paper2d")
    params = HSMParams(n_strings=n_strings)

    def f(s):
        run = Run(system_name=system.name, system_spec=system.spec(), params=params.to_dict(), method=params.method,
                  seed=7, code_version="test", energy_window_min=1e-3, energy_window_sad=1e-3,
                  max_attempts=max_attempts, n_opened=0, **run_fields)
        s.add(run)
        s.flush()
        for i in range(n_minima):
            e = float(energies[i]) if energies is not None else float(i)
            s.add(Minimum(run_id=run.id, energy=e, coords=to_bytes([0.1 * i, 0.0]), n_particles=1, dim=2,
                          content_key=1000 + i, contact_hash="", depth=depths[i] if depths is not None else 0,
                          explore_state="new", climbs_left=0))
        return run.id

    return db.write(f)


def _worker_proc(url, run_id, kwargs, factory, out):
    summary = run_worker(url, run_id, executor_factory=factory, **kwargs)
    out.put(summary)


# -- claim / lease ---------------------------------------------------------------------------------
def test_claim_opens_minimum_and_leases_from_db_clock(db_url):
    db = open_db(db_url, create=True)
    run_id = make_run(db, n_strings=3)
    before = db.read(lambda s: s.execute(select(now_expr(s))).scalar())
    task = db.write(claim_task, run_id, "w1", 30.0)
    assert task.kind == "climb" and task.string_index == 0 and task.lease_token == 1 and task.attempts == 1
    assert task.seed == task_seed(7, 1000, 0)
    row = db.read(lambda s: s.get(Task, task.id))
    assert row.state == "running" and row.worker_id == "w1"
    assert before + 29.0 < row.lease_expires_at < before + 31.0 + 5.0
    assert db.read(task_counts, run_id) == {"todo": 2, "running": 1, "done": 0, "failed": 0}
    m = db.read(lambda s: s.execute(select(Minimum).where(Minimum.run_id == run_id)).scalar_one())
    assert (m.explore_state, m.climbs_left, m.opened_seq) == ("exploring", 3, 0)
    # the next claims take the remaining strings in order, then nothing is left
    assert [db.write(claim_task, run_id, "w2", 30.0).string_index for _ in range(2)] == [1, 2]
    assert db.write(claim_task, run_id, "w2", 30.0) is None
    assert not db.read(run_finished, run_id)  # three tasks still running
    db.dispose()


def test_stale_lease_cannot_commit_and_heartbeat_reports_loss(db_url):
    db = open_db(db_url, create=True)
    run_id = make_run(db, n_strings=1)
    potential = get_system("paper2d").potential
    a = db.write(claim_task, run_id, "A", 30.0)
    assert db.write(heartbeat, a, 30.0)
    # A stalls past its lease; B takes the task over
    db.write(lambda s: s.execute(update(Task).where(Task.id == a.id).values(lease_expires_at=now_expr(s) - 1.0)))
    b = db.write(claim_task, run_id, "B", 30.0)
    assert b.id == a.id and b.lease_token == a.lease_token + 1 and b.attempts == 2
    assert not db.write(heartbeat, a, 30.0)
    rec = ClimbRecord(outcome="not_converged", status="not_converged")
    with pytest.raises(LeaseLost):
        db.write(complete_climb, potential, a, rec, worker_id="A", tol_sad=0.01)
    assert db.read(lambda s: s.execute(select(StringAttempt)).all()) == []  # A's transaction wrote nothing
    db.write(complete_climb, potential, b, rec, worker_id="B", tol_sad=0.01)
    # and A still cannot commit after B finished
    with pytest.raises(LeaseLost):
        db.write(complete_climb, potential, a, rec, worker_id="A", tol_sad=0.01)
    attempts = db.read(lambda s: s.execute(select(StringAttempt.worker_id)).scalars().all())
    assert attempts == ["B"]
    assert db.read(lambda s: s.get(Task, a.id).state) == "done"
    assert db.read(lambda s: s.execute(select(Minimum.explore_state)).scalar()) == "explored"
    assert db.read(run_finished, run_id)
    db.dispose()


def test_poison_task_fails_after_max_attempts_and_queue_drains(db_url):
    db = open_db(db_url, create=True)
    run_id = make_run(db, n_minima=2, n_strings=4, max_attempts=3)
    summary = run_worker(db_url, run_id, lease_s=10.0, poll_s=0.01,
                         executor_factory=functools.partial(FakeExecutor, poison_string=1))
    assert summary.stopped_by == "finished"
    tasks = db.read(lambda s: s.execute(select(Task).order_by(Task.id)).scalars().all())
    assert len(tasks) == 8
    poison = [t for t in tasks if t.string_index == 1]
    assert all(t.state == "failed" and t.attempts == 3 and "poison string 1" in t.last_error for t in poison)
    assert all(t.state == "done" and t.attempts == 1 for t in tasks if t.string_index != 1)
    assert summary.failed_attempts == 6 and summary.done == 6
    outcomes = db.read(lambda s: sorted(s.execute(select(StringAttempt.outcome)).scalars().all()))
    assert outcomes == ["not_converged"] * 6 + ["task_failed"] * 2
    states = db.read(lambda s: s.execute(select(Minimum.explore_state)).scalars().all())
    assert states == ["explored", "explored"]
    db.dispose()


# -- stop rules and order --------------------------------------------------------------------------
@pytest.mark.parametrize("order, expected", [("bfs", [2, 0]), ("energy", [1, 2])])
def test_open_order_and_max_minima(sqlite_url, order, expected):
    db = open_db(sqlite_url, create=True)
    # minima ids 1..3: energies 5, -1, 0 ; depths 1, 2, 0
    run_id = make_run(db, n_minima=3, energies=[5.0, -1.0, 0.0], depths=[1, 2, 0], explore_order=order, max_minima=2)
    opened = [db.write(open_next_minimum, run_id) for _ in range(3)]
    ids = db.read(lambda s: s.execute(select(Minimum.id).order_by(Minimum.id)).scalars().all())
    assert opened[:2] == [ids[i] for i in expected] and opened[2] is None  # max_minima = 2 holds
    assert db.read(lambda s: s.get(Run, run_id).n_opened) == 2
    db.dispose()


def test_max_energy_and_depth_gate_opening(sqlite_url):
    db = open_db(sqlite_url, create=True)
    run_id = make_run(db, n_minima=3, energies=[0.0, 2.0, 0.5], depths=[0, 1, 3], max_energy=1.0, max_depth=2)
    assert db.write(open_next_minimum, run_id) is not None
    assert db.write(open_next_minimum, run_id) is None  # energy 2.0 > 1.0, depth 3 > 2
    db.dispose()


# -- processes: zombie and signals -----------------------------------------------------------------
def _wait_for(pred, timeout=60.0, step=0.05):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step)
    return False


def test_zombie_worker_commit_rejected(db_url):
    """A is SIGSTOPped past its lease while computing string 0; B takes the task over and finishes the run;
    A is resumed and its result is rejected (heartbeat loss or fenced commit)."""
    db = open_db(db_url, create=True)
    run_id = make_run(db, n_strings=2)
    lease = 1.5
    out_a, out_b = CTX.Queue(), CTX.Queue()
    factory_a = functools.partial(FakeExecutor, slow_string=0, slow_sleep_s=2.0 * lease)
    pa = CTX.Process(target=_worker_proc, args=(db_url, run_id, dict(lease_s=lease, poll_s=0.05, max_tasks=1), factory_a, out_a))
    pa.start()
    try:
        assert _wait_for(lambda: db.read(lambda s: s.execute(select(Task.state).where(Task.string_index == 0)).scalar()) == "running")
        os.kill(pa.pid, signal.SIGSTOP)
        time.sleep(lease + 0.5)
        pb = CTX.Process(target=_worker_proc, args=(db_url, run_id, dict(lease_s=lease, poll_s=0.05), FakeExecutor, out_b))
        pb.start()
        sb = out_b.get(timeout=120)
        pb.join(30)
        assert sb.done == 2 and sb.stopped_by == "finished"
    finally:
        os.kill(pa.pid, signal.SIGCONT)
    sa = out_a.get(timeout=60)
    pa.join(30)
    assert sa.abandoned == 1 and sa.done == 0
    t0 = db.read(lambda s: s.execute(select(Task).where(Task.string_index == 0)).scalar_one())
    assert t0.state == "done" and t0.worker_id == sb.worker_id and t0.lease_token == 2
    workers = db.read(lambda s: s.execute(select(StringAttempt.worker_id).where(StringAttempt.string_index == 0)).scalars().all())
    assert workers == [sb.worker_id]
    db.dispose()


def test_sigterm_finishes_current_task_second_releases(sqlite_url):
    db = open_db(sqlite_url, create=True)
    run_id = make_run(db, n_strings=3)
    factory = functools.partial(FakeExecutor, sleep_s=1.5)
    # one SIGTERM: the running task completes, the worker stops
    out = CTX.Queue()
    p = CTX.Process(target=_worker_proc, args=(sqlite_url, run_id, dict(lease_s=30.0, poll_s=0.05), factory, out))
    p.start()
    assert _wait_for(lambda: db.read(task_counts, run_id)["running"] == 1)
    os.kill(p.pid, signal.SIGTERM)
    s1 = out.get(timeout=60)
    p.join(30)
    assert s1.stopped_by == "signal" and s1.done == 1 and s1.released == 0
    assert db.read(task_counts, run_id) == {"todo": 2, "running": 0, "done": 1, "failed": 0}
    # two SIGTERMs: the computation is interrupted and the task goes back to todo, attempt not counted
    p = CTX.Process(target=_worker_proc, args=(sqlite_url, run_id, dict(lease_s=30.0, poll_s=0.05), factory, out))
    p.start()
    assert _wait_for(lambda: db.read(task_counts, run_id)["running"] == 1)
    os.kill(p.pid, signal.SIGTERM)
    time.sleep(0.2)
    os.kill(p.pid, signal.SIGTERM)
    s2 = out.get(timeout=60)
    p.join(30)
    assert s2.released == 1 and s2.done == 0
    assert db.read(task_counts, run_id) == {"todo": 2, "running": 0, "done": 1, "failed": 0}
    assert db.read(lambda s: s.execute(select(Task.attempts).where(Task.state == "todo")).scalars().all()) == [0, 0]
    db.dispose()


@pytest.mark.postgres
def test_run_finished_reads_one_snapshot(pg_url, monkeypatch):
    """Another worker opens the run's only minimum between run_finished's two reads (no task yet, then no
    minimum left to open): under READ COMMITTED that looked like a finished run."""
    import hydra_db.store.queue as queue

    db = open_db(pg_url, create=True)
    run_id = make_run(db, n_strings=2)
    original = queue.next_openable_minimum
    meanwhile = [True]

    def opened_meanwhile(session, run):
        if meanwhile.pop() if meanwhile else False:  # once, not in the claim's own opening of the minimum
            assert db.write(claim_task, run_id, "other", 30.0) is not None  # opens the minimum, claims a climb
        return original(session, run)

    monkeypatch.setattr(queue, "next_openable_minimum", opened_meanwhile)
    assert not db.read(queue.run_finished, run_id)
    monkeypatch.setattr(queue, "next_openable_minimum", original)
    assert not db.read(queue.run_finished, run_id)  # and afterwards: the claimed climbs are running
    db.dispose()

"""Batched claims and commits (worker.py, store.results.complete_tasks), on SQLite and PostgreSQL: a batch
is claimed in queue order with one lease token per task, each task of a committed batch is fenced on its own
(a lost lease writes nothing of that task and keeps the others), and a climb that stopped into a saddle found
earlier in its batch is stored as that saddle's duplicate, or sent back to the queue when that saddle's task
lost its lease."""

from __future__ import annotations

import numpy as np
import pytest
from sqlalchemy import select, update

from hydra_db.explore import explore
from hydra_db.params import HSMParams
from hydra_db.store import open_db
from hydra_db.store.dedup import StateRecord
from hydra_db.store.models import Edge, Minimum, Run, Saddle, StringAttempt, Task
from hydra_db.store.queue import claim_task, claim_tasks, now_expr, task_counts
from hydra_db.store.results import ClimbRecord, Finished, RunInfo, complete_tasks
from hydra_db.systems import get_system
from hydra_db.worker import DEFAULT_BATCH_S, DEFAULT_LEASE_S, BatchSizer, check_batch_s, default_batch_s, run_worker

from test_queue import make_run

TOL = 0.01


def _expire(db, task_id):
    db.write(lambda s: s.execute(update(Task).where(Task.id == task_id).values(lease_expires_at=now_expr(s) - 1.0)))


def _run_info(db, run_id):
    return db.read(lambda s: RunInfo.of(s.get(Run, run_id)))


def test_claim_tasks_takes_a_batch_in_queue_order(db_url):
    db = open_db(db_url, create=True)
    run_id = make_run(db, n_strings=5)
    first = db.write(claim_tasks, run_id, "w", 30.0, limit=3)
    assert [t.string_index for t in first] == [0, 1, 2]
    assert all(t.lease_token == 1 and t.attempts == 1 for t in first)
    assert db.write(claim_tasks, run_id, "w", 30.0, limit=5) and db.read(task_counts, run_id)["todo"] == 0
    assert db.write(claim_tasks, run_id, "w", 30.0, limit=5) == []  # one minimum only, all claimed
    with pytest.raises(ValueError, match="limit"):
        db.write(claim_tasks, run_id, "w", 30.0, limit=0)
    db.dispose()


def test_batch_commit_fences_each_task_on_its_own(db_url):
    db = open_db(db_url, create=True)
    run_id = make_run(db, n_strings=3)
    pot = get_system("paper2d").potential
    batch = db.write(claim_tasks, run_id, "A", 30.0, limit=3)
    _expire(db, batch[1].id)  # A stalls on the second task; B takes it over
    b = db.write(claim_task, run_id, "B", 30.0)
    assert b.id == batch[1].id
    items = [Finished(t, ClimbRecord(outcome="not_converged", status="not_converged")) for t in batch]
    done = db.write(complete_tasks, pot, items, worker_id="A", run=_run_info(db, run_id), tol_sad=TOL)
    assert [c.committed for c in done] == [True, False, True]
    attempts = db.read(lambda s: s.execute(select(StringAttempt.string_index, StringAttempt.worker_id)
                                           .order_by(StringAttempt.string_index)).all())
    assert [tuple(a) for a in attempts] == [(0, "A"), (2, "A")]  # nothing of the lost task
    states = db.read(lambda s: dict(s.execute(select(Task.string_index, Task.state)).all()))
    assert states == {0: "done", 1: "running", 2: "done"}
    m = db.read(lambda s: s.execute(select(Minimum)).scalar_one())
    assert (m.climbs_left, m.explore_state) == (1, "exploring")  # B's string is still out
    db.dispose()


def _saddle_record():
    return StateRecord(coords=np.array([0.0, 0.5]), energy=1.25, eigenvalues=np.array([-1.0, 2.0]), n_negative=1,
                       n_zero=0, grad_max=0.0, unstable_mode=np.array([1.0, 0.0]))


def test_climb_stopping_into_a_saddle_of_its_batch_is_its_duplicate(db_url):
    db = open_db(db_url, create=True)
    run_id = make_run(db, n_strings=2)
    pot = get_system("paper2d").potential
    a, b = db.write(claim_tasks, run_id, "A", 30.0, limit=2)
    path = (np.zeros((2, 2)), np.zeros(2))
    items = [Finished(a, ClimbRecord(outcome="converged", saddle=_saddle_record(), path_images=path[0],
                                     path_energies=path[1])),
             Finished(b, ClimbRecord(outcome="duplicate", status="known_saddle"), same_as=0)]
    done = db.write(complete_tasks, pot, items, worker_id="A", run=_run_info(db, run_id), tol_sad=TOL)
    assert [c.outcome for c in done] == ["new_saddle", "duplicate"] and done[0].state_id == done[1].state_id
    assert db.read(lambda s: len(s.execute(select(Saddle)).all())) == 1
    assert db.read(lambda s: len(s.execute(select(Edge)).all())) == 1
    attempts = db.read(lambda s: s.execute(select(StringAttempt.outcome, StringAttempt.saddle_id)
                                           .order_by(StringAttempt.string_index)).all())
    assert [tuple(x) for x in attempts] == [("new_saddle", done[0].state_id), ("duplicate", done[0].state_id)]
    assert db.read(lambda s: s.execute(select(Minimum.explore_state)).scalar()) == "explored"
    db.dispose()


def test_climb_stopping_into_a_lost_saddle_goes_back_to_the_queue(db_url):
    db = open_db(db_url, create=True)
    run_id = make_run(db, n_strings=2)
    pot = get_system("paper2d").potential
    a, b = db.write(claim_tasks, run_id, "A", 30.0, limit=2)
    _expire(db, a.id)
    assert db.write(claim_task, run_id, "B", 30.0).id == a.id  # B owns the saddle's task now
    items = [Finished(a, ClimbRecord(outcome="converged", saddle=_saddle_record())),
             Finished(b, ClimbRecord(outcome="duplicate", status="known_saddle"), same_as=0)]
    done = db.write(complete_tasks, pot, items, worker_id="A", run=_run_info(db, run_id), tol_sad=TOL)
    assert [(c.committed, c.released) for c in done] == [(False, False), (False, True)]
    assert db.read(lambda s: s.execute(select(StringAttempt)).all()) == []
    assert db.read(lambda s: s.execute(select(Saddle)).all()) == []
    row = db.read(lambda s: s.get(Task, b.id))
    assert (row.state, row.attempts, row.worker_id) == ("todo", 0, None)  # recomputed later, attempt not counted
    db.dispose()


def test_batch_sizer():
    sizer = BatchSizer(batch_s=0.2, max_batch=16)
    assert sizer.size() == 1  # nothing timed yet
    sizer.observe(0.02)
    assert sizer.size() == 10
    sizer.observe(0.0)  # running mean 0.016 s
    assert sizer.size() == 12
    for _ in range(50):
        sizer.observe(1e-5)
    assert sizer.size() == 16  # capped
    for _ in range(50):
        sizer.observe(1.0)
    assert sizer.size() == 1  # long tasks one at a time
    assert BatchSizer(batch_s=0.0, max_batch=16).size() == 1


def test_the_default_batch_is_the_backends_and_fits_a_quarter_of_the_lease():
    assert default_batch_s("postgresql", DEFAULT_LEASE_S) == DEFAULT_BATCH_S["postgresql"] == 2.0
    assert default_batch_s("sqlite", DEFAULT_LEASE_S) == DEFAULT_BATCH_S["sqlite"] == 0.2
    assert default_batch_s("postgresql", 4.0) == 1.0  # a short lease: its quarter, as an explicit batch must be
    check_batch_s(default_batch_s("postgresql", 4.0), 4.0)


def test_bad_batch_seconds_is_refused_before_anything_is_written(tmp_path):
    from hydra_db.errors import HydraInputError

    url = f"sqlite:///{tmp_path / 'b.db'}"
    with pytest.raises(HydraInputError, match="--batch-seconds must be between 0 and a quarter of the lease"):
        explore(url, get_system("paper2d"), HSMParams(), workers=1, batch_s=-1.0)
    with pytest.raises(HydraInputError, match="--batch-seconds"):
        explore(url, get_system("paper2d"), HSMParams(), workers=1, batch_s=40.0, lease_s=120.0)
    assert not (tmp_path / "b.db").exists()


def _states(url):
    db = open_db(url, write=False)
    minima = db.read(lambda s: sorted(round(e, 9) for e in s.execute(select(Minimum.energy)).scalars()))
    saddles = db.read(lambda s: sorted(round(e, 9) for e in s.execute(select(Saddle.energy)).scalars()))
    attempts = db.read(lambda s: s.execute(select(StringAttempt.minimum_id)).all())
    db.dispose()
    return minima, saddles, len(attempts)


def test_batched_worker_finds_the_states_of_single_task_claims(tmp_path):
    """paper24, 2 minima, one worker: claiming one task at a time (batch_s=0) and in batches stores the same
    minima and saddles (the seeds are per string; an early stop into a saddle of the batch changes only how a
    duplicate is recorded)."""
    system, params = get_system("paper24"), HSMParams(method="fast")
    results = {}
    for batch_s in (0.0, 0.2):
        url = f"sqlite:///{tmp_path / f'b{batch_s}.db'}"
        explore(url, system, params, workers=1, max_minima=2, batch_s=batch_s)
        results[batch_s] = _states(url)
    (m0, s0, n0), (m1, s1, n1) = results[0.0], results[0.2]
    assert m0 == m1 and s0 == s1 and n0 == n1 == 2 * params.n_strings
    assert len(s0) >= 2  # a meaningful comparison: several saddles were found


def test_short_tasks_are_claimed_and_committed_in_batches(sqlite_url, tmp_path):
    """12 fake 2-ms strings: one task at a time takes a transaction per task (its commit and the next claim); batches of ~0.2 s take
    far fewer transactions, and every string is committed exactly once either way."""
    import functools

    from sqlalchemy import event
    from sqlalchemy.engine import Engine

    from test_queue import FakeExecutor

    commits = []
    listener = lambda conn: commits.append(1)  # noqa: E731
    event.listen(Engine, "commit", listener)
    try:
        counts = {}
        for batch_s in (0.0, 0.2):
            url = f"sqlite:///{tmp_path / f'q{batch_s}.db'}"
            db = open_db(url, create=True)
            run_id = make_run(db, n_minima=2, n_strings=6)
            commits.clear()
            summary = run_worker(url, run_id, lease_s=10.0, poll_s=0.01, batch_s=batch_s,
                                 executor_factory=functools.partial(FakeExecutor, sleep_s=0.002))
            counts[batch_s] = len(commits)
            attempts = db.read(lambda s: sorted(s.execute(select(StringAttempt.minimum_id, StringAttempt.string_index)).all()))
            db.dispose()
            assert summary.done == 12 and summary.stopped_by == "finished"
            assert len(attempts) == len(set(attempts)) == 12
    finally:
        event.remove(Engine, "commit", listener)
    assert counts[0.0] >= 12, counts  # a commit of each task (merged with the next claim)
    assert counts[0.2] <= counts[0.0] / 2, counts


def test_one_batch_finding_a_state_twice_stores_it_once(db_url):
    """Two climbs of a batch reach the same new saddle: one row, the second is its duplicate. Two descents of
    a batch reach the same new minimum: one row, at the lower of the two depths."""
    from hydra_db.store.results import DescentRecord

    db = open_db(db_url, create=True)
    run_id = make_run(db, n_strings=3)
    pot = get_system("paper2d").potential
    info = _run_info(db, run_id)
    c0, c1, c2 = db.write(claim_tasks, run_id, "A", 30.0, limit=3)
    other = StateRecord(coords=np.array([1.0, 0.5]), energy=1.75, eigenvalues=np.array([-1.0, 2.0]), n_negative=1,
                        n_zero=0, grad_max=0.0, unstable_mode=np.array([1.0, 0.0]))
    items = [Finished(c0, ClimbRecord(outcome="converged", saddle=_saddle_record())),
             Finished(c1, ClimbRecord(outcome="converged", saddle=_saddle_record())),
             Finished(c2, ClimbRecord(outcome="converged", saddle=other))]
    done = db.write(complete_tasks, pot, items, worker_id="A", run=info, tol_sad=TOL)
    assert [c.outcome for c in done] == ["new_saddle", "duplicate", "new_saddle"]
    assert done[0].state_id == done[1].state_id != done[2].state_id
    assert db.read(lambda s: len(s.execute(select(Saddle)).all())) == 2
    assert db.read(lambda s: len(s.execute(select(Edge)).all())) == 2  # the repeated edge is written once
    d0, d1 = db.write(claim_tasks, run_id, "A", 30.0, limit=2)
    assert d0.kind == d1.kind == "descend"
    new_min = StateRecord(coords=np.array([2.0, 0.0]), energy=-1.0)
    items = [Finished(d0, DescentRecord(status="converged", minimum=new_min), origin_depth=3),
             Finished(d1, DescentRecord(status="converged", minimum=new_min), origin_depth=1)]
    done = db.write(complete_tasks, pot, items, worker_id="A", run=info, tol_min=TOL)
    assert [c.is_new for c in done] == [True, False] and done[0].state_id == done[1].state_id
    m = db.read(lambda s: s.get(Minimum, done[0].state_id))
    assert m.depth == 2  # 1 + the lower origin depth
    ends = db.read(lambda s: s.execute(select(Saddle.descent_minimum_id)).scalars().all())
    assert ends == [m.id, m.id]
    db.dispose()


def test_a_batch_takes_only_its_fair_share_of_a_thin_queue(db_url):
    """Two live workers and one minimum of 6 strings: a batch of up to 16 takes ceil(6/2) = 3 and leaves the
    rest; a worker stamped longer ago than the lease does not count."""
    from hydra_db.store.models import Worker
    from hydra_db.store.queue import register_worker

    db = open_db(db_url, create=True)
    run_id = make_run(db, n_strings=6)
    db.write(register_worker, "A", run_id, "h", 1)
    db.write(register_worker, "B", run_id, "h", 2)
    db.write(register_worker, "gone", run_id, "h", 3)
    db.write(lambda s: s.execute(update(Worker).where(Worker.id == "gone").values(last_heartbeat=now_expr(s) - 100.0)))
    a = db.write(claim_tasks, run_id, "A", 30.0, limit=16)
    assert [t.string_index for t in a] == [0, 1, 2]
    b = db.write(claim_tasks, run_id, "B", 30.0, limit=16)
    assert [t.string_index for t in b] == [3, 4]  # ceil(3 / 2)
    db.dispose()

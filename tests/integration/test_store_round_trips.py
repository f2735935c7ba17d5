"""The hot path's batched writes and claims: what they write (the same on SQLite and PostgreSQL, where they
take other forms) and, on PostgreSQL, how few round trips a claim takes."""

from __future__ import annotations

import pytest
from sqlalchemy import event, select
from test_queue import make_run

from hydra_db.store import open_db
from hydra_db.store.models import Minimum, Task
from hydra_db.store.queue import claim_tasks, task_counts
from hydra_db.store.statements import write_many


def _task(run_id: int, key: str, **extra) -> dict:
    return {"run_id": run_id, "kind": "climb", "task_key": key, "minimum_id": None, "saddle_id": None,
            "string_index": None, "seed": 2**40 + len(key), **extra}


def test_write_many_inserts_in_order_skips_known_keys_and_fills_defaults(db_url):
    """write_many("insert_task"): serial ids follow the rows, a key that exists (or repeats in the batch) is
    skipped, NULLs stay NULL, and columns the rows leave out get the models' defaults (as SQLAlchemy's
    executemany gives them)."""
    db = open_db(db_url, create=True)
    run_id = make_run(db)
    db.write(lambda s: write_many(s.connection(), "insert_task", [_task(run_id, "a")]))
    rows = [_task(run_id, "c"), _task(run_id, "a"), _task(run_id, "b"), _task(run_id, "c")]
    db.write(lambda s: write_many(s.connection(), "insert_task", rows))
    got = db.read(lambda s: s.execute(select(Task.task_key, Task.state, Task.priority, Task.attempts,
                                             Task.max_attempts, Task.lease_token, Task.minimum_id, Task.seed)
                                      .where(Task.run_id == run_id).order_by(Task.id)).all())
    assert [g[0] for g in got] == ["a", "c", "b"]
    assert all(g[1:] == ("todo", 0, 0, 3, 0, None, 2**40 + 1) for g in got)
    db.write(lambda s: write_many(s.connection(), "insert_task", []))  # nothing to write: no statement
    assert db.read(task_counts, run_id)["todo"] == 3
    db.dispose()


def test_write_many_refuses_rows_with_different_keys(db_url):
    db = open_db(db_url, create=True)
    run_id = make_run(db)
    with pytest.raises(ValueError, match="same keys"):
        db.write(lambda s: write_many(s.connection(), "insert_task",
                                      [_task(run_id, "a"), _task(run_id, "b", priority=2)]))
    assert db.read(task_counts, run_id)["todo"] == 0
    db.dispose()


@pytest.mark.postgres
def test_a_claim_that_opens_minima_takes_one_round_trip_per_step(pg_url):
    """Two minima of 3 strings, a claim of up to 10: [claim] (empty queue) | [lock, claim, next] | [open the
    first, claim its 3, next] | [open the second, claim its 3, next: none] | COMMIT -- 5 round trips (the
    BEGIN rides the first). Each step waited for its reap, lock, opening and claim one by one before: 16."""
    from benchmarks.bench_store import _StatementCounter

    counter = _StatementCounter()
    hooks = counter.install()  # (before the engine connects: it counts at the connections' cursors)
    try:
        db = open_db(pg_url, create=True)
        run_id = make_run(db, n_minima=2, n_strings=3)
        before = counter.round_trips
        tasks = db.write(claim_tasks, run_id, "w1", 30.0, limit=10)
        round_trips = counter.round_trips - before
    finally:
        for target, name, fn in hooks:
            event.remove(target, name, fn)
    assert len(tasks) == 6 and {t.string_index for t in tasks} == {0, 1, 2}
    assert db.read(lambda s: s.execute(select(Minimum.explore_state).where(Minimum.run_id == run_id)).scalars().all()) \
        == ["exploring", "exploring"]
    assert round_trips == 5, counter.by_kind
    db.dispose()

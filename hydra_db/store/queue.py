"""The work queue in the database: claim, heartbeat, fenced completion, failure, release.

Every function here takes a ``Session`` inside a write transaction opened by ``Database.write`` (so on
SQLite it runs under ``BEGIN IMMEDIATE``) and commits nothing itself. The protocol (docs/queue.md):

* **Claim** -- one ``UPDATE tasks SET state='running', lease_token=lease_token+1, lease_expires_at=<db now>+L
  WHERE id IN (SELECT id ... WHERE state='todo' ORDER BY priority, id LIMIT n [FOR UPDATE SKIP LOCKED])
  RETURNING ...``, committed at once by the caller. ``n`` is 1 unless the worker batches short tasks; each
  task of a batch keeps its own lease token. Expired leases are first put back to ``todo`` (or
  ``failed`` once ``max_attempts`` claims have been used). When nothing is claimable the next minimum is
  *opened* (its ``n_strings`` climb tasks enqueued) following the run's order and stop rules.
* **Heartbeat** -- ``UPDATE ... SET lease_expires_at=<db now>+L WHERE id AND state='running' AND
  lease_token=?``; touching no row means the lease was lost.
* **Completion** -- :func:`fence_done_many` marks tasks done with the same fence; a task whose row it does
  not hit lost its lease, and none of its results are written (:class:`LeaseLost` for a single task) --
  unless :func:`done_by_claim` finds it done under the same token: a retried commit whose first attempt
  went through (its acknowledgement was lost), so completion is idempotent on the lease tokens.

Lease times are float epoch seconds from the database clock.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from sqlalchemy import case, exists, func, select, text, update
from sqlalchemy.orm import Session

from .models import Run, Saddle, StringAttempt, Task, Worker
from .statements import Pending, db_now_column, one_round_trip, send, stmts, write_many

PRIORITY_DESCEND = 0  # descents first: they are short and produce the minima that feed the queue
PRIORITY_CLIMB = 1


class LeaseLost(RuntimeError):
    """The task's lease was taken over (or it was already finished): this worker must not commit."""


@dataclass(frozen=True)
class ClaimedTask:
    id: int
    run_id: int
    kind: str
    lease_token: int
    minimum_id: int | None
    saddle_id: int | None
    string_index: int | None
    seed: int
    attempts: int
    priority: int = 1


def now_expr(session: Session):
    """The database clock as a SQL expression (float epoch seconds)."""
    return db_now_column(session.get_bind().dialect.name)


def _is_pg(session: Session) -> bool:
    return session.get_bind().dialect.name == "postgresql"


def _run_sql(session: Session, stmt, params: dict | list[dict]):
    """Execute a prebuilt statement (statements.py) on the session's connection (a list: one row each)."""
    return session.connection().execute(stmt, params)


def task_seed(run_seed: int, minimum_content_key: int, string_index: int) -> int:
    """Seed of one string: SeedSequence([run seed, the minimum's content key, string index]).

    The minimum's row id depends on which worker committed first, so it is not used; the content key is a
    hash of its rounded coordinates (dedup.content_key) and is the same whichever duplicate got stored."""
    words = np.random.SeedSequence([int(run_seed), int(minimum_content_key), int(string_index)]).generate_state(2, np.uint32)
    return (int(words[0]) | (int(words[1]) << 32)) & ((1 << 63) - 1)


# -- enqueue -------------------------------------------------------------------------------------
def _task_row(run, kind: str, key: str, minimum_id, saddle_id, string_index, seed: int, priority: int) -> dict:
    return dict(run_id=run.id, kind=kind, task_key=key, minimum_id=minimum_id, saddle_id=saddle_id,
                string_index=string_index, seed=seed, state="todo", priority=priority, attempts=0,
                max_attempts=run.max_attempts, lease_token=0, lease_expires_at=None, worker_id=None,
                last_error=None, finished_at=None)


def enqueue_climbs(session: Session, run, minimum_id: int, content_key: int, n_strings: int) -> None:
    """The minimum's ``n_strings`` climb tasks (``run`` needs ``id``, ``seed`` and ``max_attempts``)."""
    write_many(session.connection(), "insert_task", [_task_row(
        run, "climb", f"climb:{minimum_id}:{i}", minimum_id, None, i, task_seed(run.seed, content_key, i),
        PRIORITY_CLIMB) for i in range(n_strings)])


def descend_task_row(run, saddle_id: int, origin_minimum_id: int) -> dict:
    """The descent task of a new saddle (inserted with statements.insert_task)."""
    return _task_row(run, "descend", f"descend:{saddle_id}", origin_minimum_id, saddle_id, None, 0, PRIORITY_DESCEND)


# -- opening minima ------------------------------------------------------------------------------
def next_openable_minimum(session: Session, run) -> tuple[int, int] | None:
    """``(id, content_key)`` of the next minimum to explore under the run's order and stop rules, or None.
    ``run`` is a Run or a row of statements.run_for_open (its id is used: the statement reads the rest from
    the runs row, statements.next_openable)."""
    return _openable_row(send(session.connection(), "next_openable", {"run_id": run.id}))


def _openable_row(pending: Pending) -> tuple[int, int] | None:
    rows = pending.rows()
    return None if not rows else (int(rows[0][0]), int(rows[0][1]))


def lock_run(session: Session, run_id: int):
    """The run's row (statements.run_for_open), locked on PostgreSQL: that serializes opening minima (SQLite:
    BEGIN IMMEDIATE already did). Whoever opens a minimum (:func:`open_minimum`) takes it first, then reads
    the minimum's state."""
    return _run_row(session, send(session.connection(), "run_for_open", {"id": run_id}))


def _run_row(session: Session, pending: Pending):
    """The one row of a sent run_for_open, with its columns as attributes."""
    (row,) = pending.rows()
    return _RunRow(stmts(session).run_columns, row)


class _RunRow:
    """A run_for_open row (from SQLAlchemy or the raw cursor alike) read by column name."""

    def __init__(self, columns: tuple[str, ...], row) -> None:
        self.__dict__.update(zip(columns, row))


def open_minimum(session: Session, run, minimum_id: int, content_key: int) -> int:
    """Open one minimum: mark it exploring, count it as the run's next opened minimum and enqueue its climbs.
    ``run`` (a Run or a run_for_open row) must be locked by the caller. Returns the number of climbs."""
    with one_round_trip(session.connection()):  # three writes that read nothing back
        return _send_open_minimum(session, run, minimum_id, content_key)


def _send_open_minimum(session: Session, run, minimum_id: int, content_key: int) -> int:
    """:func:`open_minimum`'s writes, sent (on PostgreSQL inside the caller's pipeline)."""
    n_strings = int(run.params.get("n_strings", 24))
    sql = stmts(session)
    _run_sql(session, sql.open_minimum, {"b_id": minimum_id, "b_n": n_strings, "b_seq": run.n_opened})
    _run_sql(session, sql.count_opened, {"b_id": run.id})
    enqueue_climbs(session, run, minimum_id, content_key, n_strings)
    return n_strings


def open_next_minimum(session: Session, run_id: int, run=None) -> int | None:
    """Enqueue the climb tasks of the next minimum; returns its id, or None if nothing may be opened (or the
    run is paused). ``run``: the run's row as :func:`lock_run` returned it in this transaction, if it did
    (the lock is held, the row still current: only opening a minimum changes it, and that takes the lock)."""
    run = lock_run(session, run_id) if run is None else run
    row = None if run.state == "paused" else next_openable_minimum(session, run)
    if row is None:
        return None
    open_minimum(session, run, *row)
    return row[0]


# -- claim ---------------------------------------------------------------------------------------
def _send_reap(session: Session, run_id: int) -> Pending:
    return send(session.connection(), "reap", {"b_run_id": run_id})


def _reaped(session: Session, pending: Pending) -> int:
    """Finish a sent reap: the bookkeeping of the tasks it failed; returns how many leases it reaped."""
    rows = pending.rows()
    for task_id, state in rows:
        if state == "failed":
            _on_task_failed(session, session.get(Task, task_id, populate_existing=True))
    return len(rows)


def reap_expired(session: Session, run_id: int) -> int:
    """Put running tasks whose lease expired back to todo (or failed after max_attempts); returns how many."""
    return _reaped(session, _send_reap(session, run_id))


def claim_tasks(session: Session, run_id: int, worker_id: str, lease_s: float, *, limit: int = 1,
                reap: bool = True) -> list[ClaimedTask]:
    """Claim up to ``limit`` tasks of the run in queue order, but no more than a fair share of the queue:
    ``ceil(todo / live workers)``, so one worker's batch never starves the others of a thin queue. When the
    claim empties the queue, the next minima are opened (their climbs enqueued) and shared the same way to
    fill the batch. An empty list when there is nothing to do.

    ``reap=False`` skips re-queueing expired leases while todo tasks remain (a worker reaps every few
    seconds, not on every claim); with an empty queue expired leases are always reaped first.
    A paused run (``runs.state = 'paused'``, set by ``hydra-db serve``'s pause endpoint) hands out nothing.

    Each step is one round trip on PostgreSQL (one pipeline): what the step needs first -- the reap, the run
    lock (taken once the queue runs dry, before a minimum may be opened) or the opening of a minimum -- then
    the claim, which sees its effect (the server runs a pipeline's statements in order), and, the lock held,
    the minimum to open next should the claim leave the queue empty."""
    if limit < 1:
        raise ValueError(f"claim limit must be >= 1, got {limit!r}")
    tasks: list[ClaimedTask] = []
    reap_now, lock_now, opening = reap, False, None
    reaped, run_row = False, None  # run_row: the locked run's row (None: not locked yet)
    while len(tasks) < limit:
        conn = session.connection()
        with one_round_trip(conn):
            reaping = _send_reap(session, run_id) if reap_now else None
            locking = send(conn, "run_for_open", {"id": run_id}) if lock_now else None
            if opening is not None:
                _send_open_minimum(session, run_row, *opening)
            claimed = _send_claim_share(session, run_id, worker_id, lease_s, limit - len(tasks))
            openable = send(conn, "next_openable", {"run_id": run_id}) if lock_now or run_row is not None else None
        if reaping is not None:
            _reaped(session, reaping)
            reaped = True
        if locking is not None:
            run_row = _run_row(session, locking)
        elif opening is not None:
            run_row.n_opened += 1  # (what the opening's count_opened did to the locked row)
        got, want, todo = claimed()
        tasks += got
        reap_now, lock_now, opening = False, False, None
        if got and (todo is None or len(got) < min(want, todo) or want < todo):
            break  # the rest of the queue is the other workers' share (or locked by them)
        # the queue is empty (this claim emptied it, or found nothing): expired leases are reaped and the run
        # locked, then (the queue still empty) the next minimum is opened
        if run_row is None:
            reap_now, lock_now = not reaped, True
            continue
        opening = None if run_row.state == "paused" else _openable_row(openable)
        if opening is None:  # none left, a stop rule holds, or paused
            break
    return sorted(tasks, key=lambda t: (t.priority, t.id))


def _send_claim_share(session: Session, run_id: int, worker_id: str, lease_s: float, limit: int):
    """Send the claim of a fair share of the queue (on PostgreSQL inside the caller's pipeline); returns a
    function that reads its answer, ``(tasks, share, todo)``: at most ``limit`` and at most ``share =
    ceil(todo / live workers)`` tasks, where a live worker has stamped its row within the lease (heartbeats
    come every quarter lease) and ``todo`` counts the queue before the claim. A single task needs no count:
    ``(tasks, 1, None)``. The count and the claim (which counts again, in the statement) need not wait for
    each other."""
    conn, lease_s = session.connection(), float(lease_s)
    params = {"b_run_id": run_id, "worker_id": worker_id, "lease_s": lease_s, "b_limit": int(limit)}
    if limit <= 1:
        claimed = send(conn, "claim", params)
        return lambda: (_claimed(claimed), 1, None)
    load = send(conn, "queue_load", {"run_id": run_id, "since_s": lease_s})
    claimed = send(conn, "claim_shared", {**params, "since_s": lease_s})

    def answer():
        (todo, workers), = load.rows()
        share = max(1, min(limit, -(-int(todo) // max(1, int(workers)))))
        return _claimed(claimed), share, int(todo)
    return answer


def _claimed(pending: Pending) -> list[ClaimedTask]:
    # (RETURNING has no order)
    return sorted((ClaimedTask(*row) for row in pending.rows()), key=lambda t: (t.priority, t.id))


def claim_task(session: Session, run_id: int, worker_id: str, lease_s: float, reap: bool = True) -> ClaimedTask | None:
    """Claim the next task (:func:`claim_tasks` with ``limit=1``), or None."""
    tasks = claim_tasks(session, run_id, worker_id, lease_s, limit=1, reap=reap)
    return tasks[0] if tasks else None


# -- heartbeat, completion, failure, release -----------------------------------------------------
def _fenced(task: ClaimedTask):
    return (Task.id == task.id, Task.state == "running", Task.lease_token == task.lease_token)


def _fence_params(tasks) -> dict:
    return {"ids": [t.id for t in tasks], "pairs": [(t.id, t.lease_token) for t in tasks],
            "tokens": [t.lease_token for t in tasks]}


def heartbeat_many(session: Session, tasks: list[ClaimedTask], lease_s: float) -> set[int]:
    """Extend the leases of ``tasks``; returns the ids whose lease is still ours."""
    if not tasks:
        return set()
    rows = _run_sql(session, stmts(session).heartbeat_many, {**_fence_params(tasks), "lease_s": float(lease_s)})
    return set(rows.scalars().all())


def heartbeat(session: Session, task: ClaimedTask, lease_s: float) -> bool:
    """Extend the lease; False when the lease is no longer ours."""
    return task.id in heartbeat_many(session, [task], lease_s)


def fence_done_many(session: Session, tasks: list[ClaimedTask]) -> set[int]:
    """Mark ``tasks`` done where the fence (id, state='running', our lease token) holds; returns their ids.
    A task left out lost its lease: the caller must write none of its results."""
    return fenced_ids(send_fence_done(session, tasks))


def send_fence_done(session: Session, tasks: list[ClaimedTask]) -> Pending:
    """:func:`fence_done_many` sent (statements.send: on PostgreSQL inside an open pipeline, read later);
    :func:`fenced_ids` reads its answer."""
    return send(session.connection(), "fence_done", _fence_params(tasks)) if tasks else Pending(rows=[])


def fenced_ids(pending: Pending) -> set[int]:
    return {int(row[0]) for row in pending.rows()}


def unfence(session: Session, tasks: list[ClaimedTask]) -> set[int]:
    """Put tasks this worker fenced done in the current transaction back to the queue, unstarted, as
    :func:`release_tasks` does with running ones; returns their ids."""
    if not tasks:
        return set()
    return set(_run_sql(session, stmts(session).unfence, _fence_params(tasks)).scalars().all())


def done_by_claim(session: Session, tasks: list[ClaimedTask]) -> set[int]:
    """Ids of ``tasks`` already marked done under their lease tokens: an earlier attempt of this completion
    committed but its acknowledgement was lost (outage.ride_out retried it). Their results are stored once
    already; the caller writes nothing of them again."""
    if not tasks:
        return set()
    return set(_run_sql(session, stmts(session).done_by_claim, _fence_params(tasks)).scalars().all())


def adopt_orphans(session: Session, run_id: int, worker_id: str, lease_s: float) -> list[ClaimedTask]:
    """The tasks of the run still running under ``worker_id``, their leases extended. Called when a worker
    retries a commit-and-claim after an outage, before it claims: at that point it holds no task, so any it
    owns were claimed by an earlier attempt whose acknowledgement was lost, and are taken back instead of
    waiting out their leases."""
    rows = _run_sql(session, stmts(session).adopt, {"b_run_id": run_id, "b_worker_id": worker_id,
                                                    "lease_s": float(lease_s)}).all()
    return sorted((ClaimedTask(*row) for row in rows), key=lambda t: (t.priority, t.id))


def mark_climbs_finished(session: Session, counts: dict[int, int]) -> None:
    """``counts[minimum_id]`` of the minimum's climb tasks finished (done or failed); the last one makes it
    explored."""
    if counts:
        _run_sql(session, stmts(session).climbs_finished,
                 [{"b_minimum_id": mid, "b_n": n} for mid, n in sorted(counts.items())])


def _on_task_failed(session: Session, task: Task) -> None:
    """Bookkeeping for a task that will not be retried."""
    if task.kind == "climb":
        session.add(StringAttempt(run_id=task.run_id, minimum_id=task.minimum_id, string_index=task.string_index,
                                  seed=task.seed, outcome="task_failed", status="error",
                                  message=(task.last_error or "")[:2000], worker_id=task.worker_id))
        mark_climbs_finished(session, {task.minimum_id: 1})
    elif task.kind == "descend" and task.saddle_id is not None:
        session.execute(update(Saddle).where(Saddle.id == task.saddle_id).values(descent_state="failed")
                        .execution_options(synchronize_session=False))


def fail_task(session: Session, task: ClaimedTask, error: str) -> str | None:
    """Record an exception: back to todo, or failed once max_attempts is used. Returns the new state, or
    None when the lease was already lost (nothing changed)."""
    row = session.execute(
        update(Task).where(*_fenced(task))
        .values(state=case((Task.attempts >= Task.max_attempts, "failed"), else_="todo"),
                last_error=error[:4000], lease_expires_at=None, finished_at=now_expr(session))
        .returning(Task.state)
        .execution_options(synchronize_session=False)
    ).first()
    if row is None:
        return None
    if row[0] == "failed":
        _on_task_failed(session, session.get(Task, task.id, populate_existing=True))
    return row[0]


def release_tasks(session: Session, tasks: list[ClaimedTask]) -> set[int]:
    """Give claimed tasks back unfinished (shutdown); the claims do not count as attempts. Returns the ids
    released (a task whose lease was lost is left alone)."""
    released = set()
    for task in tasks:  # rare (shutdown only): one fenced statement each
        result = session.execute(
            update(Task).where(*_fenced(task))
            .values(state="todo", attempts=Task.attempts - 1, worker_id=None, lease_expires_at=None)
            .execution_options(synchronize_session=False)
        )
        if result.rowcount == 1:
            released.add(task.id)
    return released


# -- workers -------------------------------------------------------------------------------------
def register_worker(session: Session, worker_id: str, run_id: int | None, host: str, pid: int) -> None:
    now = now_expr(session)
    # (ON CONFLICT DO NOTHING: a registration retried after its acknowledgement was lost, store.outage)
    session.execute(stmts(session).insert_worker.values(id=worker_id, run_id=run_id, host=host, pid=pid,
                                                        started_at=now, last_heartbeat=now, state="running",
                                                        tasks_done=0))


def worker_heartbeat(session: Session, worker_id: str, *, done_delta: int = 0, state: str | None = None) -> None:
    if state is None:
        _run_sql(session, stmts(session).worker_beat, {"worker_id": worker_id, "done_delta": int(done_delta)})
        return
    session.execute(update(Worker).where(Worker.id == worker_id)
                    .values(last_heartbeat=now_expr(session), tasks_done=Worker.tasks_done + done_delta, state=state)
                    .execution_options(synchronize_session=False))


def expire_dead_local_workers(session: Session, run_id: int, host: str, is_alive, dry_run: bool = False) -> int:
    """Workers of this host whose process is gone: expire their leases now (the next claim reaps them)
    instead of waiting out the lease. ``is_alive(pid) -> bool``. Returns the number of dead workers
    (``dry_run``: only count them)."""
    rows = session.execute(select(Worker.id, Worker.pid).where(Worker.run_id == run_id, Worker.state == "running",
                                                               Worker.host == host)).all()
    dead = [wid for wid, pid in rows if not is_alive(pid)]
    if dry_run:
        return len(dead)
    for wid in dead:
        session.execute(update(Task).where(Task.worker_id == wid, Task.state == "running")
                        .values(lease_expires_at=now_expr(session) - 1.0).execution_options(synchronize_session=False))
        session.execute(update(Worker).where(Worker.id == wid).values(state="dead")
                        .execution_options(synchronize_session=False))
    return len(dead)


# -- progress ------------------------------------------------------------------------------------
def run_finished(session: Session, run_id: int) -> bool:
    """No task todo or running and no minimum that may still be opened: a stop rule (or an empty queue)
    holds. Both read one snapshot: under PostgreSQL's READ COMMITTED each statement sees the commits made
    since the previous one, so a descent committed in between (its task done, its new minimum stored) or a
    first minimum opened in between looked like a finished run (bench_chaos.py saw it at a run's start)."""
    if _is_pg(session):
        session.execute(text("SET TRANSACTION ISOLATION LEVEL REPEATABLE READ"))  # the transaction's first statement
    busy = session.execute(select(exists().where(Task.run_id == run_id, Task.state.in_(("todo", "running"))))).scalar()
    if busy:
        return False
    run = session.get(Run, run_id, populate_existing=True)
    return next_openable_minimum(session, run) is None


def task_counts(session: Session, run_id: int) -> dict[str, int]:
    rows = session.execute(select(Task.state, func.count()).where(Task.run_id == run_id).group_by(Task.state)).all()
    out = {s: 0 for s in ("todo", "running", "done", "failed")}
    out.update({s: int(n) for s, n in rows})
    return out

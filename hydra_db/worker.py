"""One queue worker: claim tasks, run the engine with no transaction open, commit the results fenced.

``run_worker(db_url, run_id)`` is what ``hydra-db worker`` and each process of ``hydra-db explore`` run. The
loop (docs/queue.md):

1. claim a batch of tasks and read their inputs (one short write transaction, committed at once); the batch
   holds about ``batch_s`` seconds of computation (:class:`BatchSizer`), one task until a task has been timed;
2. compute them one after another with a heartbeat thread extending their leases, each fenced by its lease
   token; a heartbeat that no longer touches a task's row means that lease was lost and its result will be
   abandoned;
3. commit the batch's results in the transaction that claims the next batch: each task is marked done
   ``WHERE id AND state='running' AND lease_token=?``, and a task whose fence fails writes nothing
   (``store.results.complete_tasks``);
4. an exception is recorded (``last_error``) and the task retried until ``max_attempts``, then ``failed``;
5. a database outage is ridden out for up to ``db_retry_s`` (store.outage): a retried commit-and-claim is
   idempotent on the lease tokens and adopts the batch an unacknowledged attempt claimed.

SIGTERM (or SIGINT): the first one lets the current task finish, releases the batch's unstarted tasks and
stops; a second one interrupts the computation, releases the current task too and stops.

In the code: :func:`_claim_loop` runs the rounds, :meth:`_WorkerContext.commit_and_claim` is the completion
(and the claim), :class:`_Heartbeat` the leases, :meth:`_WorkerContext.execute_batch` the computation.

The work itself is an :class:`Executor`. :class:`EngineExecutor` (the default) calls ``hydra_db.engine``;
tests may pass another executor to exercise queue semantics.
"""

from __future__ import annotations

import os
import signal
import socket
import threading
import time
import traceback
import uuid
from dataclasses import dataclass, field, replace
from typing import Callable, Protocol

import numpy as np

from .errors import HydraInputError
from .params import HSMParams
from .store.arrays import from_bytes
from .store.db import Database, open_db
from .store.dedup import StateRecord, prepare_state, unpack_mask
from .store.outage import DEFAULT_DB_RETRY_S, DatabaseUnavailable, RidingDatabase, check_db_retry_s
from .store.queue import (
    ClaimedTask,
    adopt_orphans,
    claim_tasks,
    fail_task,
    heartbeat_many,
    register_worker,
    release_tasks,
    run_finished,
    worker_heartbeat,
)
from .store.results import ClimbRecord, Completed, DescentRecord, Finished, RunInfo, complete_tasks, path_columns
from .store.runs import select_run
from .store.statements import read_together
from .vocabulary import CLIMB_OUTCOMES, AttemptOutcome, Status, TaskKind, WorkerState

DEFAULT_LEASE_S = 120.0
# A lease longer than a week would leave a killed worker's task stuck for that long; it also keeps the
# heartbeat's wait (a quarter lease) far below threading.TIMEOUT_MAX.
MAX_LEASE_S = 7 * 86400.0
# Seconds of computation claimed at once, per backend (``batch_s=None``): a paper24 string took ~12 ms (35-50 ms
# on the fifth session's slower, loaded machine) and a claim plus commit ~1.5 ms on SQLite and ~8 ms on
# PostgreSQL over loopback here, so single tasks spend 10-30 % of the time in the database. Batches of ~0.2 s
# bring SQLite to ~3.5 % and still leave a minimum's 24
# strings to a few batches, so a second worker does not wait for the first one's minimum; a PostgreSQL round
# trip costs several times more (and more again across a network), so its batches are larger
# (benchmarks/bench_store.py). Most of a PostgreSQL batch's cost is per statement (about 20 per batch, each
# with its server-side execution and its psycopg send), not per row, so a lone worker's database share falls
# with the batch: 6.0 / 4.8 / 3.8 % at 0.5 / 1 / 2 s on paper24 under load. Sharing does not depend on it:
# a claim never takes more than ceil(todo / live workers) tasks (queue.claim_tasks), so two workers split a
# minimum's 24 strings 12/12 at any batch of 0.5 s or more; two workers exploring paper24 kept the same
# throughput and balance at 0.5, 1 and 2 s (bench_store --batch-sharing). What a larger batch costs is the
# work a killed worker loses (its uncommitted batch, redone after the lease) and how late its new minima
# reach the queue -- 2 s of computation at most.
DEFAULT_BATCH_S = {"sqlite": 0.2, "postgresql": 2.0}
MAX_BATCH = 64

class WorkerInterrupted(BaseException):
    """Raised in the main thread by a second SIGTERM/SIGINT: abandon the computation and release the task."""


@dataclass
class TaskInput:
    """What a task needs, read before the computation starts."""

    task: ClaimedTask
    x_min: np.ndarray | None = None  # climb: the minimum; descend: the origin minimum
    saddle: np.ndarray | None = None
    unstable_mode: np.ndarray | None = None
    minimum_energy: float | None = None
    minimum_depth: int | None = None
    saddle_energy: float | None = None  # descend
    # climb: the saddles linked to x_min, as (saddle id, coords, energy, rattler mask); the id is a BatchSaddle
    # for one found earlier in the same batch
    known_saddles: list = field(default_factory=list)


class Executor(Protocol):
    def climb(self, inp: TaskInput) -> ClimbRecord: ...

    def descend(self, inp: TaskInput) -> DescentRecord: ...


class EngineExecutor:
    """Runs ``hydra_db.engine.climb`` / ``descend_from_saddle`` and converts results to store records."""

    def __init__(self, potential, params: HSMParams) -> None:
        self.potential = potential
        self.params = params

    def climb(self, inp: TaskInput) -> ClimbRecord:
        from .engine import climb

        known = inp.known_saddles
        r = climb(self.potential, inp.x_min, self.params, int(inp.task.seed),
                  known_saddles=[state for _, *state in known])
        # (converged has no entry: the store decides between new_saddle and duplicate)
        outcome = CLIMB_OUTCOMES.get(r.status, AttemptOutcome.NOT_CONVERGED)
        rec = ClimbRecord(outcome=outcome, status=r.status, message=r.message,
                          n_cuts=r.n_cuts, steps=r.steps, grad_calls=r.grad_calls, wall_s=r.wall_s)
        if r.status == Status.KNOWN_SADDLE:  # committed as a duplicate of that saddle
            rec.known_saddle_id = known[r.known_saddle][0]
        if r.success:
            rec.saddle = StateRecord(coords=r.saddle, energy=r.energy, eigenvalues=r.eigenvalues,
                                     n_negative=r.n_negative, n_zero=r.n_zero, grad_max=r.grad_max,
                                     unstable_mode=r.unstable_mode, ln_prod_eig=r.ln_prod_eig,
                                     unstable_eig=r.unstable_eig)
            rec.path_images, rec.path_energies = r.path, r.path_energies
        return rec

    def descend(self, inp: TaskInput) -> DescentRecord:
        from .engine import descend_from_saddle

        r = descend_from_saddle(self.potential, inp.saddle, inp.x_min, self.params, unstable_mode=inp.unstable_mode)
        rec = DescentRecord(status=r.status, message=r.message)
        if r.success:
            rec.minimum = StateRecord(coords=r.minimum, energy=r.energy, eigenvalues=r.eigenvalues,
                                      n_negative=r.n_negative, n_zero=r.n_zero, grad_max=r.grad_max,
                                      ln_prod_eig=r.ln_prod_eig)
            rec.path_images, rec.path_energies = r.path, r.path_energies
        return rec


@dataclass
class WorkerSummary:
    worker_id: str
    run_id: int
    done: int = 0
    failed_attempts: int = 0  # exceptions recorded (task retried or failed)
    abandoned: int = 0  # results dropped because the lease was lost
    released: int = 0
    climbs: int = 0
    descents: int = 0
    new_minima: int = 0
    new_saddles: int = 0
    busy_s: float = 0.0  # time in executor calls
    db_s: float = 0.0  # time in claim/read/commit transactions
    claim_s: float = 0.0  # of which claiming (with the task's inputs)
    commit_s: float = 0.0  # of which committing results
    stopped_by: str = ""
    db_outages: int = 0  # failed database attempts ridden out (store.outage)
    events: list = field(default_factory=list)


class _Heartbeat(threading.Thread):
    """One thread per worker: every ``interval`` s it extends the leases of the tasks the worker holds (each
    fenced by its token, one statement) and stamps the worker row. A task whose row the beat no longer
    touches is marked lost: its result will be abandoned."""

    def __init__(self, db: Database, lease_s: float, interval: float, worker_id: str) -> None:
        super().__init__(daemon=True, name="hydra-heartbeat")
        self.db, self.lease_s, self.interval, self.worker_id = db, lease_s, interval, worker_id
        self._lock = threading.Lock()
        self._tasks: tuple[ClaimedTask, ...] = ()
        self._lost: set[int] = set()
        self._stop_event = threading.Event()

    def watch(self, tasks) -> None:
        with self._lock:
            self._tasks = tuple(tasks)
            self._lost.clear()

    def lost(self, task: ClaimedTask) -> bool:
        with self._lock:
            return task.id in self._lost

    def run(self) -> None:
        while not self._stop_event.wait(self.interval):
            with self._lock:
                tasks = self._tasks
            try:
                held = self.db.write(_beat, tasks, self.worker_id, self.lease_s)
            except Exception:  # a transient DB failure: try again next beat; the fence protects the commit
                continue
            with self._lock:
                if self._tasks is tasks:
                    self._lost.update(t.id for t in tasks if t.id not in held)

    def stop(self) -> None:
        self._stop_event.set()
        self.join(timeout=30)


def _beat(session, tasks, worker_id: str, lease_s: float) -> set[int]:
    worker_heartbeat(session, worker_id)
    return heartbeat_many(session, list(tasks), lease_s)


@dataclass(frozen=True)
class BatchSaddle:
    """A saddle found by an earlier climb of the same batch and not stored yet: a later climb of the batch
    that stops into it is committed as its duplicate (``results.Finished.same_as``)."""

    index: int  # position of that climb in the batch


def _load_inputs(session, tasks: list[ClaimedTask]) -> list[TaskInput]:
    """The inputs of a claimed batch, one query per kind of input for all its tasks."""
    if not tasks:
        return []
    saddle_ids = sorted({t.saddle_id for t in tasks if t.kind == TaskKind.DESCEND})
    climb_minima = sorted({t.minimum_id for t in tasks if t.kind == TaskKind.CLIMB})
    queries = [("minimum_inputs", {"ids": sorted({t.minimum_id for t in tasks})})]
    queries += [("saddle_inputs", {"ids": saddle_ids})] if saddle_ids else []
    queries += [("known_saddles", {"ids": climb_minima})] if climb_minima else []
    rows = dict(zip([name for name, _ in queries], read_together(session.connection(), queries)))
    minima = {mid: (from_bytes(x), float(e), int(depth)) for mid, x, e, depth in rows["minimum_inputs"]}
    saddles = {sid: (from_bytes(x), from_bytes(mode), float(e)) for sid, x, mode, e in rows.get("saddle_inputs", [])}
    known: dict[int, list] = {mid: [] for mid in climb_minima}
    for mid, sid, coords, energy, rattlers, n_particles in rows.get("known_saddles", []):
        known[mid].append((sid, from_bytes(coords), float(energy), unpack_mask(rattlers, n_particles)))
    out = []
    for task in tasks:
        inp = TaskInput(task=task)
        inp.x_min, inp.minimum_energy, inp.minimum_depth = minima[task.minimum_id]
        if task.kind == TaskKind.DESCEND:
            inp.saddle, inp.unstable_mode, inp.saddle_energy = saddles[task.saddle_id]
        else:
            inp.known_saddles = list(known[task.minimum_id])  # a copy: the batch appends its own saddles
        out.append(inp)
    return out


def _commit_and_claim(session, potential, params: HSMParams, info: RunInfo, worker_id: str, finished: list[Finished],
                      release: list[ClaimedTask], limit: int, lease_s: float, reap: bool, timings: dict,
                      retried: bool = False):
    """One transaction: commit the finished tasks, release the unstarted ones, and claim (``limit`` > 0) the
    next batch with its inputs. Returns ``(completed, released ids, inputs)``. ``retried``: an earlier
    attempt failed in an outage and may have committed unacknowledged; the completion is idempotent
    (results.Completed.already_done) and the tasks that attempt claimed are adopted into this batch."""
    t0 = time.perf_counter()
    completed = complete_tasks(session, potential, finished, worker_id=worker_id, run=info, tol_min=params.tol_min,
                               tol_sad=params.tol_sad) if finished else []
    released = release_tasks(session, release) if release else set()
    t1 = time.perf_counter()
    inputs = _claim_batch(session, info.id, worker_id, lease_s, limit, reap, adopt=retried) if limit > 0 else []
    timings["commit"], timings["claim"] = t1 - t0, time.perf_counter() - t1
    return completed, released, inputs


def check_lease_s(lease_s: float) -> None:
    """A lease is a finite number of seconds in (0, MAX_LEASE_S]."""
    if isinstance(lease_s, bool) or not isinstance(lease_s, (int, float)) or not (0 < lease_s <= MAX_LEASE_S):
        raise HydraInputError(f"--lease must be more than 0 and at most {MAX_LEASE_S:g} seconds (a week), "
                              f"got {lease_s!r}")


def max_batch_s(lease_s: float) -> float:
    """The largest batch a lease allows, given or default: a quarter of it, so a batch fits well inside."""
    return lease_s / 4


def check_batch_s(batch_s: float | None, lease_s: float) -> None:
    """A valid lease (:func:`check_lease_s`), and a batch that fits well inside it: 0 <= batch_s <=
    :func:`max_batch_s`; None: the default."""
    check_lease_s(lease_s)
    if batch_s is not None and not (0 <= batch_s <= max_batch_s(lease_s)):
        raise HydraInputError(f"--batch-seconds must be between 0 and a quarter of the lease "
                              f"({max_batch_s(lease_s):g} s), got {batch_s!r}")


def default_batch_s(backend: str, lease_s: float) -> float:
    """The batch a worker claims when none is given: the backend's DEFAULT_BATCH_S, but never more than
    :func:`max_batch_s`."""
    return min(DEFAULT_BATCH_S[backend], max_batch_s(lease_s))


class BatchSizer:
    """How many tasks to claim at once: enough that a batch holds about ``batch_s`` seconds of computation
    (so the per-transaction cost is shared), never more than ``max_batch``. The task time is a running mean;
    until one task has been timed, batches hold one task. Long tasks (>= batch_s) are claimed one by one."""

    def __init__(self, batch_s: float, max_batch: int) -> None:
        self.batch_s, self.max_batch = batch_s, max_batch
        self.mean_s: float | None = None

    def observe(self, task_s: float) -> None:
        self.mean_s = task_s if self.mean_s is None else 0.8 * self.mean_s + 0.2 * task_s

    def size(self) -> int:
        if self.mean_s is None or self.batch_s <= 0:
            return 1
        return max(1, min(self.max_batch, int(self.batch_s / max(self.mean_s, 1e-6))))


class _Signals:
    """SIGTERM/SIGINT: first -> stop after this task; second -> interrupt now (main thread only)."""

    def __init__(self) -> None:
        self.count = 0
        self.previous = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                self.previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame):
        self.count += 1
        if self.count >= 2:
            raise WorkerInterrupted(signal.Signals(signum).name)

    def __exit__(self, *exc):
        for sig, handler in self.previous.items():
            signal.signal(sig, handler)
        return False


def run_worker(db_url: str, run_id: int | None = None, *, lease_s: float = DEFAULT_LEASE_S,
               heartbeat_s: float | None = None, poll_s: float = 0.5, exit_when_done: bool = True,
               max_tasks: int | None = None, idle_timeout_s: float | None = None,
               executor_factory: Callable[[object, HSMParams], Executor] | None = None,
               stop: Callable[[], bool] | None = None, batch_s: float | None = None,
               max_batch: int = MAX_BATCH, db_retry_s: float = DEFAULT_DB_RETRY_S) -> WorkerSummary:
    """Work on one run until it is finished (a stop rule holds and nothing is in flight), ``max_tasks`` tasks
    are done, ``stop()`` returns True, or a signal arrives. Returns counters of what this worker did.

    Short tasks are claimed in batches of about ``batch_s`` seconds of computation (at most ``max_batch``
    tasks; :class:`BatchSizer`); each batch's results are committed in the same transaction that claims the
    next batch. ``batch_s=0`` claims one task at a time; None takes the backend's default (DEFAULT_BATCH_S).

    A database outage (store.outage) is ridden out for up to ``db_retry_s`` seconds, then the worker stops
    with DatabaseUnavailable; its leases expire and other workers redo its tasks.

    The pieces: :func:`_start_worker` (the run, the executor, the worker's row), :class:`_Heartbeat` (the
    leases), :func:`_claim_loop` (claim, execute, complete), :func:`_sign_off` (the worker's row, stopped)."""
    from .blas import one_blas_thread

    one_blas_thread()  # a worker shares its machine with other workers (hydra_db.blas)
    check_batch_s(batch_s, lease_s)
    check_db_retry_s(db_retry_s)
    if int(max_batch) != max_batch or max_batch < 1:
        raise HydraInputError(f"max_batch must be an integer >= 1, got {max_batch!r}")
    raw_db = open_db(db_url, create=False, write=True)
    db = RidingDatabase(raw_db, db_retry_s)
    try:
        ctx = _start_worker(db, run_id, executor_factory, lease_s, batch_s, int(max_batch))
        interval = heartbeat_s if heartbeat_s is not None else max(0.05, lease_s / 4.0)
        beat = _Heartbeat(raw_db, lease_s, interval, ctx.worker_id)  # a failed beat is simply skipped
        beat.start()
        rules = _StopRules(stop, max_tasks, exit_when_done, idle_timeout_s, poll_s)
        with _Signals() as signals:
            try:
                _claim_loop(ctx, beat, signals, rules)
            except WorkerInterrupted:
                ctx.summary.stopped_by = "signal"
            finally:
                beat.stop()
        ctx.summary.db_outages = db.outages
        _sign_off(raw_db, ctx.summary)
        return ctx.summary
    finally:
        raw_db.dispose()


def _start_worker(db: RidingDatabase, run_id: int | None, executor_factory, lease_s: float, batch_s: float | None,
                  max_batch: int) -> "_WorkerContext":
    """Read the run (``run_id``, None: the only one), build its potential and executor, register the worker."""
    from .systems import system_from_spec

    if batch_s is None:
        batch_s = default_batch_s("sqlite" if db.is_sqlite else "postgresql", lease_s)
    run = db.read(select_run, run_id)
    if run is None:
        raise HydraInputError("--db: the database has no run yet; start one with `hydra-db explore`")
    system = system_from_spec(run.system_spec)
    params = HSMParams.from_dict(run.params)
    potential = system.potential
    executor = (executor_factory or EngineExecutor)(potential, params)
    worker_id = f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    db.write(register_worker, worker_id, run.id, socket.gethostname(), os.getpid())
    return _WorkerContext(db, executor, potential, params, RunInfo.of(run), worker_id, lease_s,
                          WorkerSummary(worker_id=worker_id, run_id=run.id), BatchSizer(batch_s, max_batch))


def _sign_off(raw_db: Database, summary: WorkerSummary) -> None:
    """Mark the worker's row stopped, with its count of tasks done."""
    try:
        raw_db.write(worker_heartbeat, summary.worker_id, state=WorkerState.STOPPED, done_delta=summary.done)
    except Exception:  # best effort (the database may be gone): the row only informs `status`
        pass


@dataclass(frozen=True)
class _StopRules:
    """When a worker stops, besides a signal (run_worker's options)."""

    stop: Callable[[], bool] | None  # asked before every claim and every task
    max_tasks: int | None  # tasks done (or computed and waiting for their commit)
    exit_when_done: bool  # stop when the run is finished
    idle_timeout_s: float | None  # stop after this long without a task
    poll_s: float  # the longest wait between claims when there is no task

    def requested(self) -> bool:
        return self.stop is not None and self.stop()


class _IdleWait:
    """The wait between claims that found no task: from 20 ms doubling to ``poll_s``, since new work (a
    descent's minimum) usually comes soon; over once ``timeout_s`` has passed without a task."""

    def __init__(self, poll_s: float, timeout_s: float | None) -> None:
        self.poll_s, self.timeout_s = poll_s, timeout_s
        self.reset()

    def reset(self) -> None:
        self.since: float | None = None
        self.polls = 0

    def wait(self) -> bool:
        """Sleep before the next claim; False (without sleeping) when the idle timeout has passed."""
        self.since = self.since or time.monotonic()
        if self.timeout_s is not None and time.monotonic() - self.since > self.timeout_s:
            return False
        time.sleep(min(self.poll_s, 0.02 * 2**self.polls))
        self.polls += 1
        return True


def _stop_reason(ctx: "_WorkerContext", signals: "_Signals", rules: _StopRules, n_computed: int) -> str:
    """Why the worker stops claiming now ("" when it goes on); ``n_computed`` tasks wait for their commit."""
    if signals.count:
        return "signal"
    if rules.requested():
        return "stop"
    if rules.max_tasks is not None and ctx.summary.done + n_computed >= rules.max_tasks:
        return "max_tasks"
    return ""


def _claim_loop(ctx: "_WorkerContext", beat: _Heartbeat, signals: "_Signals", rules: _StopRules) -> None:
    """Round after round: commit the last batch's results and claim the next batch in one transaction (the
    completion), hand its leases to the heartbeat, execute it. Returns with ``summary.stopped_by`` set, after
    committing what was computed."""
    summary = ctx.summary
    idle = _IdleWait(rules.poll_s, rules.idle_timeout_s)
    # re-queue expired leases every few seconds (a local timer for scheduling only; leases use the DB clock)
    last_reap, reap_every = -1e9, min(5.0, ctx.lease_s / 4.0)
    finished: list[Finished] = []  # computed, waiting to be committed with the next claim
    while True:
        summary.stopped_by = _stop_reason(ctx, signals, rules, len(finished))
        limit = 0 if summary.stopped_by else ctx.sizer.size()
        if rules.max_tasks is not None:
            limit = min(limit, rules.max_tasks - summary.done - len(finished))
        t0 = time.perf_counter()
        reap = t0 - last_reap > reap_every
        inputs = ctx.commit_and_claim(finished, [], limit, reap)
        finished = []
        beat.watch([inp.task for inp in inputs])
        if reap and limit > 0:
            last_reap = t0
        if summary.stopped_by:
            return
        if not inputs:
            if rules.exit_when_done and ctx.db.read(run_finished, ctx.info.id):
                summary.stopped_by = "finished"
                return
            if not idle.wait():
                summary.stopped_by = "idle"
                return
            continue
        idle.reset()
        finished = ctx.execute_batch(inputs, beat, lambda: signals.count > 0 or rules.requested())


@dataclass
class _WorkerContext:
    """What one worker's batches share: the database, the executor and the run's constants."""

    db: RidingDatabase
    executor: Executor
    potential: object
    params: HSMParams
    info: RunInfo
    worker_id: str
    lease_s: float
    summary: WorkerSummary
    sizer: BatchSizer

    def commit_and_claim(self, finished: list[Finished], release: list[ClaimedTask], limit: int,
                         reap: bool) -> list[TaskInput]:
        """Commit ``finished``, release ``release`` and claim up to ``limit`` tasks, in one transaction when
        all goes well; an outage is ridden out (RidingDatabase.write_retried). A batch whose commit fails for
        another reason than a lost lease is committed again one task at a time (:meth:`_commit_one_by_one`)."""
        summary, timings = self.summary, {}
        t0 = time.perf_counter()
        try:
            completed, released, inputs = self.db.write_retried(
                _commit_and_claim, self.potential, self.params, self.info, self.worker_id, finished, release, limit,
                self.lease_s, reap, timings)
            summary.commit_s += timings.get("commit", 0.0)
            summary.claim_s += timings.get("claim", 0.0)
        except DatabaseUnavailable:
            raise
        except Exception:
            if not finished and not release:
                raise  # the claim itself failed: the database is unusable
            completed, released = self._commit_one_by_one(finished), set()
            if release:
                released = self.db.write(lambda s: release_tasks(s, release))
            inputs = self.db.write(_claim_batch, self.info.id, self.worker_id, self.lease_s, limit, reap) \
                if limit > 0 else []
        summary.db_s += time.perf_counter() - t0
        summary.released += len(released)
        for c in completed:
            if c.released:
                summary.released += 1
            elif not c.committed:
                summary.abandoned += 1
                summary.events.append(("lease_lost_commit", c.task.id))
            else:
                summary.done += 1
                if c.task.kind == TaskKind.CLIMB:
                    summary.climbs += 1
                    summary.new_saddles += c.outcome == AttemptOutcome.NEW_SADDLE
                else:
                    summary.descents += 1
                    summary.new_minima += bool(c.is_new)
        return inputs

    def _commit_one_by_one(self, finished: list[Finished]) -> list[Completed]:
        """Commit a batch whose joint commit failed, task by task; a task whose commit still fails is recorded as
        a failed attempt. A climb that stopped into the saddle of an earlier item (``same_as``) becomes a
        duplicate of that saddle once it is stored, and goes back to the queue when it is not."""
        out: list[Completed] = []
        by_index: dict[int, Completed] = {}
        for j, item in enumerate(finished):
            if item.same_as is not None:
                parent = by_index.get(item.same_as)
                if parent is None or parent.state_id is None:  # its saddle was not stored: recompute it later
                    ids = self.db.write(release_tasks, [item.task])
                    out.append(Completed(task=item.task, committed=False, released=item.task.id in ids))
                    continue
                item = replace(item, record=replace(item.record, known_saddle_id=parent.state_id), same_as=None)
            try:
                (c,), _, _ = self.db.write(_commit_and_claim, self.potential, self.params, self.info, self.worker_id,
                                           [item], [], 0, self.lease_s, False, {})
            except DatabaseUnavailable:
                raise
            except Exception:
                self.summary.failed_attempts += 1
                self.db.write(fail_task, item.task, traceback.format_exc())
                continue
            by_index[j] = c
            out.append(c)
        return out

    def execute_batch(self, inputs: list[TaskInput], beat: _Heartbeat, stopping: Callable[[], bool]) -> list[Finished]:
        """Run the batch's tasks in order; returns what is ready to commit. A stop request releases the tasks
        not started yet; a second signal (WorkerInterrupted) releases the current one too, after committing
        those already finished."""
        finished: list[Finished] = []
        for j, inp in enumerate(inputs):
            if stopping():
                self.commit_and_claim(finished, [i.task for i in inputs[j:]], 0, False)
                return []
            try:
                item = self._execute(inp)
            except WorkerInterrupted:
                self.commit_and_claim(finished, [i.task for i in inputs[j:]], 0, False)
                raise
            if item is None:  # the executor raised: recorded as a failed attempt
                continue
            if beat.lost(inp.task):
                self.summary.abandoned += 1
                self.summary.events.append(("lease_lost_heartbeat", inp.task.id))
                continue
            finished.append(item)
            saddle = item.record.saddle if inp.task.kind == TaskKind.CLIMB else None
            if saddle is not None:  # later climbs of the batch from the same minimum may stop into it
                local = (BatchSaddle(len(finished) - 1), saddle.coords, saddle.energy, saddle.rattlers)
                for later in inputs[j + 1:]:
                    if later.task.kind == TaskKind.CLIMB and later.task.minimum_id == inp.task.minimum_id:
                        later.known_saddles.append(local)
        return finished

    def _execute(self, inp: TaskInput) -> Finished | None:
        """Run one task and prepare its result for the commit; None when the executor raised (recorded)."""
        task, potential, summary = inp.task, self.potential, self.summary
        t1 = time.perf_counter()
        try:
            try:
                record = self.executor.climb(inp) if task.kind == TaskKind.CLIMB else self.executor.descend(inp)
                # the numerical part of storing (wrapping, rattlers, contact hash, bytes) stays outside the lock
                if task.kind == TaskKind.CLIMB and record.saddle is not None:
                    record.saddle = prepare_state(potential, record.saddle)
                elif task.kind == TaskKind.DESCEND and record.minimum is not None:
                    record.minimum = prepare_state(potential, record.minimum)
                path = path_columns(potential, record.path_images, record.path_energies,
                                    reverse=task.kind == TaskKind.DESCEND)
            finally:
                dt = time.perf_counter() - t1
                summary.busy_s += dt
                self.sizer.observe(dt)
        except WorkerInterrupted:
            raise
        except Exception:
            summary.failed_attempts += 1
            self.db.write(fail_task, task, traceback.format_exc())
            return None
        same_as = None
        if task.kind == TaskKind.CLIMB and isinstance(record.known_saddle_id, BatchSaddle):
            same_as, record.known_saddle_id = record.known_saddle_id.index, None
        return Finished(task, record, path, minimum_energy=inp.minimum_energy, saddle_energy=inp.saddle_energy,
                        same_as=same_as, origin_depth=inp.minimum_depth)


def _claim_batch(session, run_id: int, worker_id: str, lease_s: float, limit: int, reap: bool,
                 adopt: bool = False) -> list[TaskInput]:
    """Claim up to ``limit`` tasks (queue.claim_tasks) and read their inputs, in the caller's transaction.
    ``adopt``: first take back the tasks still running under this worker (queue.adopt_orphans: claimed by an
    attempt whose acknowledgement was lost); they count towards ``limit``."""
    tasks = adopt_orphans(session, run_id, worker_id, lease_s) if adopt else []
    if len(tasks) < limit:
        tasks += claim_tasks(session, run_id, worker_id, lease_s, limit=limit - len(tasks), reap=reap)
    return _load_inputs(session, tasks)

"""One queue worker: claim a task, run the engine with no transaction open, commit the result fenced.

``run_worker(db_url, run_id)`` is what ``hydra-db worker`` and each process of ``hydra-db explore`` run. The
loop (RELIABILITY.md):

1. claim (one short write transaction, committed at once);
2. read the task's inputs (one short read);
3. compute with a heartbeat thread extending the lease, fenced by the lease token; a heartbeat that touches
   no row means the lease was lost and the result will be abandoned;
4. commit everything in one transaction whose first statement marks the task done ``WHERE id AND
   state='running' AND lease_token=?`` (exactly one row, else nothing is written);
5. an exception is recorded (``last_error``) and the task retried until ``max_attempts``, then ``failed``.

SIGTERM (or SIGINT): the first one lets the current task finish and then stops; a second one interrupts
the computation, releases the task back to the queue and stops.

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
from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np

from .errors import HydraInputError
from .params import HSMParams
from .store.arrays import from_bytes
from .store.db import Database, open_db
from .store.dedup import StateRecord, prepare_state, unpack_mask
from .store.queue import (
    ClaimedTask,
    LeaseLost,
    claim_task,
    fail_task,
    heartbeat,
    register_worker,
    release_task,
    run_finished,
    worker_heartbeat,
)
from .store.results import ClimbRecord, DescentRecord, RunInfo, complete_climb, complete_descend, path_columns
from .store.runs import select_run
from .store.statements import stmts

DEFAULT_LEASE_S = 120.0

# Engine status -> string-attempt outcome (models.ATTEMPT_OUTCOMES); `converged` becomes new_saddle or
# duplicate once the store has checked uniqueness.
_CLIMB_OUTCOMES = {
    "not_converged": "not_converged", "index_not_one": "index_not_one", "runaway": "runaway",
    "not_linked": "not_linked", "left_basin": "left_basin", "collapsed": "collapsed",
    "known_saddle": "duplicate",  # stopped early into a stored saddle (ClimbRecord.known_saddle_id)
}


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
    # climb: the stored saddles linked to x_min, as (saddle id, coords, energy, rattler mask)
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
        from .engine import Status, climb

        known = inp.known_saddles
        r = climb(self.potential, inp.x_min, self.params, int(inp.task.seed),
                  known_saddles=[state for _, *state in known])
        rec = ClimbRecord(outcome=_CLIMB_OUTCOMES.get(r.status, "not_converged"), status=r.status, message=r.message,
                          n_cuts=r.n_cuts, steps=r.steps, grad_calls=r.grad_calls, wall_s=r.wall_s)
        if r.status == Status.KNOWN_SADDLE:  # complete_climb records it as a duplicate of that saddle
            rec.known_saddle_id = int(known[r.known_saddle][0])
        if r.success:
            rec.saddle = StateRecord(coords=r.saddle, energy=r.energy, eigenvalues=r.eigenvalues,
                                     n_negative=r.n_negative, n_zero=r.n_zero, grad_max=r.grad_max,
                                     unstable_mode=r.unstable_mode)
            rec.path_images, rec.path_energies = r.path, r.path_energies
        return rec

    def descend(self, inp: TaskInput) -> DescentRecord:
        from .engine import descend_from_saddle

        r = descend_from_saddle(self.potential, inp.saddle, inp.x_min, self.params, unstable_mode=inp.unstable_mode)
        rec = DescentRecord(status=r.status, message=r.message)
        if r.success:
            rec.minimum = StateRecord(coords=r.minimum, energy=r.energy, eigenvalues=r.eigenvalues,
                                      n_negative=r.n_negative, n_zero=r.n_zero, grad_max=r.grad_max)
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
    events: list = field(default_factory=list)


class _Heartbeat(threading.Thread):
    """One thread per worker: every ``interval`` s it extends the lease of the current task (fenced by its
    token) and stamps the worker row. A beat that touches no task row marks that task's lease lost."""

    def __init__(self, db: Database, lease_s: float, interval: float, worker_id: str) -> None:
        super().__init__(daemon=True, name="hydra-heartbeat")
        self.db, self.lease_s, self.interval, self.worker_id = db, lease_s, interval, worker_id
        self._lock = threading.Lock()
        self._task: ClaimedTask | None = None
        self._lost: set[int] = set()
        self._stop_event = threading.Event()

    def watch(self, task: ClaimedTask | None) -> None:
        with self._lock:
            self._task = task
            self._lost.clear()

    def lost(self, task: ClaimedTask) -> bool:
        with self._lock:
            return task.id in self._lost

    def run(self) -> None:
        while not self._stop_event.wait(self.interval):
            with self._lock:
                task = self._task
            try:
                ok = self.db.write(_beat, task, self.worker_id, self.lease_s)
            except Exception:  # a transient DB failure: try again next beat; the fence protects the commit
                continue
            if task is not None and not ok:
                with self._lock:
                    if self._task is task:
                        self._lost.add(task.id)

    def stop(self) -> None:
        self._stop_event.set()
        self.join(timeout=30)


def _beat(session, task: ClaimedTask | None, worker_id: str, lease_s: float) -> bool:
    worker_heartbeat(session, worker_id)
    return True if task is None else heartbeat(session, task, lease_s)


def _claim_and_load(session, run_id: int, worker_id: str, lease_s: float, reap: bool = True) -> TaskInput | None:
    """Claim the next task and read its inputs in the same (short) transaction."""
    task = claim_task(session, run_id, worker_id, lease_s, reap=reap)
    if task is None:
        return None
    inp = TaskInput(task=task)
    sql, conn = stmts(session), session.connection()
    x_min, inp.minimum_energy = conn.execute(sql.minimum_input, {"id": task.minimum_id}).one()
    inp.x_min = from_bytes(x_min)
    if task.kind == "descend":
        coords, mode = conn.execute(sql.saddle_input, {"id": task.saddle_id}).one()
        inp.saddle, inp.unstable_mode = from_bytes(coords), from_bytes(mode)
    else:
        inp.known_saddles = [(sid, from_bytes(coords), float(energy), unpack_mask(rattlers, n_particles))
                             for sid, coords, energy, rattlers, n_particles
                             in conn.execute(sql.known_saddles, {"id": task.minimum_id})]
    return inp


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
               stop: Callable[[], bool] | None = None) -> WorkerSummary:
    """Work on one run until it is finished (a stop rule holds and nothing is in flight), ``max_tasks`` tasks
    are done, ``stop()`` returns True, or a signal arrives. Returns counters of what this worker did."""
    from .systems import system_from_spec

    if not (lease_s > 0):
        raise HydraInputError(f"--lease must be > 0 seconds, got {lease_s!r}")
    db = open_db(db_url, create=False, write=True)
    try:
        run = db.read(select_run, run_id)
        if run is None:
            raise HydraInputError("--db: the database has no run yet; start one with `hydra-db explore`")
        system = system_from_spec(run.system_spec)
        params = HSMParams.from_dict(run.params)
        potential = system.potential
        executor = (executor_factory or EngineExecutor)(potential, params)
        worker_id = f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        db.write(register_worker, worker_id, run.id, socket.gethostname(), os.getpid())
        summary = WorkerSummary(worker_id=worker_id, run_id=run.id)
        info = RunInfo.of(run)
        interval = heartbeat_s if heartbeat_s is not None else max(0.05, lease_s / 4.0)
        beat = _Heartbeat(db, lease_s, interval, worker_id)
        beat.start()
        idle_since, idle_polls = None, 0
        # re-queue expired leases every few seconds (a local timer for scheduling only; leases use the DB clock)
        last_reap, reap_every = -1e9, min(5.0, lease_s / 4.0)
        with _Signals() as signals:
            try:
                while True:
                    if signals.count:
                        summary.stopped_by = "signal"
                        break
                    if stop is not None and stop():
                        summary.stopped_by = "stop"
                        break
                    if max_tasks is not None and summary.done >= max_tasks:
                        summary.stopped_by = "max_tasks"
                        break
                    t0 = time.perf_counter()
                    reap = t0 - last_reap > reap_every
                    inp = db.write(_claim_and_load, run.id, worker_id, lease_s, reap)
                    if reap:
                        last_reap = t0
                    summary.claim_s += time.perf_counter() - t0
                    summary.db_s += time.perf_counter() - t0
                    if inp is None:
                        if exit_when_done and db.read(run_finished, run.id):
                            summary.stopped_by = "finished"
                            break
                        idle_since = idle_since or time.monotonic()
                        if idle_timeout_s is not None and time.monotonic() - idle_since > idle_timeout_s:
                            summary.stopped_by = "idle"
                            break
                        # back off from 20 ms to poll_s: new work (a descent's minimum) usually comes soon
                        time.sleep(min(poll_s, 0.02 * 2**idle_polls))
                        idle_polls += 1
                        continue
                    idle_since, idle_polls = None, 0
                    beat.watch(inp.task)
                    try:
                        _work_one(db, executor, potential, params, info, inp, beat, worker_id, summary)
                    finally:
                        beat.watch(None)
            except WorkerInterrupted:
                summary.stopped_by = "signal"
            finally:
                beat.stop()
        try:
            db.write(worker_heartbeat, worker_id, state="stopped", done_delta=summary.done)
        except Exception:
            pass
        return summary
    finally:
        db.dispose()


def _work_one(db: Database, executor: Executor, potential, params: HSMParams, info: RunInfo, inp: TaskInput,
              beat: _Heartbeat, worker_id: str, summary: WorkerSummary) -> None:
    task = inp.task
    t1 = time.perf_counter()
    try:
        try:
            record = executor.climb(inp) if task.kind == "climb" else executor.descend(inp)
            # the numerical part of storing (wrapping, rattlers, contact hash, bytes) stays outside the lock
            state = record.saddle if task.kind == "climb" else record.minimum
            if state is not None:
                state = prepare_state(potential, state)
            path = path_columns(potential, record.path_images, record.path_energies, reverse=task.kind == "descend")
        finally:
            summary.busy_s += time.perf_counter() - t1
    except WorkerInterrupted:
        if db.write(release_task, task):
            summary.released += 1
        raise
    except Exception:
        summary.failed_attempts += 1
        db.write(fail_task, task, traceback.format_exc())
        return
    if beat.lost(task):
        summary.abandoned += 1
        summary.events.append(("lease_lost_heartbeat", task.id))
        return
    t2 = time.perf_counter()
    try:
        if task.kind == "climb":
            record.saddle = state
            outcome, _ = db.write(complete_climb, potential, task, record, worker_id=worker_id, tol_sad=params.tol_sad,
                                  run=info, minimum_energy=inp.minimum_energy, path=path)
            summary.climbs += 1
            summary.new_saddles += outcome == "new_saddle"
        else:
            record.minimum = state
            _, is_new = db.write(complete_descend, potential, task, record, tol_min=params.tol_min, run=info, path=path)
            summary.descents += 1
            summary.new_minima += bool(is_new)
        summary.done += 1
    except LeaseLost:
        summary.abandoned += 1
        summary.events.append(("lease_lost_commit", task.id))
    except Exception:
        # storing the result failed (not a lost lease): count it as a failed attempt of the task
        summary.failed_attempts += 1
        db.write(fail_task, task, traceback.format_exc())
    finally:
        summary.commit_s += time.perf_counter() - t2
        summary.db_s += time.perf_counter() - t2

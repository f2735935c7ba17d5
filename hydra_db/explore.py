"""Persistent exploration: seed a run, run K local workers until a stop rule holds, resume after any kill.

    from hydra_db.explore import explore
    from hydra_db.systems import get_system
    result = explore("sqlite:///hydra.db", get_system("paper2d"), HSMParams(), workers=2, max_energy=1.0)

The run's first minimum is the descent of the system's start configuration. Work items are climb tasks (one
per minimum and string index) and descend tasks (one per new saddle) in the database queue
(``hydra_db.store.queue``); minima are opened for exploration in the run's order (``bfs``: the paper's
breadth-first list, by depth then discovery; ``energy``: lowest first) while the stop rules allow
(``max_minima`` opened, ``max_energy``, ``max_depth``). The run is finished when no task is queued or
running and no minimum may be opened. Running ``explore`` again on the same database resumes: expired
leases are re-queued and tasks of dead local workers are released at once.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import socket
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Callable

from .errors import HydraInputError
from .params import HSMParams
from .progress import progress_bar
from .store.db import Database, open_db
from .store.dedup import StateRecord, energy_window
from .store.outage import DEFAULT_DB_RETRY_S, RidingDatabase, check_db_retry_s
from .store.queue import expire_dead_local_workers, run_finished
from .store.status import run_status
from .store.runs import KEEP, check_compatible, create_run, lock_run_creation, select_run, update_stop_rules
from .worker import DEFAULT_LEASE_S, WorkerSummary, check_batch_s, run_worker


@dataclass
class ExploreResult:
    run_id: int
    finished: bool  # a stop rule holds and nothing is in flight
    status: dict[str, Any]  # store.status.StatusOut as JSON (what `hydra-db status --json` prints)
    wall_s: float
    workers: int
    summaries: list[WorkerSummary] = field(default_factory=list)

    @property
    def n_minima(self) -> int:
        return self.status["minima"]["total"]

    @property
    def n_saddles(self) -> int:
        return self.status["saddles"]


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _release_dead_workers(db: Database, run_id: int, host: str) -> None:
    """Release the leases of this host's dead workers (a read first, so a healthy run takes no write lock);
    on SQLite also checkpoint the WAL here, off the workers' commit path."""
    if db.read(expire_dead_local_workers, run_id, host, _pid_alive, dry_run=True):
        db.write(expire_dead_local_workers, run_id, host, _pid_alive)
    if db.is_sqlite:
        db.checkpoint()


def first_minimum(system, params: HSMParams) -> StateRecord:
    """Descend the system's start configuration to the run's first minimum."""
    from .engine import descend

    r = descend(system.potential, system.start, params)
    if not r.success:
        raise HydraInputError(f"--system: the start configuration does not descend to a minimum ({r.status}: {r.message})")
    ver = r.verification
    return StateRecord(coords=r.x, energy=r.energy, grad_max=r.grad_max,
                       eigenvalues=None if ver is None else ver.eigenvalues[:6].copy(),
                       n_negative=None if ver is None else ver.n_negative, n_zero=None if ver is None else ver.n_zero,
                       ln_prod_eig=None if ver is None else ver.ln_prod_eig)


def prepare_run(db: Database, system, params: HSMParams, *, run_id: int | None = None, seed: int | None = None,
                order: Any = KEEP, max_minima: Any = KEEP, max_energy: Any = KEEP, max_depth: Any = KEEP,
                max_attempts: int = 3) -> int:
    """Open the run (checking system, parameters and seed) or create it with its first minimum; stop rules
    given here replace the stored ones. Returns the run id."""
    params.validate()
    stop = dict(order=order, max_minima=max_minima, max_energy=max_energy, max_depth=max_depth)
    existing = db.read(select_run, run_id)
    if existing is None:
        first = first_minimum(system, params)  # numerical work before any transaction
        pot = system.potential
        w_min = energy_window(pot, first.coords, first.energy, params.tol_min)
        w_sad = energy_window(pot, first.coords, first.energy, params.tol_sad)
        new_rules = {k: (None if v is KEEP else v) for k, v in stop.items()}
        new_rules["order"] = new_rules["order"] or "bfs"

        def create(session):
            lock_run_creation(session)
            again = select_run(session, None)  # another explore may have created it meanwhile
            if again is not None:
                check_compatible(again, system, params, seed)
                return again.id
            return create_run(session, system=system, params=params, seed=0 if seed is None else seed, first=first,
                              energy_window_min=w_min, energy_window_sad=w_sad, max_attempts=max_attempts, **new_rules)

        return db.write(create)
    check_compatible(existing, system, params, seed)
    db.write(lambda s: update_stop_rules(s, existing.id, state="running", **stop))
    return existing.id


def _worker_main(db_url: str, run_id: int, lease_s: float, batch_s: float, factory, out, db_retry_s: float) -> None:
    try:
        summary = run_worker(db_url, run_id, lease_s=lease_s, batch_s=batch_s, executor_factory=factory,
                             db_retry_s=db_retry_s)
        out.put(summary)
    except KeyboardInterrupt:
        pass


def _show_progress(bar, st, cap: int | None) -> None:
    """The bar counts explored minima (a run's StatusOut) against the run's max_minima (no end without one)."""
    m, t = st.minima, st.tasks
    bar.total = cap
    bar.n = m.explored
    bar.set_postfix_str(f"{m.total} found, {st.saddles} saddles | tasks {t['todo']} todo {t['running']} running "
                        f"{t['done']} done {t['failed']} failed", refresh=False)
    bar.refresh()


def explore(db_url: str, system, params: HSMParams | None = None, *, workers: int | None = None,
            run_id: int | None = None, seed: int | None = None, order: Any = KEEP, max_minima: Any = KEEP,
            max_energy: Any = KEEP, max_depth: Any = KEEP, lease_s: float = DEFAULT_LEASE_S, max_attempts: int = 3,
            batch_s: float | None = None, progress: bool = False, poll_s: float = 0.5,
            executor_factory: Callable | None = None, db_retry_s: float = DEFAULT_DB_RETRY_S) -> ExploreResult:
    """Explore ``system`` into the database at ``db_url`` with ``workers`` local processes (default: CPU
    count) until the run is finished; resumes an existing run. ``KEEP`` leaves a stored stop rule as it is;
    ``None`` removes a limit. ``batch_s``: seconds of computation a worker claims at once (run_worker; None: the backend's default).
    ``db_retry_s``: how long explore and its workers ride out a database outage (store.outage)."""
    params = HSMParams() if params is None else params
    check_batch_s(batch_s, lease_s)  # before anything is written
    params.validate()
    check_db_retry_s(db_retry_s)
    if workers is None:
        workers = os.cpu_count() or 1
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise HydraInputError(f"--workers must be an integer >= 1, got {workers!r}")
    t0 = time.perf_counter()
    db = RidingDatabase(open_db(db_url, create=True, write=True), db_retry_s)
    host = socket.gethostname()
    ctx = mp.get_context("spawn")
    procs: list = []
    out = ctx.Queue()
    summaries: list[WorkerSummary] = []
    bar = progress_bar(None, "explored", enabled=progress, unit="minima")
    try:  # SIGTERM to explore stops it like Ctrl-C: workers finish (or release) their task
        previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    except ValueError:  # not the main thread
        previous = None
    try:
        rid = prepare_run(db, system, params, run_id=run_id, seed=seed, order=order, max_minima=max_minima,
                          max_energy=max_energy, max_depth=max_depth, max_attempts=max_attempts)
        _release_dead_workers(db, rid, host)
        cap = db.read(lambda s: select_run(s, rid).max_minima) if progress else None
        procs = [ctx.Process(target=_worker_main, args=(db_url, rid, lease_s, batch_s, executor_factory, out, db_retry_s),
                             daemon=False)
                 for _ in range(workers)]
        for p in procs:
            p.start()
        last_draw = last_check = 0.0
        while any(p.is_alive() for p in procs):
            _drain(out, summaries)
            time.sleep(poll_s)
            if time.perf_counter() - last_check > 2.0:
                last_check = time.perf_counter()
                _release_dead_workers(db, rid, host)
            if not bar.disable and time.perf_counter() - last_draw > 1.0:
                last_draw = time.perf_counter()
                _show_progress(bar, run_status(db, rid), cap)
        for p in procs:
            p.join()
        _drain(out, summaries)
        finished = db.read(run_finished, rid)
        if finished:
            db.write(lambda s: update_stop_rules(s, rid, state="done"))
        status = run_status(db, rid)
        if not bar.disable:
            _show_progress(bar, status, cap)
        return ExploreResult(run_id=rid, finished=finished, status=status.model_dump(mode="json"),
                             wall_s=time.perf_counter() - t0,
                             workers=workers, summaries=summaries)
    except KeyboardInterrupt:
        _stop_workers(procs)
        if progress:
            print("\ninterrupted: workers finished or released their tasks; run `explore` again to resume",
                  file=sys.stderr)
        raise
    finally:
        bar.close()
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
        db.dispose()


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt


def _drain(out, summaries: list) -> None:
    try:
        while True:
            summaries.append(out.get_nowait())
    except Exception:  # queue.Empty (or a torn queue after a kill): nothing more to read now
        return


def _stop_workers(procs: list, grace_s: float = 60.0) -> None:
    """SIGTERM every live worker (each finishes its current task), then SIGKILL after ``grace_s``."""
    for p in procs:
        if p.is_alive():
            os.kill(p.pid, signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    for p in procs:
        p.join(max(0.0, deadline - time.monotonic()))
        if p.is_alive():
            p.kill()
            p.join()

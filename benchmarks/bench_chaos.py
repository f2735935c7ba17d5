"""Chaos at scale: 8 workers on one run, >= 100 SIGKILLs and SIGSTOP/SIGCONT pauses longer than the lease.

    /work/venv/bin/python -m benchmarks.bench_chaos [--quick] [--backend sqlite|postgres|both]
    (PostgreSQL: a fresh schema on HYDRA_TEST_PG_URL, as bench_store)

A paper2d run (method fast, ``n_strings`` strings per minimum, so a few thousand short tasks) is explored by
``workers`` worker processes (``run_worker``) while the driver, every 0.05-0.2 s (seeded), either SIGKILLs a
random working process or SIGSTOPs one for 1.5-2.5 leases and SIGCONTs it afterwards; dead workers are
replaced at once so ``workers`` stay alive. Workers are forked from this process after the kernels are
compiled (no database engine is open at a fork), so a replacement starts in milliseconds instead of the
seconds of a spawned interpreter; every worker opens its own engines.

Checked at the end (the figures go into README.md):
* **lost**: tasks not done, plus (minimum, string index) pairs without a string attempt;
* **duplicated**: string attempts beyond one per (minimum, string index), and states stored twice
  (pairwise distances at most the tolerance);
* **stale commits**: string attempts written by another worker than the one whose lease token finished the
  task (the fence must stop a paused worker whose lease was taken over);
* **integrity**: SQLite ``PRAGMA integrity_check`` and ``foreign_key_check``; on both databases every
  foreign key of the schema resolves;
* **taken over**: tasks a paused worker held when it was stopped that had another lease (or were done by
  another worker) when it was continued: the pauses outlive the lease, but a worker stopped inside a
  transaction keeps its rows locked (PostgreSQL) and nobody can take them over, so this is reported, not
  required.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import signal
import tempfile
import time

import numpy as np

from .bench_store import _pg_schema_url
from .common import log, markdown_table, write_json


def _worker(url: str, run_id: int, lease_s: float) -> None:
    from hydra_db.worker import run_worker

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    run_worker(url, run_id, lease_s=lease_s, poll_s=0.05, db_retry_s=60.0)


def _warm_kernels(system, params) -> None:
    """Compile (or load from numba's cache) what a worker runs, before forking: one descent and one climb."""
    from hydra_db.engine import climb
    from hydra_db.explore import first_minimum

    start = first_minimum(system, params)
    climb(system.potential, start.coords, params, 0)


def _held_tasks(db, pid: int) -> set[tuple[int, int]]:
    """(task id, lease token) of the running tasks of the worker process ``pid`` on this host."""
    from sqlalchemy import select

    from hydra_db.store.models import Task, Worker

    def q(s):
        wids = s.execute(select(Worker.id).where(Worker.pid == pid, Worker.state == "running")).scalars().all()
        if not wids:
            return set()
        return {(int(i), int(t)) for i, t in s.execute(select(Task.id, Task.lease_token).where(
            Task.worker_id.in_(wids), Task.state == "running")).all()}
    return db.read(q)


def _taken_over(db, held: set[tuple[int, int]]) -> int:
    from sqlalchemy import select

    from hydra_db.store.models import Task

    if not held:
        return 0
    rows = dict(db.read(lambda s: s.execute(select(Task.id, Task.lease_token)
                                            .where(Task.id.in_([i for i, _ in held]))).all()))
    return sum(1 for i, token in held if rows.get(i) != token)


def _foreign_key_orphans(db) -> int:
    """Rows whose foreign key points at no row (every foreign key of the schema)."""
    from sqlalchemy import and_, func, select

    from hydra_db.store.models import Base

    def q(s):
        n = 0
        for table in Base.metadata.sorted_tables:
            for fk in table.foreign_keys:
                parent = fk.column.table.alias()
                col = fk.parent
                stmt = (select(func.count()).select_from(table.outerjoin(parent, col == parent.c[fk.column.name]))
                        .where(and_(col.is_not(None), parent.c[fk.column.name].is_(None))))
                n += int(s.execute(stmt).scalar())
        return n
    return db.read(q)


def chaos_run(url: str, *, workers: int = 8, kills: int = 100, pauses: int = 12, lease_s: float = 2.0,
              n_strings: int = 1000, seed: int = 2026, time_limit_s: float = 300.0) -> dict:
    """One chaos run on a fresh database at ``url``; returns the counts of the module docstring."""
    from sqlalchemy import select

    from hydra_db.explore import prepare_run
    from hydra_db.params import HSMParams
    from hydra_db.store import open_db
    from hydra_db.store.models import Minimum, Saddle, StringAttempt, Task
    from hydra_db.store.queue import run_finished
    from hydra_db.systems import get_system

    system = get_system("paper2d")
    params = HSMParams(n_strings=n_strings)
    _warm_kernels(system, params)
    db = open_db(url, create=True)
    run_id = prepare_run(db, system, params, max_attempts=1000)
    ctx = mp.get_context("fork")
    rng = np.random.default_rng(seed)

    def spawn():
        db.dispose()  # no pooled connection may be inherited by the child
        p = ctx.Process(target=_worker, args=(url, run_id, lease_s))
        p.start()
        return p

    procs = [spawn() for _ in range(workers)]
    started, n_kills, n_pauses, taken_over, held_when_paused = workers, 0, 0, 0, 0
    stopped: dict[int, tuple[float, set]] = {}  # pid -> (continue at, tasks held when stopped)
    t0 = time.monotonic()
    next_action, next_check, finished = t0 + 0.5, t0, False
    while time.monotonic() - t0 < time_limit_s:
        now = time.monotonic()
        for pid, (until, held) in list(stopped.items()):
            if now >= until:
                taken_over += _taken_over(db, held)
                os.kill(pid, signal.SIGCONT)
                del stopped[pid]
        if now >= next_action and (n_kills < kills or n_pauses < pauses):
            next_action = now + rng.uniform(0.05, 0.2)
            running = [p for p in procs if p.is_alive() and p.pid not in stopped]
            if running:
                victim = running[rng.integers(len(running))]
                if rng.uniform() * (kills - n_kills + pauses - n_pauses) < pauses - n_pauses:
                    held = _held_tasks(db, victim.pid)
                    held_when_paused += len(held)
                    os.kill(victim.pid, signal.SIGSTOP)
                    stopped[victim.pid] = (now + rng.uniform(1.5, 2.5) * lease_s, held)
                    n_pauses += 1
                else:
                    os.kill(victim.pid, signal.SIGKILL)
                    victim.join()
                    n_kills += 1
        if now >= next_check:
            next_check = now + 0.5
            finished = db.read(run_finished, run_id)
            if finished and not stopped:
                break
        procs = [p for p in procs if p.is_alive()]
        while len(procs) < workers and not finished:
            procs.append(spawn())
            started += 1
        time.sleep(0.02)
    for pid in list(stopped):
        os.kill(pid, signal.SIGCONT)
    for p in procs:
        p.join(60)
        if p.is_alive():
            p.kill()
            p.join()
    wall = time.monotonic() - t0
    finished = db.read(run_finished, run_id)

    def facts(s):
        tasks = s.execute(select(Task.kind, Task.state, Task.attempts)).all()
        attempts = s.execute(select(StringAttempt.minimum_id, StringAttempt.string_index, StringAttempt.worker_id,
                                    Task.worker_id)
                             .join(Task, (Task.minimum_id == StringAttempt.minimum_id)
                                   & (Task.string_index == StringAttempt.string_index) & (Task.kind == "climb"))).all()
        minima = s.execute(select(Minimum.explore_state, Minimum.coords)).all()
        saddles = s.execute(select(Saddle.descent_state, Saddle.coords)).all()
        return tasks, attempts, minima, saddles

    tasks, attempts, minima, saddles = db.read(facts)
    pairs = {(m, i) for m, i, _, _ in attempts}
    integrity = "ok"
    if db.is_sqlite:
        with db.reader.connect() as conn:
            integrity = conn.exec_driver_sql("PRAGMA integrity_check").scalar()
            if conn.exec_driver_sql("PRAGMA foreign_key_check").fetchall():
                integrity = "foreign_key_check failed"
    orphans = _foreign_key_orphans(db)
    db.dispose()
    return {
        "backend": "sqlite" if url.startswith("sqlite") else "postgresql",
        "workers": workers, "lease_s": lease_s, "n_strings": n_strings, "finished": bool(finished),
        "wall_s": wall, "kills": n_kills, "pauses": n_pauses, "workers_started": started,
        "tasks": len(tasks), "re_executions": sum(a - 1 for _, _, a in tasks),
        "lost": sum(1 for _, st, _ in tasks if st != "done") + len(minima) * n_strings - len(pairs),
        "duplicated_attempts": len(attempts) - len(pairs),
        "stale_commits": sum(1 for _, _, by, holder in attempts if by != holder),
        "held_when_paused": held_when_paused, "taken_over_during_pauses": taken_over,
        "minima": len(minima), "saddles": len(saddles),
        "minima_closer_than_tol": _n_close([np.frombuffer(c) for _, c in minima], params.tol_min),
        "saddles_closer_than_tol": _n_close([np.frombuffer(c) for _, c in saddles], params.tol_sad),
        "unexplored_minima": sum(1 for st, _ in minima if st != "explored"),
        "undescended_saddles": sum(1 for st, _ in saddles if st != "done"),
        "integrity": integrity, "foreign_key_orphans": orphans,
    }


def _n_close(coords: list[np.ndarray], tol: float) -> int:
    """Pairs of stored states within ``tol`` (each one a duplicate)."""
    if len(coords) < 2:
        return 0
    a = np.array(coords)
    d = np.linalg.norm(a[:, None, :] - a[None, :, :], axis=2)
    return int(np.count_nonzero(np.triu(d <= tol, k=1)))


def failures(r: dict, *, kills: int, pauses: int) -> list[str]:
    """What a chaos run got wrong (empty: all good)."""
    bad = [f"{k} = {r[k]}" for k in ("lost", "duplicated_attempts", "stale_commits", "minima_closer_than_tol",
                                     "saddles_closer_than_tol", "unexplored_minima", "undescended_saddles",
                                     "foreign_key_orphans") if r[k] != 0]
    if not r["finished"]:
        bad.append("the run did not finish in time")
    if r["integrity"] != "ok":
        bad.append(f"integrity {r['integrity']}")
    if r["kills"] < kills or r["pauses"] < pauses:
        bad.append(f"only {r['kills']} kills / {r['pauses']} pauses (the run ended first)")
    return bad


def run(quick: bool = False, out_dir=None, backends=("sqlite", "postgres")) -> dict:
    plan = dict(workers=4, kills=20, pauses=4, n_strings=100) if quick else dict(workers=8, kills=100, pauses=12,
                                                                                n_strings=1000)
    rows = []
    for backend in backends:
        if backend == "sqlite":
            tmp = tempfile.mkdtemp(prefix="hydra-chaos-")
            url, drop = f"sqlite:///{tmp}/chaos.db", (lambda: None)
        else:
            url, drop = _pg_schema_url()  # HYDRA_TEST_PG_URL, a fresh schema
            if url is None:
                continue
        try:
            log(f"chaos {backend}: {plan}")
            r = chaos_run(url, **plan)
        finally:
            drop()
        r["failures"] = failures(r, kills=plan["kills"], pauses=plan["pauses"])
        log(f"chaos {backend}: {r}")
        rows.append(r)
    result = {"benchmark": "chaos", "quick": quick, "system": "paper2d", "plan": plan, "runs": rows,
              "loadavg_after": os.getloadavg()[0]}
    write_json(result, "chaos.json", out_dir)
    return result


def table(result: dict) -> str:
    head = ["backend", "workers", "kills", "pauses", "tasks held / taken over", "tasks", "re-executions", "lost", "duplicated",
            "stale commits", "integrity", "minima/saddles", "wall s"]
    rows = [[r["backend"], r["workers"], r["kills"], r["pauses"],
             f"{r['held_when_paused']} / {r['taken_over_during_pauses']}", r["tasks"],
             r["re_executions"], r["lost"], r["duplicated_attempts"] + r["minima_closer_than_tol"]
             + r["saddles_closer_than_tol"], r["stale_commits"],
             r["integrity"] if not r["foreign_key_orphans"] else f"{r['foreign_key_orphans']} orphans",
             f"{r['minima']}/{r['saddles']}", r["wall_s"]] for r in result["runs"]]
    text = markdown_table(head, rows)
    for r in result["runs"]:
        if r["failures"]:
            text += f"\n\nFAILED ({r['backend']}): " + "; ".join(r["failures"])
    return text


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--backend", choices=("sqlite", "postgres", "both"), default="both")
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    backends = ("sqlite", "postgres") if args.backend == "both" else (args.backend,)
    result = run(quick=args.quick, out_dir=args.out, backends=backends)
    print(table(result))
    return 1 if any(r["failures"] for r in result["runs"]) else 0


if __name__ == "__main__":
    raise SystemExit(main())

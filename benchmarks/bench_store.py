"""Store benchmarks: database overhead of exploring workers, dedup lookups in a large table, 1 vs 2 workers.

    /work/venv/bin/python -m benchmarks.bench_store [--quick] [--out DIR] [--no-postgres] [--overhead-only N]
    /work/venv/bin/python -m benchmarks.bench_store --batch-sharing N [--out DIR]

``--overhead-only N`` runs measurement 1 only, SQLite and PostgreSQL interleaved N times, and counts the
statements (PostgreSQL: round trips) a worker sends per task (``statements_per_task``), into
``<out>/store_overhead.json``. With ``--baseline COMMIT`` each repeat also runs the same pair with the code of
that commit (exported with ``git archive``, run in a subprocess) just before this tree's: before and
after measured side by side under the same load (``baseline`` and ``pg_share_after_over_before`` in the file).

1. **Overhead** (target <= 5 %): ``explore`` on paper24 (method fast, Table 1) with one worker, ``max_minima``
   minima opened, with the default task batching (``--batch-seconds`` 0.2 s on SQLite, 2 s on PostgreSQL)
   and, side by side, one task per claim (``batch_s=0``). Each worker splits its own time into executor work (``busy_s``: engine plus preparing the
   state's columns) and database transactions (``db_s`` = claim with inputs + commit of results); the overhead
   is ``db_s / (busy_s + db_s)``. Start-up (spawn, imports, numba cache loading) and idle polling are in
   neither.
2. **Dedup lookup** (target <= 2 ms): 10^5 minima in one run, coordinates of paper24 shape (48 floats,
   uniform in the unit box), energies drawn from a normal distribution with the mean and spread of the
   paper24 minima the overhead run found (the density of minima per energy sets how many rows the window
   returns); the energy window is that run's, and each row's key (dedup.dedup_key) is its key coordinate.
   Timed: ``dedup.find_duplicate``, each in its own read transaction, for
   probes that hit (a stored minimum displaced by 1e-3) and probes that miss, with the candidate count.
3. **Scaling** (target >= 1.8x): ``bench_workers.measure``: tasks per second of 1 and 2 workers on paper24,
   alternating runs into fresh SQLite files; throughput = tasks done / span between the first and last task
   completion (database clock), so process start-up is not counted. On a 2-core machine shared with other
   jobs the ratio is bounded by the free cores (bench_workers also measures that ceiling).

``--batch-sharing N`` runs two PostgreSQL workers on paper24 at batch_s 0.5, 1 and 2 s, interleaved N times
(:func:`batch_sharing`): the evidence that the PostgreSQL default batch (worker.DEFAULT_BATCH_S) does not
starve a second worker, into ``<out>/pg_batch_sharing.json``.

Results go to ``<out>/store.json`` (default benchmarks/results/).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np

from .common import ROOT, log, spread, write_json

PG_URL = os.environ.get("HYDRA_TEST_PG_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test")


def _pg_schema_url():
    """A fresh schema on the test server (url, cleanup) or (None, None) when no server answers."""
    import sqlalchemy as sa

    try:
        admin = sa.create_engine(PG_URL, connect_args={"connect_timeout": 3}, poolclass=sa.pool.NullPool)
        schema = f"bench_{uuid.uuid4().hex[:10]}"
        with admin.begin() as conn:
            conn.exec_driver_sql(f'CREATE SCHEMA "{schema}"')
    except Exception as exc:  # no server: the PostgreSQL rows are left out
        log(f"PostgreSQL not reachable ({str(exc).splitlines()[0]}); skipping its rows")
        return None, None

    def cleanup():
        with admin.begin() as conn:
            conn.exec_driver_sql(f'DROP SCHEMA "{schema}" CASCADE')
        admin.dispose()

    sep = "&" if "?" in PG_URL else "?"
    return f"{PG_URL}{sep}options=-csearch_path%3D{schema}", cleanup


def _explore(url: str, workers: int, max_minima: int, batch_s: float):
    from hydra_db.explore import explore
    from hydra_db.params import HSMParams
    from hydra_db.systems import get_system

    return explore(url, get_system("paper24"), HSMParams(method="fast"), workers=workers, max_minima=max_minima,
                   batch_s=batch_s)


def overhead(url: str, max_minima: int, batch_s: float) -> dict:
    r = _explore(url, 1, max_minima, batch_s)
    busy = sum(s.busy_s for s in r.summaries)
    db_s = sum(s.db_s for s in r.summaries)
    done = sum(s.done for s in r.summaries)
    from hydra_db.worker import DEFAULT_LEASE_S, default_batch_s

    backend = url.split(":")[0]
    if batch_s is None:
        batch_s = default_batch_s("sqlite" if backend == "sqlite" else "postgresql", DEFAULT_LEASE_S)
    return {
        "backend": backend, "batch_s": batch_s, "max_minima": max_minima, "tasks": done, "busy_s": busy,
        "db_s": db_s,
        "claim_ms_per_task": 1e3 * sum(s.claim_s for s in r.summaries) / done,
        "commit_ms_per_task": 1e3 * sum(s.commit_s for s in r.summaries) / done,
        "engine_ms_per_task": 1e3 * busy / done, "overhead_fraction": db_s / (busy + db_s),
        "minima": r.n_minima, "saddles": r.n_saddles, "wall_s": r.wall_s,
    }


def _energies_and_window(url: str):
    from sqlalchemy import select

    from hydra_db.store import open_db
    from hydra_db.store.models import Minimum, Run

    db = open_db(url, write=False)
    e = np.array(db.read(lambda s: s.execute(select(Minimum.energy)).scalars().all()))
    w = db.read(lambda s: s.execute(select(Run.energy_window_min)).scalar())
    db.dispose()
    return e, float(w)


def dedup_lookup(url: str, energies: np.ndarray, window: float, n_stored: int, n_probes: int) -> dict:
    from sqlalchemy import insert

    from hydra_db.store import open_db
    from hydra_db.store.arrays import to_bytes
    from hydra_db.store.dedup import dedup_key, find_duplicate, key_dof, key_ranges
    from hydra_db.store.models import Minimum, Run
    from hydra_db.systems import get_system

    pot = get_system("paper24").potential
    db = open_db(url, create=True)
    run_id = db.write(lambda s: s.execute(insert(Run).values(
        system_name="bench", system_spec={}, params={}, method="fast", seed=0, code_version="bench", state="done",
        explore_order="bfs", energy_window_min=window, energy_window_sad=window, n_opened=0, max_attempts=3,
    ).returning(Run.id)).scalar_one())
    rng = np.random.default_rng(0)
    mu, sigma = float(energies.mean()), float(energies.std())
    coords = rng.uniform(size=(n_stored, pot.ndof))
    no_rattlers = np.zeros(pot.n_particles, dtype=bool)
    e = rng.normal(mu, sigma, size=n_stored)
    t0 = time.perf_counter()
    batch = 5000
    for start in range(0, n_stored, batch):
        rows = [dict(run_id=run_id, energy=float(e[i]), coords=to_bytes(coords[i]), n_particles=pot.n_particles,
                     dim=pot.dim, content_key=i, contact_hash="x", n_rattlers=0, rattlers=bytes(pot.n_particles),
                     dedup_key=dedup_key(pot, coords[i], no_rattlers), depth=1, explore_state="new", climbs_left=0)
                for i in range(start, min(n_stored, start + batch))]
        db.write(lambda s: s.execute(insert(Minimum), rows))
    fill_s = time.perf_counter() - t0
    keys = coords[:, key_dof(pot)]
    hits, misses, cands, read = [], [], [], []
    for k in range(n_probes):
        i = int(rng.integers(n_stored))
        if k % 2 == 0:  # a stored minimum, slightly displaced: must be found
            x = coords[i] + 1e-3 / np.sqrt(pot.ndof) * rng.normal(size=pot.ndof)
            energy = float(e[i])
        else:  # a new state at a typical energy
            x = rng.uniform(size=pot.ndof)
            energy = float(rng.normal(mu, sigma))
        t = time.perf_counter()
        found = db.read(find_duplicate, Minimum, run_id, pot, x, energy, window, 0.01,
                        rattlers=np.zeros(pot.n_particles, dtype=bool))
        dt = time.perf_counter() - t
        if k % 2 == 0:
            assert found is not None, "a displaced stored minimum was not found"
            hits.append(dt)
        else:
            misses.append(dt)
        lo, hi = energy - window, energy + window
        in_window = (e >= lo) & (e <= hi)
        cands.append(int(np.count_nonzero(in_window)))
        (a1, b1), (a2, b2) = key_ranges(pot, x, no_rattlers, 0.01)
        read.append(int(np.count_nonzero(in_window & (((keys >= a1) & (keys <= b1)) | ((keys >= a2) & (keys <= b2))))))
    db.dispose()
    return {"backend": url.split(":")[0], "stored": n_stored, "window": window, "energy_mean": mu,
            "energy_std": sigma, "fill_s": fill_s, "hit_ms": spread([1e3 * t for t in hits]),
            "miss_ms": spread([1e3 * t for t in misses]), "candidates": spread(cands), "rows_read": spread(read)}


def scaling(quick: bool) -> dict:
    """1 vs 2 workers: the measurement lives in bench_workers (one place); its span rate is the headline."""
    from .bench_workers import measure

    rows, ratios = measure(quick)
    return {"runs": rows, "speedup": ratios["tasks_per_s_span"], "speedup_steady": ratios["tasks_per_s_steady"],
            "work_rate": ratios["work_rate_span"],
            "cpu_count": os.cpu_count()}


def _warm_numba_cache() -> None:
    """One climb and one descent in this process, so the spawned workers load compiled kernels from numba's
    cache instead of each compiling them while being timed."""
    from hydra_db.engine import climb, descend, descend_from_saddle
    from hydra_db.params import HSMParams
    from hydra_db.systems import get_system

    s, p = get_system("paper24"), HSMParams()
    m = descend(s.potential, s.start, p)
    for seed in range(3):
        c = climb(s.potential, m.x, p, seed)
        if c.success:
            descend_from_saddle(s.potential, c.saddle, m.x, p, c.unstable_mode)


def run(quick: bool = False, out_dir=None, postgres: bool = True) -> dict:
    result: dict = {"targets": {"overhead_fraction": 0.05, "dedup_ms": 2.0, "speedup_2_workers": 1.8}}
    _warm_numba_cache()
    result["load_average_before"] = os.getloadavg()
    max_minima = 3 if quick else 8
    with tempfile.TemporaryDirectory() as tmp:
        backends = ["sqlite"]
        cleanups = []
        if postgres:
            pg, cleanup = _pg_schema_url()
            if pg:
                backends.append("postgresql")
                cleanups.append(cleanup)
        urls = [f"sqlite:///{Path(tmp) / 'dedup-energies.db'}"] + ([pg] if len(backends) > 1 else [])
        try:
            result["overhead"] = []
            for k, batch_s in enumerate((None, 0.0)):  # batched (the backend's default) and one task per claim
                for backend in backends:
                    if backend == "sqlite":
                        url = urls[0] if k == 0 else f"sqlite:///{Path(tmp) / f'overhead{k}.db'}"
                    elif k == 0:
                        url = pg
                    else:  # a fresh schema: the first run's schema already holds a finished run
                        url, cleanup = _pg_schema_url()
                        cleanups.append(cleanup)
                    o = overhead(url, max_minima, batch_s)
                    result["overhead"].append(o)
                    log(f"overhead {o['backend']} batch_s={batch_s}: {100 * o['overhead_fraction']:.1f} %")
            energies, window = _energies_and_window(urls[0])
            result["dedup"] = []
            n_stored = 20_000 if quick else 100_000
            for i, url in enumerate(urls):
                dedup_url = f"sqlite:///{Path(tmp) / 'dedup.db'}" if i == 0 else url
                result["dedup"].append(dedup_lookup(dedup_url, energies, window, n_stored, 100 if quick else 400))
                d = result["dedup"][-1]
                log(f"dedup {d['backend']}: hit {d['hit_ms']['median']:.2f} ms, miss {d['miss_ms']['median']:.2f} ms, "
                    f"{d['candidates']['median']:.0f} candidates")
        finally:
            for c in cleanups:
                c()
        result["scaling"] = scaling(quick)
    result["load_average_after"] = os.getloadavg()
    path = write_json(result, "store.json", out_dir)
    log(f"wrote {path}")
    return result


class _StatementCounter:
    """Counts what a worker sends to the database, at the DB-API cursor (so the raw-cursor dedup and input
    queries are counted beside SQLAlchemy's): ``statements`` (an executemany is one; on PostgreSQL the
    transaction's implicit BEGIN and every COMMIT count too) and, on PostgreSQL, ``round_trips`` (statements
    sent in one psycopg pipeline count once). Installed through SQLAlchemy's ``do_connect`` event, which
    gives every new DB-API connection of this process a counting cursor (and, SQLite, connection) class."""

    def __init__(self) -> None:
        self.statements = self.round_trips = 0
        self.by_kind: dict[str, int] = {}  # statements by their first words ("SELECT tasks", "BEGIN", ...)
        self._pipeline = None  # the psycopg pipeline of the last statement (held, so its id is not reused)
        self._begin_pending = False

    def count(self, dbapi_conn=None, sql=None) -> None:
        pipeline = getattr(dbapi_conn, "_pipeline", None)
        if self._begin_pending:  # psycopg sends BEGIN with the transaction's first statement: alone, or in its pipeline
            self._begin_pending = False
            self._tally("BEGIN")
            if pipeline is None:
                self.round_trips += 1
        self._tally(sql)
        if pipeline is None or pipeline is not self._pipeline:
            self.round_trips += 1
        self._pipeline = pipeline

    def _tally(self, sql) -> None:
        self.statements += 1
        kind = _statement_kind(sql)
        self.by_kind[kind] = self.by_kind.get(kind, 0) + 1

    def install(self):
        import sqlite3

        import psycopg
        from sqlalchemy import event
        from sqlalchemy.engine import Engine

        counter = self

        class PgCursor(psycopg.Cursor):
            def execute(self, *args, **kwargs):
                counter.count(self.connection, args[0])
                return super().execute(*args, **kwargs)

            def executemany(self, *args, **kwargs):
                counter.count(self.connection, args[0])
                return super().executemany(*args, **kwargs)

        class SqliteCursor(sqlite3.Cursor):
            def execute(self, *args, **kwargs):
                counter.count(None, args[0])
                return super().execute(*args, **kwargs)

            def executemany(self, *args, **kwargs):
                counter.count(None, args[0])
                return super().executemany(*args, **kwargs)

        class SqliteConnection(sqlite3.Connection):
            def cursor(self, factory=SqliteCursor):
                return super().cursor(factory)

            def commit(self):
                if self.in_transaction:
                    counter.count(None, "COMMIT")
                return super().commit()

        def do_connect(dialect, _record, _cargs, cparams):
            if dialect.name == "sqlite":
                cparams["factory"] = SqliteConnection
            else:
                cparams["cursor_factory"] = PgCursor

        def begin(conn):  # (SQLite's BEGIN IMMEDIATE is a cursor's statement)
            if conn.dialect.name == "postgresql":
                counter._begin_pending = True

        def commit(conn):
            if conn.dialect.name == "postgresql":
                counter.count(conn.connection.dbapi_connection, "COMMIT")

        hooks = [(Engine, "do_connect", do_connect), (Engine, "begin", begin), (Engine, "commit", commit)]
        for target, name, fn in hooks:
            event.listen(target, name, fn)
        return hooks


def _statement_kind(sql) -> str:
    """``"SELECT minima"``, ``"UPDATE tasks"``, ``"BEGIN"``: a statement's verb and first table."""
    import re

    text = sql if isinstance(sql, str) else str(sql)
    verb = (text.split(None, 1) or ["?"])[0].upper()
    table = re.search(r"\b(?:FROM|INTO|UPDATE)\s+\"?(\w+)", text, re.IGNORECASE)
    return f"{verb} {table.group(1)}" if table and verb not in ("BEGIN", "COMMIT", "PRAGMA") else verb


def statements_per_task(url: str, max_minima: int, batch: int = 16) -> dict:
    """What one worker sends to the database per task (:class:`_StatementCounter`) exploring paper24 (method
    fast) to ``max_minima`` minima, in process, with batches of exactly ``batch`` tasks (``batch_s`` at its
    largest, so the batch size does not follow the timing): a count that does not depend on the machine's
    load. Start-up (run creation, the worker's registration) is counted too."""
    from sqlalchemy import event

    from hydra_db.explore import prepare_run
    from hydra_db.params import HSMParams
    from hydra_db.store import open_db
    from hydra_db.systems import get_system
    from hydra_db.worker import DEFAULT_LEASE_S, run_worker

    db = open_db(url, create=True)
    try:
        run_id = prepare_run(db, get_system("paper24"), HSMParams(method="fast"), max_minima=max_minima)
    finally:
        db.dispose()
    counter = _StatementCounter()
    hooks = counter.install()
    try:
        s = run_worker(url, run_id, batch_s=DEFAULT_LEASE_S / 4, max_batch=batch)
    finally:
        for target, name, fn in hooks:
            event.remove(target, name, fn)
    out = {"backend": url.split(":")[0], "max_minima": max_minima, "batch": batch, "tasks": s.done,
           "statements": counter.statements, "statements_per_task": counter.statements / s.done,
           "by_kind": dict(sorted(counter.by_kind.items(), key=lambda kv: -kv[1]))}
    if not url.startswith("sqlite"):
        out.update(round_trips=counter.round_trips, round_trips_per_task=counter.round_trips / s.done)
    return out


def _export_commit(commit: str, into: Path) -> str:
    """The tree of ``commit`` (its hydra_db and benchmarks) written into ``into``; returns the full commit id."""
    import subprocess

    full = subprocess.run(["git", "rev-parse", "--verify", f"{commit}^{{commit}}"], cwd=ROOT, check=True,
                          capture_output=True, text=True).stdout.strip()
    archive = subprocess.run(["git", "archive", full, "hydra_db", "benchmarks"], cwd=ROOT, check=True,
                             capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    return full


def _baseline_repeat(tree: Path, max_minima: int, out: Path) -> dict:
    """One repeat of ``--overhead-only`` with the code in ``tree``, in a subprocess: its result file."""
    import json
    import subprocess
    import sys

    env = {**os.environ, "PYTHONPATH": str(tree)}
    done = subprocess.run([sys.executable, "-m", "benchmarks.bench_store", "--overhead-only", "1", "--out", str(out)],
                          cwd=tree, env=env, capture_output=True, text=True)  # (its log would repeat ours)
    if done.returncode != 0:
        raise RuntimeError(f"--baseline: the baseline's bench_store failed ({done.returncode}):\n{done.stderr[-3000:]}")
    result = json.loads((out / "store_overhead.json").read_text())
    if result.get("max_minima", max_minima) != max_minima:
        raise ValueError(f"--baseline: that code explores {result['max_minima']} minima, this one {max_minima}")
    return result


def _shares(runs: list[dict]) -> dict:
    """Each backend's database share of worker time and database milliseconds per task (spreads)."""
    by = {b: [o for o in runs if o["backend"].startswith(b)] for b in ("sqlite", "postgresql")}
    return {"overhead_fraction": {b: spread([o["overhead_fraction"] for o in rows]) for b, rows in by.items()},
            "db_ms_per_task": {b: spread([o["claim_ms_per_task"] + o["commit_ms_per_task"] for o in rows])
                               for b, rows in by.items()}}


def overhead_side_by_side(repeats: int, max_minima: int = 8, out_dir=None, baseline: str | None = None) -> dict:
    """Only measurement 1, batched (the defaults), SQLite and PostgreSQL interleaved (S, P, S, P, ...) on fresh
    databases, ``repeats`` times: the median and spread of each backend's database share of worker time, and
    of the per-pair ratio PostgreSQL / SQLite; then the statements (and PostgreSQL round trips) per task
    (:func:`statements_per_task`). ``baseline``: a commit whose code runs the same pair in each repeat, just
    before this tree's (:func:`_baseline_repeat`). Written to ``<out>/store_overhead.json``."""
    from .common import ratio_spread

    _warm_numba_cache()
    runs, base_results, loadavg_before = [], [], os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        base_tree, base_commit = Path(tmp) / "baseline", None
        if baseline:
            base_tree.mkdir()
            base_commit = _export_commit(baseline, base_tree)
        for r in range(repeats):
            if baseline:
                base_out = Path(tmp) / f"baseline-{r}"
                base_results.append(_baseline_repeat(base_tree, max_minima, base_out))
                for o in base_results[-1]["runs"]:
                    log(f"overhead {o['backend']} (repeat {r}, baseline {base_commit[:7]}): "
                        f"{100 * o['overhead_fraction']:.1f} %")
            pg, cleanup = _pg_schema_url()
            try:
                for url in [f"sqlite:///{Path(tmp) / f'overhead-{r}.db'}"] + ([pg] if pg else []):
                    o = overhead(url, max_minima, None)
                    o["repeat"] = r
                    runs.append(o)
                    log(f"overhead {o['backend']} (repeat {r}): {100 * o['overhead_fraction']:.1f} %")
            finally:
                if cleanup:
                    cleanup()
        # what one worker sends per task, with batches of a fixed size (a count the machine's load does not
        # change, beside the timings it does)
        counts = [statements_per_task(f"sqlite:///{Path(tmp) / 'statements.db'}", max_minima)]
        pg, cleanup = _pg_schema_url()
        if pg:
            try:
                counts.append(statements_per_task(pg, max_minima))
            finally:
                cleanup()
    pg = [o["overhead_fraction"] for o in runs if o["backend"].startswith("postgresql")]
    result = {"benchmark": "store_overhead", "max_minima": max_minima, "repeats": repeats, "runs": runs,
              **_shares(runs),
              "postgresql_over_sqlite": ratio_spread(pg, [o["overhead_fraction"] for o in runs
                                                          if o["backend"] == "sqlite"]),
              "statements": counts, "loadavg_before": loadavg_before, "loadavg_after": os.getloadavg()}
    if baseline:
        base_runs = [o for b in base_results for o in b["runs"]]
        base_pg = [o["overhead_fraction"] for o in base_runs if o["backend"].startswith("postgresql")]
        result["baseline"] = {"commit": base_commit, "runs": base_runs, **_shares(base_runs),
                              "statements": base_results[-1]["statements"]}
        # per repeat: this tree's PostgreSQL share over the baseline's, measured right after it
        result["pg_share_after_over_before"] = ratio_spread(pg, base_pg)
    write_json(result, "store_overhead.json", out_dir)
    return result


def sharing_run(url: str, batch_s: float, max_minima: int = 8) -> dict:
    """Two workers exploring paper24 (method fast) at ``batch_s``: their throughput, and how evenly they
    shared the work (``balance``: the smaller worker's tasks over the larger's)."""
    r = _explore(url, 2, max_minima, batch_s)
    done = [s.done for s in r.summaries]
    return {"batch_s": batch_s, "wall_s": r.wall_s, "tasks": sum(done), "tasks_per_s": sum(done) / r.wall_s,
            "done": done, "busy_s": [s.busy_s for s in r.summaries], "db_s": [s.db_s for s in r.summaries],
            "balance": min(done) / max(done) if max(done) else None, "minima": r.n_minima, "saddles": r.n_saddles}


def batch_sharing(repeats: int, batch_values=(0.5, 1.0, 2.0), out_dir=None) -> dict:
    """Whether a larger PostgreSQL batch starves a second worker: two workers on paper24 at each ``batch_s``,
    the values interleaved (0.5, 1, 2, 0.5, ...) ``repeats`` times, each run on a fresh schema. Per value the
    spread of tasks per second (start-up included, alike for all) and of the balance. Written to
    ``<out>/pg_batch_sharing.json``."""
    _warm_numba_cache()
    runs, loadavg_before = [], os.getloadavg()
    for r in range(repeats):
        for batch_s in batch_values:
            url, cleanup = _pg_schema_url()
            if url is None:
                raise SystemExit("--batch-sharing needs a PostgreSQL server")
            try:
                runs.append({**sharing_run(url, batch_s), "repeat": r})
            finally:
                cleanup()
            o = runs[-1]
            log(f"sharing batch_s={batch_s:g} (repeat {r}): {o['tasks_per_s']:.2f} tasks/s, done {o['done']}")
    by = {f"{b:g}": [o for o in runs if o["batch_s"] == b] for b in batch_values}
    result = {"benchmark": "pg_batch_sharing", "workers": 2, "repeats": repeats, "runs": runs,
              "tasks_per_s": {b: spread([o["tasks_per_s"] for o in rows]) for b, rows in by.items()},
              "balance": {b: spread([o["balance"] for o in rows]) for b, rows in by.items()},
              "loadavg_before": loadavg_before, "loadavg_after": os.getloadavg()}
    write_json(result, "pg_batch_sharing.json", out_dir)
    return result


def table(result: dict) -> str:
    lines = ["| measurement | backend | value | target |", "|---|---|---|---|"]
    for o in result.get("overhead", []):
        how = f"batches of {o['batch_s']:g} s" if o.get("batch_s") else "one task per claim"
        lines.append(f"| DB overhead of worker time, {how} ({o['tasks']} tasks, engine {o['engine_ms_per_task']:.1f} "
                     f"ms/task, DB {o['claim_ms_per_task'] + o['commit_ms_per_task']:.2f} ms/task) "
                     f"| {o['backend']} | {100 * o['overhead_fraction']:.1f} % | <= 5 % |")
    for d in result.get("dedup", []):
        rows = f", {d['rows_read']['median']:.0f} read after the key" if "rows_read" in d else ""
        lines.append(f"| dedup lookup, {d['stored']} minima, median {d['candidates']['median']:.0f} in the window{rows} "
                     f"| {d['backend']} | hit {d['hit_ms']['median']:.2f} ms, miss {d['miss_ms']['median']:.2f} ms | <= 2 ms |")
    sc = result.get("scaling")
    if sc:
        work = f"; engine work rate {sc['work_rate']['median']:.2f}x" if "work_rate" in sc else ""
        lines.append(f"| 2 vs 1 workers throughput ({sc['cpu_count']} cores) | sqlite | tasks/s {sc['speedup']['median']:.2f}x"
                     f"{work} | >= 1.8x |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="smaller runs (3 minima, 2e4 stored, one scaling pair)")
    parser.add_argument("--out", default=None, help="output directory (default benchmarks/results)")
    parser.add_argument("--no-postgres", action="store_true", help="SQLite only")
    parser.add_argument("--overhead-only", type=int, default=0, metavar="REPEATS",
                        help="only the database share of worker time, SQLite and PostgreSQL interleaved REPEATS times")
    parser.add_argument("--baseline", default=None, metavar="COMMIT",
                        help="with --overhead-only: also run each repeat with the code of COMMIT (before/after)")
    parser.add_argument("--batch-sharing", type=int, default=0, metavar="REPEATS",
                        help="only two PostgreSQL workers at batch_s 0.5, 1 and 2 s, interleaved REPEATS times")
    args = parser.parse_args(argv)
    if args.batch_sharing:
        result = batch_sharing(args.batch_sharing, out_dir=args.out)
        for b in result["tasks_per_s"]:
            print(f"batch_s {b} s: {result['tasks_per_s'][b]['median']:.2f} tasks/s, balance "
                  f"{result['balance'][b]['median']:.2f} (medians of {args.batch_sharing})")
        return 0
    if args.baseline and not args.overhead_only:
        parser.error("--baseline needs --overhead-only")
    if args.overhead_only:
        result = overhead_side_by_side(args.overhead_only, out_dir=args.out, baseline=args.baseline)
        result["overhead"] = result["runs"]
        print(table(result))
        if args.baseline:
            b, after = result["baseline"], result["overhead_fraction"]
            for backend in ("sqlite", "postgresql"):
                print(f"{backend}: {100 * b['overhead_fraction'][backend]['median']:.1f} % at {b['commit'][:7]} -> "
                      f"{100 * after[backend]['median']:.1f} % here (medians of {args.overhead_only})")
        for c in result["statements"]:
            trips = f", {c['round_trips_per_task']:.2f} round trips" if "round_trips_per_task" in c else ""
            print(f"{c['backend']}: {c['statements_per_task']:.2f} statements per task{trips} ({c['tasks']} tasks, "
                  f"batches of {c['batch']})")
        return 0
    result = run(quick=args.quick, out_dir=args.out, postgres=not args.no_postgres)
    print(table(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

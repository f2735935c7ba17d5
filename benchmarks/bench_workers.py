"""Worker scaling: one against two exploring workers, and a queueing-model projection beyond two.

    /work/venv/bin/python -m benchmarks.bench_workers [--quick]

Measurement. ``hydra_db.explore.explore`` on paper24 (method fast, Table 1 otherwise, ``max_minima`` opened),
each run into a fresh SQLite file, alternating 1 and 2 workers (1, 2, 1, 2, ...) so the shared machine's load
hits both alike. Per run: wall time, tasks done (climbs + descents), tasks per second, and the workers' own
split of their time into executor work (``busy_s``) and database transactions (``db_s``, claim/read/commit).

Model (a projection, not a measurement). A closed queueing network solved by exact mean value analysis:
k workers cycle between their own CPU work, a delay station of mean ``t_task`` (one core per worker, so no
queueing there), and the database, one FCFS server of mean ``t_db`` per task (SQLite serialises writers):

    R_db(n) = t_db * (1 + Q_db(n - 1)),   X(n) = n / (t_task + R_db(n)),   Q_db(n) = X(n) * R_db(n)

so throughput(k) = k / (t_task + t_db * contention(k)) with contention(k) = R_db(k) / t_db >= 1, and
throughput never exceeds 1 / t_db. ``t_task`` and ``t_db`` are the single-worker run's busy_s and db_s per task.
A second projection, ``cores_limited``, stretches t_task by k / nproc once workers outnumber this machine's
cores. The model ignores worker start-up (spawn, imports, numba cache load), memory bandwidth and PostgreSQL's
concurrent writers; treat it as an optimistic bound, and the measured 1 -> 2 ratio as the fact.
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

import numpy as np

from .common import log, markdown_table, ratio_spread, spread, write_json


def mva_throughput(t_task: float, t_db: float, k: int) -> tuple[float, float]:
    """(throughput, contention) of k workers: exact MVA of one delay station (t_task) and one FCFS server (t_db)."""
    q = 0.0
    x = r = 0.0
    for n in range(1, k + 1):
        r = t_db * (1.0 + q)
        x = n / (t_task + r)
        q = x * r
    return x, (r / t_db if t_db > 0 else 1.0)


def projection(t_task: float, t_db: float, ks=(1, 2, 4, 8, 16), cores: int | None = None) -> list[dict]:
    out = []
    for k in ks:
        x, c = mva_throughput(t_task, t_db, k)
        row = {"workers": k, "tasks_per_s": x, "contention": c, "speedup": x / mva_throughput(t_task, t_db, 1)[0]}
        if cores:
            xc, _ = mva_throughput(t_task * max(1.0, k / cores), t_db, k)
            row["tasks_per_s_cores_limited"] = xc
        out.append(row)
    return out


def steady_throughput(url: str) -> dict:
    """Tasks per second from the tasks' completion times (database clock). ``span``: all tasks over the first
    to the last completion (start-up excluded). ``steady``: only while every worker was working, i.e. between
    the latest first completion and the earliest last completion of any worker (the ramp-up of a late worker
    and the drain at the end excluded)."""
    from sqlalchemy import select

    from hydra_db.store import open_db
    from hydra_db.store.models import Task

    db = open_db(url, write=False)
    rows = db.read(lambda s: s.execute(select(Task.worker_id, Task.finished_at).where(Task.state == "done")).all())
    db.dispose()
    times = sorted(t for _, t in rows)
    by_worker: dict = {}
    for w, t in rows:
        by_worker.setdefault(w, []).append(t)
    lo, hi = max(min(v) for v in by_worker.values()), min(max(v) for v in by_worker.values())
    inside = sum(1 for t in times if lo < t <= hi)
    return {"span": (len(times) - 1) / (times[-1] - times[0]) if len(times) > 1 else float("nan"),
            "steady": inside / (hi - lo) if hi > lo and inside else float("nan"),
            "tasks_per_worker": sorted(len(v) for v in by_worker.values())}


def _cpu_batch(n_strings: int) -> float:
    """Seconds for n_strings fast climbs on paper24 in this process (no database): the CPU-only unit of work."""
    import time

    from hydra_db.engine import climb, descend, string_seed
    from hydra_db.params import HSMParams
    from hydra_db.systems import get_system

    system, params = get_system("paper24"), HSMParams(method="fast")
    x = descend(system.potential, system.start, params).x
    t0 = time.perf_counter()
    for i in range(n_strings):
        climb(system.potential, x, params, string_seed(0, i))
    return time.perf_counter() - t0


def cpu_ceiling(n_strings: int) -> float:
    """The machine's own 2-process ceiling, measured now: work rate of two processes climbing at once over one
    process alone (no database, no queue). Worker scaling is bounded by it on a shared machine."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    with ctx.Pool(2) as pool:
        pool.map(_cpu_batch, [2, 2])  # warm: imports, numba cache
        one = pool.apply(_cpu_batch, (n_strings,))
        two = pool.map(_cpu_batch, [n_strings, n_strings])
    return 2.0 * one / max(two)


def _explore_once(workers: int, max_minima: int, directory: str, tag: str) -> dict:
    from hydra_db.explore import explore
    from hydra_db.params import HSMParams
    from hydra_db.systems import get_system

    url = f"sqlite:///{Path(directory) / f'{tag}.db'}"
    r = explore(url, get_system("paper24"), HSMParams(method="fast"), workers=workers, max_minima=max_minima)
    done = sum(s.done for s in r.summaries)
    busy = sum(s.busy_s for s in r.summaries)
    db = sum(s.db_s for s in r.summaries)
    rates = steady_throughput(url)
    span_s = done / rates["span"] if rates["span"] else None
    return {"workers": workers, "finished": r.finished, "wall_s": r.wall_s, "tasks_done": done, "minima": r.n_minima,
            "tasks_per_s_span": rates["span"], "tasks_per_s_steady": rates["steady"],
            # engine seconds per second over the span: unlike tasks/s it does not depend on which tasks a run
            # did (with 2 workers `max_minima` may open other minima, whose strings can be much slower)
            "work_rate_span": busy / span_s if span_s else None,
            "tasks_per_worker": rates["tasks_per_worker"],
            "saddles": r.n_saddles, "busy_s": busy, "db_s": db, "tasks_per_s": done / r.wall_s if r.wall_s > 0 else None,
            "busy_s_per_task": busy / done if done else None, "db_s_per_task": db / done if done else None,
            "failed_attempts": sum(s.failed_attempts for s in r.summaries),
            # wall time not spent in tasks or transactions by the average worker: spawn, imports, numba cache
            # load, the first minimum's descent, and waiting for work at the end
            "overhead_s": r.wall_s - (busy + db) / workers}


def measure(quick: bool) -> tuple[list[dict], dict]:
    """Alternating 1- and 2-worker explorations of paper24: the runs, and 2/1 ratios of the span, steady and
    wall-clock rates and of the busy and database time per task."""
    repeats = 1 if quick else 3
    max_minima = 3 if quick else 12
    rows = []
    with tempfile.TemporaryDirectory(prefix="hydra-bench-workers-") as d:
        for rep in range(repeats):
            for k in (1, 2):
                log(f"[workers] repeat {rep}, {k} worker(s)")
                rows.append({"repeat": rep, "max_minima": max_minima, **_explore_once(k, max_minima, d, f"r{rep}w{k}")})
    one = [r for r in rows if r["workers"] == 1]
    two = [r for r in rows if r["workers"] == 2]
    ratios = {key: ratio_spread([r[key] for r in two], [r[key] for r in one])
              for key in ("tasks_per_s_span", "tasks_per_s_steady", "tasks_per_s", "busy_s_per_task", "db_s_per_task",
                          "work_rate_span")}
    return rows, ratios


def run(quick: bool = False, out_dir=None) -> dict:
    ceiling = [cpu_ceiling(6 if quick else 24) for _ in range(1 if quick else 3)]
    rows, ratios = measure(quick)
    max_minima = rows[0]["max_minima"]
    one = [r for r in rows if r["workers"] == 1]
    t_task = float(np.median([r["busy_s_per_task"] for r in one]))
    t_db = float(np.median([r["db_s_per_task"] for r in one]))
    cores = os.cpu_count() or 1
    result = {
        "benchmark": "workers", "quick": quick, "system": "paper24", "method": "fast", "max_minima": max_minima,
        "runs": rows,
        "cpu_ceiling_2_over_1": spread(ceiling),
        # span rate (first to last task completion) is the headline; steady excludes ramp-up and drain; the
        # plain wall-clock rate includes spawning and imports
        "speedup_2_over_1": ratios["tasks_per_s_span"],
        "speedup_2_over_1_steady": ratios["tasks_per_s_steady"],
        "speedup_2_over_1_wall": ratios["tasks_per_s"],
        "work_rate_2_over_1": ratios["work_rate_span"],
        "busy_per_task_2_over_1": ratios["busy_s_per_task"],
        "db_per_task_2_over_1": ratios["db_s_per_task"],
        "model": {"t_task_s": t_task, "t_db_s": t_db, "cores": cores,
                  "projection": projection(t_task, t_db, cores=cores),
                  "description": "exact MVA: k workers, delay station t_task (one core each), one FCFS database server t_db"},
        "loadavg_during": spread([os.getloadavg()[0]]),
    }
    write_json(result, "workers.json", out_dir)
    return result


def table(result: dict) -> str:
    from .common import fmt

    head = ["workers", "repeat", "wall s", "tasks", "tasks/s (span)", "tasks/s (steady)", "tasks/s (wall)",
            "busy s/task", "db s/task", "work rate", "start-up/idle s"]
    rows = [[r["workers"], r["repeat"], r["wall_s"], r["tasks_done"], r["tasks_per_s_span"], r["tasks_per_s_steady"],
             r["tasks_per_s"], r["busy_s_per_task"], r["db_s_per_task"], r.get("work_rate_span"), r["overhead_s"]]
            for r in result["runs"]]
    s, st, c = result["speedup_2_over_1"], result["speedup_2_over_1_steady"], result["cpu_ceiling_2_over_1"]
    text = markdown_table(head, rows)
    text += (f"\n\nMeasured 2 / 1 workers throughput (first to last completion): median {fmt(s['median'])} "
             f"(min-max {fmt(s['min'])}-{fmt(s['max'])}); while both work: median {fmt(st['median'])}; "
             f"wall clock incl. start-up: {fmt(result['speedup_2_over_1_wall']['median'])}. "
             f"The machine's own ceiling (two processes climbing, no database): median {fmt(c['median'])} "
             f"(min-max {fmt(c['min'])}-{fmt(c['max'])}). Busy s per task 2/1: "
             f"{fmt(result['busy_per_task_2_over_1']['median'])}; engine work rate (engine s per s of span, "
             f"independent of which tasks a run did) 2/1: median {fmt(result['work_rate_2_over_1']['median'])} "
             f"(min-max {fmt(result['work_rate_2_over_1']['min'])}-{fmt(result['work_rate_2_over_1']['max'])}). "
             f"Tasks per run: {sorted({r['tasks_done'] for r in result['runs']})}.")
    m = result["model"]
    text += f"\n\nModel (t_task = {fmt(m['t_task_s'])} s, t_db = {fmt(m['t_db_s'])} s per task):\n\n"
    text += markdown_table(["workers", "tasks/s (k cores)", "speedup", "DB contention", f"tasks/s ({m['cores']} cores)"],
                           [[p["workers"], p["tasks_per_s"], p["speedup"], p["contention"], p["tasks_per_s_cores_limited"]]
                            for p in m["projection"]])
    return text


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    print(table(run(quick=args.quick, out_dir=args.out)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

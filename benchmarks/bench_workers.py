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


def _explore_once(workers: int, max_minima: int, directory: str, tag: str) -> dict:
    from hydra_db.explore import explore
    from hydra_db.params import HSMParams
    from hydra_db.systems import get_system

    url = f"sqlite:///{Path(directory) / f'{tag}.db'}"
    r = explore(url, get_system("paper24"), HSMParams(method="fast"), workers=workers, max_minima=max_minima)
    done = sum(s.done for s in r.summaries)
    busy = sum(s.busy_s for s in r.summaries)
    db = sum(s.db_s for s in r.summaries)
    return {"workers": workers, "finished": r.finished, "wall_s": r.wall_s, "tasks_done": done, "minima": r.n_minima,
            "saddles": r.n_saddles, "busy_s": busy, "db_s": db, "tasks_per_s": done / r.wall_s if r.wall_s > 0 else None,
            "busy_s_per_task": busy / done if done else None, "db_s_per_task": db / done if done else None,
            "failed_attempts": sum(s.failed_attempts for s in r.summaries),
            # wall time not spent in tasks or transactions by the average worker: spawn, imports, numba cache
            # load, the first minimum's descent, and waiting for work at the end
            "overhead_s": r.wall_s - (busy + db) / workers}


def run(quick: bool = False, out_dir=None) -> dict:
    repeats = 1 if quick else 2
    max_minima = 2 if quick else 5
    rows = []
    with tempfile.TemporaryDirectory(prefix="hydra-bench-workers-") as d:
        for rep in range(repeats):
            for k in (1, 2):
                log(f"[workers] repeat {rep}, {k} worker(s)")
                rows.append({"repeat": rep, **_explore_once(k, max_minima, d, f"r{rep}w{k}")})
    one = [r for r in rows if r["workers"] == 1]
    two = [r for r in rows if r["workers"] == 2]
    t_task = float(np.median([r["busy_s_per_task"] for r in one]))
    t_db = float(np.median([r["db_s_per_task"] for r in one]))
    cores = os.cpu_count() or 1
    result = {
        "benchmark": "workers", "quick": quick, "system": "paper24", "method": "fast", "max_minima": max_minima,
        "runs": rows,
        "speedup_2_over_1": ratio_spread([r["tasks_per_s"] for r in two], [r["tasks_per_s"] for r in one]),
        "busy_per_task_2_over_1": ratio_spread([r["busy_s_per_task"] for r in two], [r["busy_s_per_task"] for r in one]),
        "db_per_task_2_over_1": ratio_spread([r["db_s_per_task"] for r in two], [r["db_s_per_task"] for r in one]),
        "model": {"t_task_s": t_task, "t_db_s": t_db, "cores": cores,
                  "projection": projection(t_task, t_db, cores=cores),
                  "description": "exact MVA: k workers, delay station t_task (one core each), one FCFS database server t_db"},
        "loadavg_during": spread([os.getloadavg()[0]]),
    }
    write_json(result, "workers.json", out_dir)
    return result


def table(result: dict) -> str:
    from .common import fmt

    head = ["workers", "repeat", "wall s", "tasks", "tasks/s", "busy s/task", "db s/task", "start-up/idle s"]
    rows = [[r["workers"], r["repeat"], r["wall_s"], r["tasks_done"], r["tasks_per_s"], r["busy_s_per_task"],
             r["db_s_per_task"], r["overhead_s"]] for r in result["runs"]]
    s = result["speedup_2_over_1"]
    text = markdown_table(head, rows)
    text += (f"\n\nMeasured 2 / 1 workers throughput: median {fmt(s['median'])} (min-max {fmt(s['min'])}-{fmt(s['max'])}); "
             f"busy s per task 2/1: {fmt(result['busy_per_task_2_over_1']['median'])} (CPU shared with other load).")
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

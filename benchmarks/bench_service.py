"""Service benchmarks: /status latency while two workers write, and graph streaming in bounded memory.

    /work/venv/bin/python benchmarks/bench_service.py [--minima 100000] [--requests 600] [--out benchmarks/results/service.json]

The database is synthetic: rows written straight through the store's ORM tables (a real exploration of 10^5
minima would take hours). Its shape follows the store's conventions: the paper2d system, one saddle per new
minimum joining it to an earlier one (a random tree plus 10 % extra links), an edge and a 10-image half-path
per saddle end, a string attempt per saddle and 24 tasks per explored minimum.

1. ``/status`` p50/p99 over real HTTP (uvicorn in a subprocess, one keep-alive client), first idle, then
   while two writer processes each commit a new minimum + saddle + 2 edges + 2 paths + attempt + tasks
   every few milliseconds through ``Database.write`` (BEGIN IMMEDIATE, like workers).
2. ``/graph?format=json|graphml`` streamed to /dev/null from the same server: bytes, seconds and the growth
   of the server's peak RSS (VmHWM) over its RSS before the export.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import socket
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


def build_synthetic_db(url: str, n_minima: int, seed: int = 0, n_images: int = 10, batch: int = 5000) -> int:
    """Fill a new database with a synthetic paper2d-shaped exploration of ``n_minima`` minima; returns the run id."""
    from sqlalchemy import insert

    from hydra_db.params import HSMParams
    from hydra_db.store import open_db
    from hydra_db.store.arrays import to_bytes
    from hydra_db.store.models import Edge, Minimum, Path, Run, Saddle, StringAttempt, Task
    from hydra_db.systems import get_system

    rng = np.random.default_rng(seed)
    system = get_system("paper2d")
    params = HSMParams()
    db = open_db(url, create=True)

    def add_run(s):
        run = Run(system_name=system.name, system_spec=json.loads(json.dumps(system.spec())), params=json.loads(json.dumps(params.to_dict())),
                  method=params.method, seed=seed, code_version="bench", state="running", explore_order="bfs",
                  energy_window_min=1e-6, energy_window_sad=1e-6, n_opened=0)
        s.add(run)
        s.flush()
        return run.id

    run_id = db.write(add_run)
    coords = rng.uniform(-3, 3, size=(n_minima, 2))
    energy = system.potential.energy_batch(coords)
    parents = np.concatenate([[0], [rng.integers(0, i) for i in range(1, n_minima)]])
    extra = rng.integers(0, n_minima, size=(n_minima // 10, 2))
    links = [(i, int(parents[i])) for i in range(1, n_minima)] + [(int(a), int(b)) for a, b in extra if a != b]
    explored = n_minima // 3
    for start in range(0, n_minima, batch):
        stop = min(n_minima, start + batch)
        rows = [dict(id=i + 1, run_id=run_id, energy=float(energy[i]), coords=to_bytes(coords[i]), n_particles=1, dim=2,
                     content_key=i, contact_hash="0" * 16, n_rattlers=0, eigenvalues=to_bytes([1.0, 2.0]), n_negative=0,
                     n_zero=0, grad_max=1e-11, depth=0, explore_state="explored" if i < explored else "new", climbs_left=0)
                for i in range(start, stop)]
        db.write(lambda s: s.execute(insert(Minimum), rows))
    edge_id = path_id = 0
    for start in range(0, len(links), batch):
        saddles, edges, paths, attempts = [], [], [], []
        for k in range(start, min(len(links), start + batch)):
            a, b = links[k]
            xs = (coords[a] + coords[b]) / 2
            es = float(max(energy[a], energy[b]) + rng.uniform(0.1, 1.0))
            sid = k + 1
            saddles.append(dict(id=sid, run_id=run_id, energy=es, coords=to_bytes(xs), n_particles=1, dim=2,
                                contact_hash="0" * 16, n_rattlers=0, eigenvalues=to_bytes([-1.0, 1.0]), n_negative=1, n_zero=0,
                                grad_max=1e-11, found_from_minimum_id=a + 1, descent_state="done", descent_minimum_id=b + 1))
            for m, half in ((a, "climb"), (b, "descent")):
                edge_id += 1
                path_id += 1
                edges.append(dict(id=edge_id, run_id=run_id, minimum_id=m + 1, saddle_id=sid, barrier=es - float(energy[m])))
                img = np.linspace(coords[m], xs, n_images)
                paths.append(dict(id=path_id, run_id=run_id, minimum_id=m + 1, saddle_id=sid, half=half, images=to_bytes(img),
                                  energies=to_bytes(system.potential.energy_batch(img)), n_images=n_images))
            attempts.append(dict(run_id=run_id, minimum_id=a + 1, string_index=k, seed=k, outcome="new_saddle", saddle_id=sid,
                                 status="converged", steps=100, grad_calls=1000, wall_s=0.01))

        def write(s):
            s.execute(insert(Saddle), saddles)
            s.execute(insert(Edge), edges)
            s.execute(insert(Path), paths)
            s.execute(insert(StringAttempt), attempts)
        db.write(write)
    for start in range(0, explored, batch // 24):
        tasks = [dict(run_id=run_id, kind="climb", task_key=f"climb:{m + 1}:{j}", minimum_id=m + 1, string_index=j, seed=j,
                      state="done", priority=1) for m in range(start, min(explored, start + batch // 24)) for j in range(24)]
        db.write(lambda s: s.execute(insert(Task), tasks))
    db.dispose()
    return run_id


def _writer(url: str, run_id: int, worker: int, stop_at: float, counter, pause_s: float) -> None:
    """A stand-in worker: commits one new minimum with its saddle, edges, paths, attempt and tasks at a time."""
    from sqlalchemy import func, select

    from hydra_db.store import open_db
    from hydra_db.store.arrays import to_bytes
    from hydra_db.store.models import Edge, Minimum, Path, Saddle, StringAttempt, Task

    rng = np.random.default_rng(1000 + worker)
    db = open_db(url)
    n = 0
    while time.time() < stop_at:
        def commit(s):
            top = s.execute(select(func.max(Minimum.id))).scalar()
            x = rng.uniform(-3, 3, 2)
            m = Minimum(run_id=run_id, energy=float(rng.uniform(-2, 2)), coords=to_bytes(x), n_particles=1, dim=2,
                        content_key=int(rng.integers(1 << 40)), contact_hash="0" * 16, explore_state="new")
            s.add(m)
            s.flush()
            other = int(rng.integers(1, top + 1))
            sad = Saddle(run_id=run_id, energy=m.energy + 0.5, coords=to_bytes(x + 0.1), n_particles=1, dim=2,
                         contact_hash="0" * 16, n_negative=1, found_from_minimum_id=other, descent_state="done",
                         descent_minimum_id=m.id)
            s.add(sad)
            s.flush()
            for mid in (other, m.id):
                s.add(Edge(run_id=run_id, minimum_id=mid, saddle_id=sad.id, barrier=0.5))
                img = np.tile(x, (10, 1))
                s.add(Path(run_id=run_id, minimum_id=mid, saddle_id=sad.id, half="climb", images=to_bytes(img),
                           energies=to_bytes(np.zeros(10)), n_images=10))
            s.add(StringAttempt(run_id=run_id, minimum_id=other, string_index=1_000_000 + sad.id, seed=0, outcome="new_saddle",
                                saddle_id=sad.id))
            s.add(Task(run_id=run_id, kind="descend", task_key=f"bench:{sad.id}", saddle_id=sad.id, state="done"))
        db.write(commit)
        n += 1
        with counter.get_lock():
            counter.value += 1
        time.sleep(pause_s)
    db.dispose()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rss_kb(pid: int) -> dict[str, int]:
    out = {}
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith(("VmRSS", "VmHWM")):
                key, value = line.split(":")
                out[key] = int(value.split()[0])
    return out


def _reset_hwm(pid: int) -> bool:
    """Reset the peak-RSS counter (Linux clear_refs 5); False when not permitted."""
    try:
        with open(f"/proc/{pid}/clear_refs", "w") as fh:
            fh.write("5")
        return True
    except OSError:
        return False


def _latencies(client, path: str, n: int, pause_s: float = 0.01) -> tuple[list[float], list[dict]]:
    """Wall time of ``n`` sequential GETs (a dashboard-like client with a short think time) and the bodies."""
    times, bodies = [], []
    for _ in range(n):
        t0 = time.perf_counter()
        r = client.get(path)
        times.append((time.perf_counter() - t0) * 1000)
        r.raise_for_status()
        bodies.append(r.json())
        time.sleep(pause_s)
    return times, bodies


def _summary(measured: tuple[list[float], list[dict]]) -> dict[str, float]:
    ms, bodies = measured
    a = np.asarray(ms)
    out = {"n": int(a.size), "p50_ms": float(np.percentile(a, 50)), "p90_ms": float(np.percentile(a, 90)),
           "p99_ms": float(np.percentile(a, 99)), "max_ms": float(a.max())}
    if bodies and "age_s" in bodies[0]:
        ages = np.array([b["age_s"] for b in bodies])
        cost = np.array([b["compute_ms"] for b in bodies])
        out.update(snapshot_age_p50_s=float(np.median(ages)), snapshot_age_max_s=float(ages.max()),
                   count_compute_ms_median=float(np.median(cost)), count_compute_ms_max=float(cost.max()))
    return out


def main(argv=None) -> int:
    import httpx

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minima", type=int, default=100_000)
    ap.add_argument("--requests", type=int, default=600)
    ap.add_argument("--writers", type=int, default=2)
    ap.add_argument("--out", default=os.path.join(HERE, "results", "service.json"))
    ap.add_argument("--workdir", default=None, help="where the database goes (default: a temporary directory)")
    ap.add_argument("--reuse", action="store_true", help="use the database already in --workdir")
    args = ap.parse_args(argv)

    workdir = args.workdir or tempfile.mkdtemp(prefix="bench_service_")
    url = f"sqlite:///{os.path.join(workdir, 'bench.db')}"
    t0 = time.time()
    if args.reuse and os.path.exists(os.path.join(workdir, "bench.db")):
        run_id, build_s = 1, None
    else:
        run_id = build_synthetic_db(url, args.minima)
        build_s = time.time() - t0
    db_bytes = os.path.getsize(os.path.join(workdir, "bench.db"))
    print(f"database: {args.minima} minima, {db_bytes / 1e6:.0f} MB (build {build_s} s)", flush=True)

    port = _free_port()
    server = subprocess.Popen([sys.executable, "-m", "hydra_db", "serve", "--db", url, "--port", str(port), "--log-level", "warning"],
                              cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    result: dict = {"minima": args.minima, "database_mb": db_bytes / 1e6, "build_s": build_s, "backend": "sqlite",
                    "cpu_count": os.cpu_count(), "synthetic": True}
    try:
        base = f"http://127.0.0.1:{port}"
        with httpx.Client(base_url=base, timeout=60) as client:
            for _ in range(200):
                try:
                    if client.get("/health").status_code == 200:
                        break
                except httpx.TransportError:
                    time.sleep(0.1)
            status_path = f"/runs/{run_id}/status"
            result["minima_at_start"] = client.get(status_path).json()["minima"]["total"]
            _latencies(client, status_path, 20)  # warm up: pool, page cache
            idle = _summary(_latencies(client, status_path, args.requests))
            print("idle /status", idle, flush=True)

            ctx = mp.get_context("spawn")
            # flat out: each writer commits as fast as SQLite lets it (a stress far above real workers, whose
            # commits are seconds apart); paced: a commit every 100 ms per writer
            for label, pause_s in (("status_under_write_flat_out", 0.002), ("status_under_write_paced_100ms", 0.1)):
                counter = ctx.Value("i", 0)
                stop_at = time.time() + 3600
                writers = [ctx.Process(target=_writer, args=(url, run_id, w, stop_at, counter, pause_s))
                           for w in range(args.writers)]
                for w in writers:
                    w.start()
                time.sleep(3.0)  # let them start committing
                c0, t_load = counter.value, time.time()
                loaded = _summary(_latencies(client, status_path, args.requests))
                commits = counter.value - c0
                load_s = time.time() - t_load
                for w in writers:
                    w.terminate()
                for w in writers:
                    w.join()
                loaded["writers"] = args.writers
                loaded["writer_commits_per_s"] = commits / load_s
                print(label, loaded, flush=True)
                result[label] = loaded
            result["status_idle"] = idle
            result["status_p99_target_ms"] = 20.0
            result["load_average_1min_at_end"] = os.getloadavg()[0]

            exports = {}
            for fmt in ("json", "graphml"):
                before = _rss_kb(server.pid)
                reset = _reset_hwm(server.pid)
                t1 = time.time()
                size = 0
                with client.stream("GET", f"/runs/{run_id}/graph", params={"format": fmt}) as r:
                    r.raise_for_status()
                    for chunk in r.iter_bytes():
                        size += len(chunk)
                seconds = time.time() - t1
                after = _rss_kb(server.pid)
                peak = after["VmHWM"] if reset else max(after["VmHWM"], before["VmHWM"])
                exports[fmt] = {"bytes": size, "seconds": seconds, "rss_before_mb": before["VmRSS"] / 1024,
                                "peak_rss_mb": peak / 1024, "peak_growth_mb": (peak - before["VmRSS"]) / 1024,
                                "hwm_reset": reset}
                print(f"graph {fmt}", exports[fmt], flush=True)
            result["graph_export"] = exports

            # what the dashboard asks for besides /status, at this size (sequential, idle database). The network
            # and disconnectivity views are cached for 5 s: `first_ms` is the computation, `median_ms` mostly hits.
            others = {}
            for name, path in (("network_2000_basin", f"/runs/{run_id}/network"),
                               ("disconnectivity_2000_basin", f"/runs/{run_id}/disconnectivity"),
                               ("minima_page_100_by_energy", f"/runs/{run_id}/minima?limit=100&emin=0.5"),
                               ("minimum_detail", f"/runs/{run_id}/minima/{args.minima // 2}"),
                               ("path_mep", f"/runs/{run_id}/paths/1000"),
                               ("route_minimax", f"/runs/{run_id}/route?source=1&target={args.minima}")):
                ms, _ = _latencies(client, path, 10 if "route" in name else 30)
                others[name] = {"first_ms": float(ms[0]), "median_ms": float(np.median(ms)), "max_ms": float(np.max(ms))}
                print(name, others[name], flush=True)
            result["other_endpoints"] = others

    finally:
        server.terminate()
        server.wait(timeout=20)
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as fh:
        json.dump(result, fh, indent=2)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

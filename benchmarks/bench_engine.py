"""paper vs fast, side by side on paper24 from the same initial strings.

    python -m benchmarks.bench_engine [--n-strings 12] [--repeats 3] [--out DIR]

Per method: wall and CPU time per verified, linked saddle (climb + verification + link check + the descent from
the saddle to the next minimum; failed strings' time is charged to the saddles found), gradient (image) calls
per saddle, max |grad V| at the saddles, with the median over repeats; the agreement rate (fast saddle within
1e-2 of the paper saddle, over strings where the paper string gave a linked index-1 saddle); gradient-kernel
microseconds per image (batched); the time of the first climb in a fresh process (numba disk cache warm).
Strings are interleaved paper, fast, paper, fast, ... so a noisy neighbour hits both methods alike.
Writes benchmarks/results/engine.json.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

from benchmarks.common import log, markdown_table, prepared, ratio_spread, spread, write_json

SAME_SADDLE = 1e-2


def run_string(potential, x_min, params, seed):
    from hydra_db.engine import climb, descend_from_saddle

    w0, c0 = time.perf_counter(), time.process_time()
    c = climb(potential, x_min, params, seed)
    d = descend_from_saddle(potential, c.saddle, x_min, params, c.unstable_mode) if c.success else None
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    return {
        "seed": seed, "status": c.status, "linked": bool(c.success), "saddle": c.saddle, "energy": c.energy,
        "grad_max": c.grad_max, "wall_s": wall, "cpu_s": cpu,
        "grad_calls": c.grad_calls + (d.grad_calls if d is not None else 0),
        "descent_status": None if d is None else d.status,
        "integrate_s": c.timings.get("integrate_s"), "refine_s": c.timings.get("refine_s"),
        "link_s": c.timings.get("link_s"),
        "descent_s": None if d is None else d.wall_s, "climb_steps": c.climb_steps, "refine_steps": c.refine_steps,
    }


def per_saddle(records):
    n = sum(r["linked"] for r in records)
    if n == 0:
        return {"n_linked": 0}
    return {
        "n_linked": n, "n_strings": len(records),
        "wall_s_per_saddle": sum(r["wall_s"] for r in records) / n,
        "cpu_s_per_saddle": sum(r["cpu_s"] for r in records) / n,
        "grad_calls_per_saddle": sum(r["grad_calls"] for r in records) / n,
        # the link check is this project's addition (the authors' code has none): its share, to subtract
        "link_wall_s_per_saddle": sum(r["link_s"] or 0.0 for r in records) / n,
    }


def kernel_us_per_image(potential, x_min, batches=(1, 10, 100, 1000)):
    fn, args = potential.numba_kernel()
    rng = np.random.default_rng(0)
    out = {}
    for m in batches:
        X = np.ascontiguousarray(x_min[None, :] + 0.01 * rng.standard_normal((m, x_min.size)))
        E, G = np.empty(m), np.empty_like(X)
        fn(X, E, G, args)
        inner = max(1, 20000 // m)
        best = []
        for _ in range(5):
            t0 = time.perf_counter()
            for _ in range(inner):
                fn(X, E, G, args)
            best.append((time.perf_counter() - t0) / (inner * m) * 1e6)
        out[str(m)] = spread(best)
    return out


FIRST_CALL = """
import time; t0 = time.perf_counter()
from hydra_db.engine import climb, descend, descend_from_saddle
from hydra_db.params import HSMParams
from hydra_db.systems import get_system
s = get_system("paper24"); p = HSMParams(method="{method}")
t1 = time.perf_counter(); m = descend(s.potential, s.start, p.replace(method="fast"))
t2 = time.perf_counter(); c = climb(s.potential, m.x, p, 3)
t3 = time.perf_counter(); c = climb(s.potential, m.x, p, 3)
t4 = time.perf_counter()
print(t1 - t0, t2 - t1, t3 - t2, t4 - t3)
"""


def first_call_times(method, cold=False):
    """Times in a fresh process; ``cold``: with an empty numba cache directory, so every kernel compiles."""
    env = dict(os.environ)
    with tempfile.TemporaryDirectory() as cache:
        if cold:
            env["NUMBA_CACHE_DIR"] = cache
        proc = subprocess.run([sys.executable, "-c", FIRST_CALL.format(method=method)], capture_output=True,
                              text=True, timeout=900, env=env)
    if proc.returncode != 0:
        return {"error": proc.stderr[-500:]}
    imp, desc, first, second = (float(v) for v in proc.stdout.split())
    return {"import_s": imp, "first_descend_s": desc, "first_climb_s": first, "second_climb_s": second}


def main(argv=None) -> int:
    from hydra_db.params import HSMParams

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n-strings", type=int, default=12)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed-offset", type=int, default=0)
    ap.add_argument("--out", default=None, help="output directory (default benchmarks/results)")
    args = ap.parse_args(argv)

    bench = prepared("paper24")
    pot, x_min = bench.system.potential, bench.x_min
    methods = {"paper": HSMParams(method="paper"), "fast": HSMParams(method="fast")}
    seeds = list(range(args.seed_offset, args.seed_offset + args.n_strings))
    for params in methods.values():  # warm up: load the cached compiled loops for this kernel
        run_string(pot, x_min, params, seeds[0])

    repeats = []
    for r in range(args.repeats):
        recs = {name: [] for name in methods}
        for seed in seeds:
            for name, params in methods.items():
                recs[name].append(run_string(pot, x_min, params, seed))
        repeats.append(recs)
        log(f"repeat {r}: " + ", ".join(f"{k} {per_saddle(v).get('cpu_s_per_saddle', float('nan')):.4f} s/saddle"
                                        for k, v in recs.items()))

    first = repeats[0]
    compared = agree = 0
    rows = []
    for p_rec, f_rec in zip(first["paper"], first["fast"]):
        dist = float(np.linalg.norm(pot.displacement(p_rec["saddle"], f_rec["saddle"])))
        if p_rec["linked"]:
            compared += 1
            agree += bool(f_rec["linked"] and dist < SAME_SADDLE)
        rows.append([p_rec["seed"], p_rec["status"], f_rec["status"], dist, p_rec["grad_max"], f_rec["grad_max"],
                     p_rec["wall_s"], f_rec["wall_s"]])

    summary = {}
    for name in methods:
        stats = [per_saddle(rep[name]) for rep in repeats]
        linked = [rec for rep in repeats for rec in rep[name] if rec["linked"]]
        summary[name] = {
            "per_repeat": stats,
            "wall_s_per_saddle": spread([s.get("wall_s_per_saddle") for s in stats]),
            "cpu_s_per_saddle": spread([s.get("cpu_s_per_saddle") for s in stats]),
            "grad_calls_per_saddle": spread([s.get("grad_calls_per_saddle") for s in stats]),
            "grad_max_at_saddle": spread([rec["grad_max"] for rec in linked]),
            "breakdown_s": {k: spread([rec[k] for rec in linked]) for k in ("integrate_s", "refine_s", "link_s", "descent_s")},
            "climb_steps": spread([rec["climb_steps"] for rec in linked]),
        }
    ratios = {
        unit: ratio_spread([per_saddle(rep["paper"]).get(f"{unit}_s_per_saddle") for rep in repeats],
                           [per_saddle(rep["fast"]).get(f"{unit}_s_per_saddle") for rep in repeats])
        for unit in ("wall", "cpu")
    }

    def without_link(rep, name):
        s = per_saddle(rep[name])
        return s["wall_s_per_saddle"] - s["link_wall_s_per_saddle"] if s.get("n_linked") else None

    # the authors' workflow (climb + descent, no link check) for paper against the full fast method
    ratios["wall_paper_without_link_check"] = ratio_spread([without_link(rep, "paper") for rep in repeats],
                                                           [per_saddle(rep["fast"]).get("wall_s_per_saddle")
                                                            for rep in repeats])
    result = {
        "system": "paper24", "n_strings": args.n_strings, "repeats": args.repeats, "seeds": seeds,
        "params": {name: p.to_dict() for name, p in methods.items()},
        "methods": summary,
        "speedup_paper_over_fast": ratios,
        "agreement": {"compared": compared, "same_saddle": agree, "rate": agree / compared if compared else None,
                      "tolerance": SAME_SADDLE},
        "kernel_us_per_image": kernel_us_per_image(pot, x_min),
        "first_call_in_new_process": {name: first_call_times(name) for name in methods},
        "first_call_in_new_process_cold_numba_cache": first_call_times("fast", cold=True),
        "strings_repeat0": [{"seed": r[0], "paper_status": r[1], "fast_status": r[2], "saddle_distance": r[3],
                             "paper_grad_max": r[4], "fast_grad_max": r[5], "paper_wall_s": r[6], "fast_wall_s": r[7]}
                            for r in rows],
    }
    path = write_json(result, "engine.json", args.out)
    print(markdown_table(["seed", "paper", "fast", "|dx|", "paper |g|", "fast |g|", "paper s", "fast s"], rows))
    print()
    print(markdown_table(
        ["method", "wall s/saddle", "cpu s/saddle", "grad calls/saddle", "median |g| at saddle"],
        [[name, s["wall_s_per_saddle"]["median"], s["cpu_s_per_saddle"]["median"],
          s["grad_calls_per_saddle"]["median"], s["grad_max_at_saddle"]["median"]] for name, s in summary.items()]))
    print(f"\nspeed-up paper/fast per verified linked saddle: wall {ratios['wall']['median']:.1f}x, "
          f"cpu {ratios['cpu']['median']:.1f}x (paper without its link check: wall "
          f"{ratios['wall_paper_without_link_check']['median']:.1f}x); agreement {agree}/{compared}")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

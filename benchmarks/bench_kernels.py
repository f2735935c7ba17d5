"""Kernel throughput: nanoseconds per energy+gradient of one image, all pairs against the cell list.

    /work/venv/bin/python -m benchmarks.bench_kernels [--quick]

For each N the same radii, box and configuration are evaluated by two ``SoftDisks`` that differ only in
``neighbor`` ("all_pairs" / "cells"), through their nopython kernels (``numba_kernel()``, as the engine's
compiled loops call them), batched as a string of ``m`` images (the engine's call pattern), timed
interleaved (all pairs, cells, all pairs, ...) so both see the same machine load. N = 24 is paper24; the
others are ``get_system("disks", n=N, phi=0.9)`` random packings (uniform random positions, so the contact
count per particle is that of a compressed jammed packing, ~4-6). The scaling exponent is the least-squares
slope of log(time) against log(N) over N >= 256.
"""

from __future__ import annotations

import argparse

import numpy as np

from .common import RESULTS_DIR, ROOT, loglog_slope, log, markdown_table, side_by_side, write_json

SIZES = (24, 64, 256, 1024, 4096)
QUICK_SIZES = (24, 256, 1024)
IMAGES = 10
FIT_MIN_N = 256


def _system(n: int):
    from hydra_db.systems import get_system

    return get_system("paper24") if n == 24 else get_system("disks", n=n, phi=0.9, seed=0)


def kernel_case(n: int, repeats: int, images: int = IMAGES, seed: int = 0) -> dict:
    """ns per image-gradient for all pairs and cells at one N, and the largest energy difference between them."""
    from hydra_db.potentials.softdisks import SoftDisks

    system = _system(n)
    base = system.potential
    pots = {method: SoftDisks(base.radii, base.box, boundary=base.boundary, alpha=base.alpha, epsilon=base.epsilon,
                              pinned=list(base.pinned), neighbor=method)
            for method in ("all_pairs", "cells")}
    rng = np.random.default_rng(seed)
    # a string-like batch: the start plus small random displacements (0.1 small radius)
    X = system.start[None, :] + 0.1 * float(base.radii.min()) * rng.standard_normal((images, base.ndof))
    outs = {k: (np.empty(images), np.empty_like(X)) for k in pots}
    kernels = {k: p.numba_kernel() for k, p in pots.items()}
    for k, (fn, args) in kernels.items():
        fn(X, outs[k][0], outs[k][1], args)  # compile / warm
    e_all, g_all = (a.copy() for a in outs["all_pairs"])
    e_cell, g_cell = outs["cells"]
    # aim each timing at ~20 ms so timer resolution and call overhead do not matter
    # the engine's loops call the nopython kernel directly, so that is what is timed (no Python wrapper)
    fns = {k: (lambda fn=fn, args=args, o=outs[k]: fn(X, o[0], o[1], args)) for k, (fn, args) in kernels.items()}
    t_one = max(1e-7, _quick_time(fns["all_pairs"]))
    inner = int(max(1, min(2000, 0.02 / t_one)))
    timing = side_by_side(fns, repeats=repeats, inner=inner)
    n_pairs_contact = int(base.contact_pairs(system.start).shape[0])
    per_image = {k: v["median"] / images * 1e9 for k, v in timing["times_s"].items()}
    return {
        "n": n,
        "images": images,
        "uses_cells_auto": bool(base.uses_cells),
        "cells_possible": bool(pots["cells"].uses_cells),
        "contacts_at_start": n_pairs_contact,
        "ns_per_gradient": per_image,
        "ns_per_gradient_iqr": {k: [v["q1"] / images * 1e9, v["q3"] / images * 1e9] for k, v in timing["times_s"].items()},
        "cells_over_all_pairs": timing["ratios_vs_all_pairs"]["cells"],
        "max_energy_diff": float(np.max(np.abs(e_all - e_cell))),
        "max_energy_rel_diff": float(np.max(np.abs(e_all - e_cell) / np.maximum(1.0, np.abs(e_all)))),
        "max_gradient_diff": float(np.max(np.abs(g_all - g_cell))),
        "repeats": repeats,
        "inner": inner,
    }


def _quick_time(fn) -> float:
    import time

    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def run(quick: bool = False, out_dir=None, sizes=None, repeats: int | None = None) -> dict:
    sizes = tuple(sizes or (QUICK_SIZES if quick else SIZES))
    repeats = repeats or (5 if quick else 9)
    cases = []
    for n in sizes:
        log(f"[kernels] N = {n}")
        cases.append(kernel_case(n, repeats))
    fit = {}
    for method in ("all_pairs", "cells"):
        pts = [(c["n"], c["ns_per_gradient"][method]) for c in cases if c["n"] >= FIT_MIN_N
               and (method == "all_pairs" or c["cells_possible"])]
        fit[method] = loglog_slope([p[0] for p in pts], [p[1] for p in pts])
    log("[kernels] string memory")
    # from the packing's start configuration (not a minimum): at N = 4096 that string runs away in its first
    # step, so the allocation count is taken at 24 (all pairs) and 1024 (cells)
    memory = [string_memory(n) for n in (24, 1024)]
    result = {"benchmark": "kernels", "quick": quick, "fit_min_n": FIT_MIN_N, "scaling_exponent": fit, "cases": cases,
              "string_memory": memory}
    write_json(result, "kernels.json", out_dir)
    _plot(result, out_dir)
    return result


def _allocations_of_two_calls(string, advance) -> tuple[list[int], list[int], list[int], int]:
    """Steps taken, NRT allocations and return codes of two calls ``advance(string, total_steps)`` that take the
    string STEPS_A, then STEPS_B steps further (after a warm-up call of 2 steps), and the peak-RSS growth (kB)
    over those two calls."""
    import resource

    from numba.core.runtime import rtsys

    advance(string, 2)  # compile / load from cache
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    steps, allocs, codes = [int(string.steps)], [rtsys.get_allocation_stats().alloc], []
    for more in (STEPS_A, STEPS_B):
        codes.append(advance(string, steps[-1] + more))
        steps.append(int(string.steps))
        allocs.append(rtsys.get_allocation_stats().alloc)
    rss_growth = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0
    return [b - a for a, b in zip(steps, steps[1:])], [b - a for a, b in zip(allocs, allocs[1:])], codes, rss_growth


def _per_step(taken: list[int], calls: list[int]) -> float | None:
    """Allocations per step: the two calls differ only in their number of steps (None if they do not)."""
    return (calls[1] - calls[0]) / (taken[1] - taken[0]) if taken[1] > taken[0] else None


def _string_memory_child(n: int) -> dict:
    """In a process started with NUMBA_NRT_STATS=1: a climbing string of disks(n) stepped twice (STEPS_A, then
    STEPS_B more) by the paper method's compiled loop, then by the fast method's RKL1 loop; numba's runtime
    counts every allocation the loops make, so the difference per step is the inner loop's allocation rate.
    Also the string's own arrays and the RSS."""
    import resource

    from hydra_db.engine import ClimbingString, extension_end, initial_string
    from hydra_db.params import HSMParams

    system = _system(n)
    p = system.potential
    params = HSMParams(method="paper", tol_diff=1e-300)  # never "stopped moving": every step is taken
    x_end = extension_end(p, system.start, params, np.random.default_rng(0))

    def new_string(h: float):
        return ClimbingString(p, initial_string(p, system.start, x_end, params.n_images), params, h, float("inf"))

    string = new_string(params.dt * params.paper_grad_scale)
    taken, calls, codes, rss_growth = _allocations_of_two_calls(string, lambda s, total: s.run(total))
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    if taken[1] <= taken[0]:
        raise RuntimeError(f"the string stopped early (steps {taken}, codes {codes}): nothing measured")
    # the fast method's RKL1 loop (lambda_max = 1e3 only sets its stage count here)
    move_cap = 0.5 * params.dist_ext / (params.n_images - 1)
    rkl_taken, rkl_calls, _, _ = _allocations_of_two_calls(new_string(1e-3),
                                                        lambda s, total: s.run_rkl(total, 1e3, move_cap, 1.0))
    return {"n": n, "images": params.n_images, "steps": taken,
            "nrt_allocs_first_call": calls[0], "nrt_allocs_second_call": calls[1],
            "allocs_per_step": _per_step(taken, calls),
            "rkl_steps": rkl_taken, "rkl_allocs_per_step": _per_step(rkl_taken, rkl_calls),
            "string_array_bytes": int(string.X.nbytes + string.G.nbytes + string.E.nbytes),
            "peak_rss_growth_kb": int(rss_growth), "peak_rss_mb": rss1 / 1024.0}


STEPS_A, STEPS_B = 20, 220


def string_memory(n: int = 4096) -> dict:
    """Run _string_memory_child in a fresh interpreter with numba's allocation statistics switched on."""
    import json
    import os
    import subprocess
    import sys

    env = dict(os.environ, NUMBA_NRT_STATS="1")
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    proc = subprocess.run([sys.executable, "-m", "benchmarks.bench_kernels", "--memory-child", str(n)],
                          capture_output=True, text=True, env=env, timeout=1800)
    if proc.returncode != 0:
        return {"n": n, "status": "failed", "message": proc.stderr[-2000:]}
    return {"status": "ok", **json.loads(proc.stdout.strip().splitlines()[-1])}


def _plot(result: dict, out_dir=None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pathlib import Path

    fig, ax = plt.subplots(figsize=(5, 3.6))
    for method, marker in (("all_pairs", "o"), ("cells", "s")):
        n = [c["n"] for c in result["cases"]]
        t = [c["ns_per_gradient"][method] for c in result["cases"]]
        slope = result["scaling_exponent"][method]
        ax.loglog(n, t, marker=marker, label=f"{method} (slope {slope:.2f} for N>={FIT_MIN_N})" if slope else method)
    ax.set_xlabel("N particles")
    ax.set_ylabel("ns per energy+gradient (one image)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    out = Path(out_dir) if out_dir is not None else RESULTS_DIR
    fig.savefig(out / "kernels.png", dpi=120)
    plt.close(fig)


def table(result: dict) -> str:
    rows = []
    for c in result["cases"]:
        r = c["cells_over_all_pairs"]
        rows.append([c["n"], c["ns_per_gradient"]["all_pairs"], c["ns_per_gradient"]["cells"] if c["cells_possible"] else None,
                     r["median"] if c["cells_possible"] else None,
                     f"{r['min']:.2f}-{r['max']:.2f}" if c["cells_possible"] and r["min"] is not None else "-",
                     c["max_energy_rel_diff"]])
    head = ["N", "all pairs ns/grad", "cells ns/grad", "cells/all (median)", "cells/all (min-max)", "max rel dE"]
    exps = result["scaling_exponent"]
    text = markdown_table(head, rows)
    if exps["cells"] is not None and exps["all_pairs"] is not None:
        text += f"\n\nScaling exponent (N >= {FIT_MIN_N}): all pairs {exps['all_pairs']:.2f}, cells {exps['cells']:.2f}."
    for m in result.get("string_memory") or []:
        if m.get("status") != "ok":
            continue
        text += (f"\n\nString of N = {m['n']} disks ({m['images']} images, paper method, compiled loop): "
                 f"{m['allocs_per_step']:.3g} allocations per step in the inner loop (fast method's RKL1 loop: "
                 f"{'-' if m.get('rkl_allocs_per_step') is None else format(m['rkl_allocs_per_step'], '.3g')}) "
                 f"({m['nrt_allocs_first_call']} and {m['nrt_allocs_second_call']} per call of {m['steps'][0]} and "
                 f"{m['steps'][1]} steps), string arrays {m['string_array_bytes'] / 1e6:.2f} MB, "
                 f"peak RSS growth while stepping {m['peak_rss_growth_kb'] / 1024:.2f} MB.")
    big = next((c for c in result["cases"] if c["n"] == 4096), None)
    if big:
        text += (f"\n\nN = 4096: a 10-image string's X and G take {2 * 10 * 4096 * 2 * 8 / 1e6:.2f} MB "
                 "(2 x images x ndof float64); the dense free-DOF Hessian the fast method refines with would take "
                 f"{(2 * 4096) ** 2 * 8 / 1e6:.0f} MB.")
    return text


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", default=None)
    parser.add_argument("--memory-child", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.memory_child is not None:
        import json

        print(json.dumps(_string_memory_child(args.memory_child)))
        return 0
    print(table(run(quick=args.quick, out_dir=args.out)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

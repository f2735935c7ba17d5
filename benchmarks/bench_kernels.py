"""Kernel throughput: nanoseconds per energy+gradient of one image, for every neighbour method and for the kernel
as it was before the Verlet lists, side by side; and the CPU time of whole fast climbs before/after.

    /work/venv/bin/python -m benchmarks.bench_kernels [--quick]

For each case the same radii, box and configuration are evaluated by ``SoftDisks`` that differ only in
``neighbor`` ("all_pairs", "cells", "verlet_lists"), through their nopython kernels (``numba_kernel()``, as the
engine's compiled loops call them), batched as a string of ``m`` images (the engine's call pattern), timed
interleaved (one call of each method per round, median and quartiles over the rounds) in CPU time of this thread,
so a loaded machine slows every method alike and preemption is not counted. "before" is the kernel of
BASELINE_COMMIT (``git show``: a linked-cell list rebuilt per image, the auto choice of that code: all pairs up to
64 particles, else cells), compiled from that source in this process. "verlet" calls the same string again and
again, so its lists are reused (the steady state of a climb, where ~1 % of the rows rebuild: see the climb
case); "verlet_rebuild" invalidates every list before each call (the worst case: every row rebuilds). N = 24 is
paper24; 2-D cases are ``get_system("disks", n=N, phi=0.9)``, the 3-D one ``get_system("spheres", n=512,
phi=0.68)``: uniform random positions, so the contact count per particle is that of a compressed jammed packing.
The scaling exponent is the least-squares slope of log(time) against log(N) over 2-D N >= 256.

The climb case runs, in fresh processes, a descent of ``disks`` N = 1024 (phi 0.9, seed 0) and three fast climbs
from its minimum (``string_seed(1, i)``), once with this tree and once with BASELINE_COMMIT's (``git archive``),
alternating, after a warm-up on N = 128 that loads every compiled loop; it reports CPU time (time.process_time).
"""

from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from .common import RESULTS_DIR, ROOT, loglog_slope, log, markdown_table, side_by_side, write_json

# the last commit with the linked-cell kernel rebuilt per image and call (before issue 10's neighbour-list work)
BASELINE_COMMIT = "5bcbb61"
CASES = ((2, 24), (2, 64), (2, 256), (2, 1024), (2, 4096), (3, 512))
QUICK_CASES = ((2, 24), (2, 256), (2, 1024), (3, 512))
METHODS = ("before", "all_pairs", "cells", "verlet", "verlet_rebuild")
IMAGES = 10
FIT_MIN_N = 256
# all pairs is O(N^2): at 4096 one call of 10 images takes ~0.6 s, so fewer rounds there
ALL_PAIRS_MAX_N = 4096


def _system(dim: int, n: int):
    from hydra_db.systems import get_system

    if dim == 3:
        return get_system("spheres", n=n, phi=0.68, seed=0)
    return get_system("paper24") if n == 24 else get_system("disks", n=n, phi=0.9, seed=0)


_BASELINE = {}


def baseline_kernels():
    """The kernels module of BASELINE_COMMIT, compiled from ``git show`` output (numba's disk cache off: the module
    lives in a temporary file)."""
    if "module" not in _BASELINE:
        source = subprocess.run(["git", "-C", str(ROOT), "show", f"{BASELINE_COMMIT}:hydra_db/potentials/kernels.py"],
                                capture_output=True, text=True, check=True).stdout
        path = Path(tempfile.mkdtemp(prefix="hydra_kernels_")) / f"kernels_{BASELINE_COMMIT}.py"
        path.write_text(source.replace("cache=True", "cache=False"))
        spec = importlib.util.spec_from_file_location(f"kernels_{BASELINE_COMMIT}", path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = module
        spec.loader.exec_module(module)
        _BASELINE["module"] = module
    return _BASELINE["module"]


def baseline_kernel(potential):
    """(fn, args) of BASELINE_COMMIT's kernel for ``potential``, with that code's choice of all pairs or cells."""
    old = baseline_kernels()
    dim = potential.dim
    n_cells = np.maximum(np.floor(potential.box / (2.0 * potential.radii.max())).astype(np.int64), 1)
    possible = not (potential.periodic and np.any(n_cells < 3)) and np.prod(n_cells) > 1
    use_cells = bool(possible and potential.n_particles > 64)
    args = (potential.radii, potential.box, potential.periodic, not potential.periodic, potential.alpha,
            potential.epsilon, potential.free_mask, use_cells, n_cells, old.half_shell_offsets(dim),
            old.kernel_scratch(potential.n_particles, dim, n_cells if use_cells else np.ones(dim, np.int64)))
    return old.soft_disks_kernel, args


def _with(base, neighbor: str):
    from hydra_db.potentials.softdisks import SoftDisks

    return SoftDisks(base.radii, base.box, boundary=base.boundary, alpha=base.alpha, epsilon=base.epsilon,
                     pinned=list(base.pinned), neighbor=neighbor)


def kernel_case(n: int, repeats: int, images: int = IMAGES, seed: int = 0, dim: int = 2) -> dict:
    """ns per image-gradient for every method at one case, and the largest differences from all pairs."""
    system = _system(dim, n)
    base = system.potential
    pots = {m: _with(base, neighbor) for m, neighbor in (("all_pairs", "all_pairs"), ("cells", "cells"),
                                                          ("verlet", "verlet_lists"))}
    rng = np.random.default_rng(seed)
    # a string-like batch: the start plus small random displacements (0.1 small radius)
    X = system.start[None, :] + 0.1 * float(base.radii.min()) * rng.standard_normal((images, base.ndof))
    kernels = {m: p.numba_kernel() for m, p in pots.items()}
    kernels["verlet_rebuild"] = _with(base, "verlet_lists").numba_kernel()  # its own lists, invalidated before each call
    kernels["before"] = baseline_kernel(base)
    outs = {m: (np.empty(images), np.empty_like(X)) for m in METHODS}

    def call(m):
        fn, args = kernels[m]
        E, G = outs[m]
        if m == "verlet_rebuild":
            valid = args[-1][3]  # the lists' valid flags (kernels.verlet_state)

            def rebuilding():
                valid[:] = 0
                fn(X, E, G, args)

            return rebuilding
        return lambda: fn(X, E, G, args)

    fns = {m: call(m) for m in METHODS}
    for f in fns.values():
        f()  # compile / warm; builds the Verlet lists
    e_ref, g_ref = outs["all_pairs"]
    g_scale = float(np.max(np.abs(g_ref)))
    diffs = {m: {"max_energy_rel_diff": float(np.max(np.abs(outs[m][0] - e_ref) / np.abs(e_ref))),
                 "max_gradient_rel_diff": float(np.max(np.abs(outs[m][1] - g_ref)) / g_scale),
                 "bitwise_equal": bool(np.array_equal(outs[m][0], e_ref) and np.array_equal(outs[m][1], g_ref))}
             for m in METHODS if m != "all_pairs"}
    # aim each timing at ~20 ms (of the slowest O(N) method) so timer resolution and call overhead do not matter
    t0 = time.thread_time()
    fns["before"]()
    inner = int(max(1, min(2000, 0.02 / max(1e-7, time.thread_time() - t0))))
    timed = dict(fns) if n <= ALL_PAIRS_MAX_N else {m: f for m, f in fns.items() if m != "all_pairs"}
    timing = side_by_side(timed, repeats=repeats if n < ALL_PAIRS_MAX_N else max(3, repeats // 2), inner=inner,
                          reference="before", timer=time.thread_time)
    stats = kernels["verlet"][1][-1][6]
    per_image = {m: v["median"] / images * 1e9 for m, v in timing["times_s"].items()}
    return {
        "n": n,
        "dim": dim,
        "images": images,
        "auto_method": base.method,
        "cells_possible": bool(pots["cells"].method == "cells"),
        "contacts_at_start": int(base.contact_pairs(system.start).shape[0]),
        "verlet_pairs_per_particle": float(pots["verlet"]._kernel_args[-1][1][0][-1]) / n,
        "verlet_skin_over_max_sigma": float(pots["verlet"]._skin / (2.0 * base.radii.max())),
        "verlet_counters_built_rows_overflowed": stats.tolist(),
        "ns_per_gradient": per_image,
        "ns_per_gradient_iqr": {m: [v["q1"] / images * 1e9, v["q3"] / images * 1e9]
                                for m, v in timing["times_s"].items()},
        "over_before": timing["ratios_vs_before"],
        "cells_over_all_pairs": {"median": per_image["cells"] / per_image["all_pairs"]} if "all_pairs" in per_image
        else {"median": None},
        "differences_from_all_pairs": diffs,
        "max_energy_rel_diff": max(d["max_energy_rel_diff"] for d in diffs.values()),
        "max_gradient_diff": max(d["max_gradient_rel_diff"] for d in diffs.values()) * g_scale,
        "repeats": timing["times_s"]["before"]["n"],
        "inner": inner,
    }


def run(quick: bool = False, out_dir=None, cases=None, repeats: int | None = None, climb: bool = True) -> dict:
    cases = tuple(cases or (QUICK_CASES if quick else CASES))
    repeats = repeats or (5 if quick else 9)
    results = []
    for dim, n in cases:
        log(f"[kernels] dim {dim}, N = {n}")
        results.append(kernel_case(n, repeats, dim=dim))
    fit = {}
    for method in METHODS:
        pts = [(c["n"], c["ns_per_gradient"].get(method)) for c in results if c["n"] >= FIT_MIN_N and c["dim"] == 2]
        pts = [p for p in pts if p[1] is not None]
        fit[method] = loglog_slope([p[0] for p in pts], [p[1] for p in pts])
    result = {"benchmark": "kernels", "quick": quick, "baseline_commit": BASELINE_COMMIT, "fit_min_n": FIT_MIN_N,
              "scaling_exponent": fit, "cases": results}
    if climb:
        log("[kernels] climbs before/after")
        result["climb"] = climb_comparison(rounds=1 if quick else 2)
    log("[kernels] string memory")
    # from the packing's start configuration (not a minimum): at N = 4096 that string runs away in its first
    # step, so the allocation count is taken at 24 (all pairs) and 1024 (Verlet lists)
    result["string_memory"] = [string_memory(n) for n in (24, 1024)]
    write_json(result, "kernels.json", out_dir)
    _plot(result, out_dir)
    return result


CLIMB_N, CLIMB_STRINGS = 1024, 3


# Run by ``python -c`` in a child whose PYTHONPATH is the tree under test (this tree or BASELINE_COMMIT's): it
# imports nothing from benchmarks/, so the same code times both trees. argv: n, strings. Descends disks(n) and
# climbs ``strings`` fast strings from the minimum; CPU seconds of each, after a warm-up on N = 128 (whose kernel
# args have the same numba type, so no compilation is timed).
CLIMB_CHILD = """
import json, sys, time
from hydra_db.blas import one_blas_thread
one_blas_thread()
from hydra_db.engine import climb, descend
from hydra_db.engine.hydra import string_seed
from hydra_db.params import HSMParams
from hydra_db.systems import get_system
n, strings = int(sys.argv[1]), int(sys.argv[2])
warm = get_system("disks", n=128, phi=0.9, seed=0)
warm_params = HSMParams.for_system(warm.potential, method="fast")
climb(warm.potential, descend(warm.potential, warm.start, warm_params).x, warm_params, string_seed(1, 0))
system = get_system("disks", n=n, phi=0.9, seed=0)
pot = system.potential
params = HSMParams.for_system(pot, method="fast")
t0 = time.process_time()
minimum = descend(pot, system.start, params)
out = {"n": n, "descent_cpu_s": time.process_time() - t0, "descent_status": str(minimum.status), "strings": []}
for i in range(strings):
    t0 = time.process_time()
    r = climb(pot, minimum.x, params, string_seed(1, i))
    out["strings"].append({"cpu_s": time.process_time() - t0, "status": str(r.status), "linked": bool(r.linked),
                           "energy": float(r.energy), "grad_calls": int(r.grad_calls), "steps": int(r.steps)})
out["climb_cpu_s"] = sum(s["cpu_s"] for s in out["strings"])
if getattr(pot, "method", None) == "verlet_lists":
    out["verlet_counters_built_rows_overflowed"] = pot._kernel_args[-1][6].tolist()
print(json.dumps(out))
"""


def _run_climb_child(tree: Path, n: int, strings: int) -> dict:
    import json
    import os

    env = dict(os.environ, PYTHONPATH=str(tree), OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, "-c", CLIMB_CHILD, str(n), str(strings)], capture_output=True, text=True,
                          env=env, timeout=3600, cwd=str(tree))
    if proc.returncode != 0:
        return {"status": "failed", "message": proc.stderr[-2000:]}
    return {"status": "ok", **json.loads(proc.stdout.strip().splitlines()[-1])}


def climb_comparison(rounds: int = 2, n: int = CLIMB_N, strings: int = CLIMB_STRINGS) -> dict:
    """The climb case for this tree and BASELINE_COMMIT's, alternating (before, after, before, after, ...)."""
    before_tree = Path(tempfile.mkdtemp(prefix=f"hydra_{BASELINE_COMMIT}_"))
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", BASELINE_COMMIT], capture_output=True, check=True)
    subprocess.run(["tar", "-x", "-C", str(before_tree)], input=archive.stdout, check=True)
    runs = {"before": [], "after": []}
    for _ in range(rounds):
        runs["before"].append(_run_climb_child(before_tree, n, strings))
        runs["after"].append(_run_climb_child(ROOT, n, strings))
    summary = {}
    for label, rs in runs.items():
        ok = [r for r in rs if r["status"] == "ok"]
        summary[label] = {"climb_cpu_s": [r["climb_cpu_s"] for r in ok], "descent_cpu_s": [r["descent_cpu_s"] for r in ok]}
    return {"n": n, "strings": strings, "rounds": rounds, "runs": runs, "summary": summary}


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

    system = _system(2, n)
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

    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    cases = [c for c in result["cases"] if c["dim"] == 2]
    for method, marker in zip(METHODS, "osD^v"):
        pts = [(c["n"], c["ns_per_gradient"][method]) for c in cases if method in c["ns_per_gradient"]]
        slope = result["scaling_exponent"][method]
        ax.loglog([p[0] for p in pts], [p[1] for p in pts], marker=marker,
                  label=f"{method} (slope {slope:.2f}, N>={FIT_MIN_N})" if slope else method)
    ax.set_xlabel("N disks (2-D, phi 0.9)")
    ax.set_ylabel("ns per energy+gradient (one image)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    out = Path(out_dir) if out_dir is not None else RESULTS_DIR
    fig.savefig(out / "kernels.png", dpi=120)
    plt.close(fig)


def _us(c: dict, method: str) -> str:
    if method not in c["ns_per_gradient"]:
        return "-"
    q1, q3 = c["ns_per_gradient_iqr"][method]
    return f"{c['ns_per_gradient'][method] / 1e3:.3g} ({q1 / 1e3:.3g}-{q3 / 1e3:.3g})"


def table(result: dict) -> str:
    rows = []
    for c in result["cases"]:
        r = c["over_before"]
        rows.append([f"{c['dim']}-D {c['n']}", c["auto_method"]] + [_us(c, m) for m in METHODS]
                    + [f"{r['verlet']['median']:.2f}" if r["verlet"]["median"] else "-",
                       f"{c['max_energy_rel_diff']:.1e}"])
    head = ["case", "auto", *[f"{m} us/grad (IQR)" for m in METHODS], "verlet/before", "max rel dE vs all pairs"]
    text = markdown_table(head, rows)
    exps = result["scaling_exponent"]
    text += "\n\nScaling exponent (2-D, N >= %d): " % FIT_MIN_N + ", ".join(
        f"{m} {e:.2f}" for m, e in exps.items() if e is not None) + "."
    climb = result.get("climb")
    if climb:
        s = climb["summary"]
        text += (f"\n\nFast climbs, disks N = {climb['n']}, {climb['strings']} strings, CPU s per run "
                 f"({climb['rounds']} alternating runs each): before {s['before']['climb_cpu_s']}, after "
                 f"{s['after']['climb_cpu_s']}; descent before {s['before']['descent_cpu_s']}, after "
                 f"{s['after']['descent_cpu_s']}.")
    for m in result.get("string_memory") or []:
        if m.get("status") != "ok":
            continue
        text += (f"\n\nString of N = {m['n']} disks ({m['images']} images, paper method, compiled loop): "
                 f"{m['allocs_per_step']:.3g} allocations per step in the inner loop (fast method's RKL1 loop: "
                 f"{'-' if m.get('rkl_allocs_per_step') is None else format(m['rkl_allocs_per_step'], '.3g')}) "
                 f"({m['nrt_allocs_first_call']} and {m['nrt_allocs_second_call']} per call of {m['steps'][0]} and "
                 f"{m['steps'][1]} steps), string arrays {m['string_array_bytes'] / 1e6:.2f} MB, "
                 f"peak RSS growth while stepping {m['peak_rss_growth_kb'] / 1024:.2f} MB.")
    return text


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", default=None)
    parser.add_argument("--memory-child", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--no-climb", action="store_true", help="skip the climb before/after")
    args = parser.parse_args(argv)
    if args.memory_child is not None:
        import json

        print(json.dumps(_string_memory_child(args.memory_child)))
        return 0
    print(table(run(quick=args.quick, out_dir=args.out, climb=not args.no_climb)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

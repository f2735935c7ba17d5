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

from .common import RESULTS_DIR, loglog_slope, log, markdown_table, side_by_side, write_json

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
    result = {"benchmark": "kernels", "quick": quick, "fit_min_n": FIT_MIN_N, "scaling_exponent": fit, "cases": cases}
    write_json(result, "kernels.json", out_dir)
    _plot(result, out_dir)
    return result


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
    return (markdown_table(head, rows) + f"\n\nScaling exponent (N >= {FIT_MIN_N}): all pairs "
            f"{exps['all_pairs']:.2f}, cells {exps['cells']:.2f}." if exps["cells"] is not None and exps["all_pairs"] is not None
            else markdown_table(head, rows))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    print(table(run(quick=args.quick, out_dir=args.out)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

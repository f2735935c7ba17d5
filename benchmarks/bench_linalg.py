"""Dense against sparse linear algebra: verification (index 0 and 1) and one refinement, N = 24 ... 4096.

    /work/venv/bin/python -m benchmarks.bench_linalg [--quick] [--repeats R]

For each N a ``get_system("disks", n=N, phi=0.9, seed=0)`` packing is relaxed: ``descend`` with HSMParams()
up to N = 512 (scipy L-BFGS on ``energy_gradient`` then ``refine_minimum`` if that descent does not converge,
and always above 512, where the descent is not the subject here). An index-1 saddle comes from ``climb``
(seeds 0-3) up to N = 512; where none is found, the index-1 verification is timed at the minimum (same work
but for the shift search below a negative eigenvalue; the row says which point). The timings are, side by
side and interleaved, median of ``repeats``:

- verify(x_min, 0) and verify(saddle, 1), dense (``sparse=False``) against sparse (``sparse=True``);
- refine_minimum from the minimum kicked by 1e-3 of the mean radius, and refine_saddle from the saddle kicked
  likewise, dense against sparse (the same number of iterations is checked).

Dense runs only where its Hessian fits (N <= 1024: 2046^2 doubles = 33 MB; 8190^2 at N = 4096 would be 537 MB)
and sparse everywhere. Each N runs in its own process, so the peak RSS reported is that N's own (imports
included). The crossover is the smallest N from which sparse verification is faster than dense for both
indices; linalg.SPARSE_MIN_FREE_DOF is set from it.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

import numpy as np

from .common import RESULTS_DIR, ROOT, log, markdown_table, side_by_side, write_json

SIZES = (24, 64, 128, 256, 512, 1024, 4096)
QUICK_SIZES = (64, 256, 1024)
DENSE_MAX_N = 1024
DESCEND_MAX_N = 512
CLIMB_MAX_N = 512
KICK_REL = 1e-3


def _relax(potential, start, n):
    from scipy.optimize import minimize

    from hydra_db.engine import Status, descend
    from hydra_db.engine.refine import refine_minimum
    from hydra_db.params import HSMParams

    params = HSMParams()
    if n <= DESCEND_MAX_N:
        res = descend(potential, start, params)
        if res.status == Status.CONVERGED:
            return res.x, "descend"
    free = potential.free_mask
    x0 = np.asarray(start, dtype=np.float64).ravel().copy()

    def fun(z):
        x = x0.copy()
        x[free] = z
        e, g = potential.energy_gradient(x)
        return e, g[free]

    opt = minimize(fun, x0[free], jac=True, method="L-BFGS-B",
                   options=dict(maxiter=20_000, gtol=1e-9, ftol=0.0, maxcor=20))
    x = x0.copy()
    x[free] = opt.x
    ref = refine_minimum(potential, x, params.refine_tol, trust=0.1 * params.dist_ext)
    return ref.x, "L-BFGS + refine_minimum" + ("" if ref.converged else f" ({ref.message})")


def _saddle(potential, x_min, n):
    from hydra_db.engine import Status, climb
    from hydra_db.params import HSMParams

    if n > CLIMB_MAX_N:
        return None
    for seed in range(4):
        c = climb(potential, x_min, HSMParams(), seed)
        if c.status == Status.CONVERGED:
            return c.saddle
    return None


def _kick(potential, x, seed):
    rng = np.random.default_rng(seed)
    d = rng.normal(size=potential.ndof)
    d[~potential.free_mask] = 0.0
    return x + KICK_REL * float(np.mean(potential.radii)) * d / np.linalg.norm(d)


def case(n: int, repeats: int) -> dict:
    from hydra_db.engine import verify
    from hydra_db.engine.refine import refine_minimum, refine_saddle
    from hydra_db.params import HSMParams
    from hydra_db.systems import get_system

    params = HSMParams()
    system = get_system("disks", n=n, phi=0.9, seed=0)
    pot = system.potential
    t0 = time.perf_counter()
    x_min, how = _relax(pot, system.start, n)
    relax_s = time.perf_counter() - t0
    saddle = _saddle(pot, x_min, n)
    index_point = "saddle" if saddle is not None else "minimum"
    x1 = saddle if saddle is not None else x_min
    modes = ("dense", "sparse") if n <= DENSE_MAX_N else ("sparse",)
    out = {"n": n, "nfree": pot.nfree, "relaxed_by": how, "relax_s": relax_s, "index1_point": index_point}
    checks = {}
    for m in modes:
        v0 = verify(pot, x_min, 0, sparse=m == "sparse")
        v1 = verify(pot, x1, 1, sparse=m == "sparse")
        checks[m] = {"verify0": v0.status, "n_zero": v0.n_zero, "ln_prod_eig": v0.ln_prod_eig,
                     "verify1": v1.status, "n_negative_1": v1.n_negative, "message0": v0.message}
    out["checks"] = checks
    out["verify0"] = side_by_side({m: (lambda m=m: verify(pot, x_min, 0, sparse=m == "sparse")) for m in modes},
                                  repeats)
    out["verify1"] = side_by_side({m: (lambda m=m: verify(pot, x1, 1, sparse=m == "sparse")) for m in modes},
                                  repeats)
    kicked = _kick(pot, x_min, 1)
    out["refine_minimum"] = side_by_side(
        {m: (lambda m=m: refine_minimum(pot, kicked, params.refine_tol, trust=0.1 * params.dist_ext,
                                        sparse=m == "sparse")) for m in modes}, repeats)
    out["refine_minimum_result"] = {
        m: (lambda r: {"converged": r.converged, "iterations": r.iterations, "message": r.message})(
            refine_minimum(pot, kicked, params.refine_tol, trust=0.1 * params.dist_ext, sparse=m == "sparse"))
        for m in modes}
    if saddle is not None:
        mode = verify(pot, saddle, 1).lowest_mode
        start = _kick(pot, saddle, 2)
        kw = dict(tol=params.refine_tol, trust=0.05 * params.dist_ext, max_trust=0.1 * params.dist_ext)
        out["refine_saddle"] = side_by_side(
            {m: (lambda m=m: refine_saddle(pot, start, mode, sparse=m == "sparse", **kw)) for m in modes}, repeats)
        out["refine_saddle_result"] = {
            m: (lambda r: {"converged": r.converged, "iterations": r.iterations, "message": r.message})(
                refine_saddle(pot, start, mode, sparse=m == "sparse", **kw)) for m in modes}
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return out


def _median(block, mode):
    return block["times_s"][mode]["median"] if mode in block["times_s"] else None


def crossover(rows) -> int | None:
    """Smallest N from which sparse verification (index 0 and 1) is faster than dense at every measured N."""
    best = None
    for row in sorted(rows, key=lambda r: r["n"], reverse=True):
        if "dense" not in row["verify0"]["times_s"]:
            continue
        faster = all(_median(row[k], "sparse") < _median(row[k], "dense") for k in ("verify0", "verify1"))
        if not faster:
            break
        best = row["n"]
    return best


def run(quick: bool = False, out_dir=RESULTS_DIR, repeats: int | None = None) -> dict:
    sizes = QUICK_SIZES if quick else SIZES
    repeats = repeats or (3 if quick else 5)
    rows = []
    for n in sizes:
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "benchmarks.bench_linalg", "--case", str(n), "--repeats",
                               str(repeats)], cwd=ROOT, capture_output=True, text=True)
        if proc.returncode:
            raise RuntimeError(f"bench_linalg case N={n} failed:\n{proc.stderr[-3000:]}")
        rows.append(json.loads(proc.stdout.strip().splitlines()[-1]))
        log(f"linalg N={n}: {time.perf_counter() - t0:.1f} s")
    cross = crossover(rows)
    result = {"repeats": repeats, "rows": rows, "crossover_n": cross,
              "crossover_nfree": next((r["nfree"] for r in rows if r["n"] == cross), None)}
    table = [[r["n"], r["nfree"], r["index1_point"]]
             + [(f"{_median(r[k], m) * 1e3:.1f}" if k in r and _median(r[k], m) is not None else "-")
                for k in ("verify0", "verify1", "refine_minimum", "refine_saddle") for m in ("dense", "sparse")]
             + [f"{r['peak_rss_mb']:.0f}"] for r in rows]
    header = ["N", "free DOF", "index-1 point"] + [f"{k} {m} ms" for k in ("verify0", "verify1", "refine_min",
                                                                             "refine_saddle")
                                                    for m in ("dense", "sparse")] + ["peak RSS MB"]
    print(markdown_table(header, table))
    print(f"crossover: sparse faster from N = {cross}")
    write_json(result, "linalg.json", out_dir)
    return result


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--case", type=int, default=None, help="run one N and print its JSON row (internal)")
    args = ap.parse_args(argv)
    if args.case is not None:
        print(json.dumps(case(args.case, args.repeats or 3), default=float))
        return
    run(args.quick, repeats=args.repeats)


if __name__ == "__main__":
    main()

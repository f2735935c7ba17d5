"""Side by side with pele (the closest peer) on paper24: cost per saddle that is linked to the start minimum.

    /work/venv/bin/python -m benchmarks.bench_pele [--quick]      # finds a Python that can import pele

pele (``pip install pele``; ``bench`` extra of pyproject.toml) is never a dependency of hydra-db. It lives in
its own environment (default ``/work/pele-venv``; set ``HYDRA_PELE_PYTHON`` to another interpreter), so this
module starts that interpreter as a subprocess with this checkout on PYTHONPATH and runs ``--child`` there.
When no interpreter can import pele, the result is ``{"status": "pele not installed"}``.

In the child, for string i = 0..n-1 with seed ``string_seed(0, i)``:

1. hydra-db: ``climb(paper24, x_min, HSMParams(method="fast"), seed)`` -- extension, climb, refinement, Hessian
   verification and the link check (one descent from the saddle towards x_min).
2. pele: ``pele.transition_states.findTransitionState`` (hybrid eigenvector following) from the *same* perturbed
   minimum, the end of the string's initial extension (``hydra_db.engine.extension_end`` with the same seed),
   on the same potential: a ``pele.potentials.BasePotential`` over the 46 free DOF whose ``getEnergyGradient``
   calls hydra-db's numba kernel (so the kernels are identical and only the search differs). Then the Hessian
   index of the TS (``hydra_db.engine.verify``), and pele's ``minima_from_ts`` (push off both ways along the TS
   eigenvector, pele's L-BFGS quench); linked = one side comes back within tol_min (0.01) of x_min.

Both are timed in the same process, interleaved string by string. Counted per method: wall seconds and
gradient calls per verified (index 1) saddle that is linked to x_min; fraction found; distance of each linked
saddle to its Newton-polished twin.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

DEFAULT_PELE_PYTHON = "/work/pele-venv/bin/python"
# pele's TS tolerance is an RMS gradient; 1e-4 is its default, 1e-8 is comparable to hydra-db's refine_tol
PELE_SETTINGS = {"pele_default": {"tol": 1e-4, "nsteps": 1000}, "pele_tight": {"tol": 1e-8, "nsteps": 1000}}


def pele_python() -> str | None:
    """An interpreter that can import pele: $HYDRA_PELE_PYTHON, /work/pele-venv, or this one; None if none."""
    candidates = [os.environ.get("HYDRA_PELE_PYTHON"), DEFAULT_PELE_PYTHON, sys.executable]
    for exe in candidates:
        if not exe or not Path(exe).exists():
            continue
        try:
            ok = subprocess.run([exe, "-c", "import pele"], capture_output=True, timeout=60).returncode == 0
        except (OSError, subprocess.SubprocessError):
            ok = False
        if ok:
            return exe
    return None


def run(quick: bool = False, out_dir=None, timeout_s: float = 1800.0) -> dict:
    """Run the comparison in pele's interpreter; write pele.json; return its result (or the reason it did not run)."""
    from .common import ROOT, log, write_json

    exe = pele_python()
    if exe is None:
        result = {"benchmark": "pele", "status": "pele not installed",
                  "message": "no Python that can import pele (set HYDRA_PELE_PYTHON or pip install pele in a venv)"}
        write_json(result, "pele.json", out_dir)
        return result
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    cmd = [exe, "-m", "benchmarks.bench_pele", "--child"] + (["--quick"] if quick else [])
    log(f"[pele] {' '.join(cmd)}")
    try:
        proc = subprocess.run(cmd, cwd=str(ROOT), env=env, capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        result = {"benchmark": "pele", "status": "timeout", "message": f"child did not finish in {timeout_s:.0f} s"}
        write_json(result, "pele.json", out_dir)
        return result
    if proc.returncode != 0:
        result = {"benchmark": "pele", "status": "failed", "message": proc.stderr[-4000:]}
        write_json(result, "pele.json", out_dir)
        return result
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    result["pele_python"] = exe
    write_json(result, "pele.json", out_dir)
    return result


# -- the child: runs in pele's interpreter ----------------------------------------------------------------
def _pele_potential(potential, x_min):
    """paper24 for pele: a BasePotential over the free DOF calling hydra-db's numba kernel (counts its calls)."""
    from pele.potentials import BasePotential

    fn, args = potential.numba_kernel()
    free = potential.free_index

    class FreeDofPotential(BasePotential):
        def __init__(self):
            self.X = np.ascontiguousarray(x_min, dtype=np.float64).reshape(1, -1).copy()
            self.E = np.empty(1)
            self.G = np.empty_like(self.X)
            self.calls = 0

        def full(self, coords):
            x = np.array(x_min, dtype=np.float64)
            x[free] = coords
            return x

        def getEnergyGradient(self, coords):
            self.X[0, free] = coords
            fn(self.X, self.E, self.G, args)
            self.calls += 1
            return float(self.E[0]), self.G[0, free].copy()

        def getEnergy(self, coords):
            return self.getEnergyGradient(coords)[0]

        def getHessian(self, coords):
            return potential.hessian(self.full(coords))

    return FreeDofPotential()


def _pele_search(potential, pot, x_min, x_end, setting: dict, seed: int, tol_min: float) -> dict:
    from pele.optimize import mylbfgs
    from pele.transition_states import findTransitionState
    from pele.transition_states._tstools import minima_from_ts

    from hydra_db.engine import verify

    from .common import saddle_error, state_gap

    free = potential.free_index
    pot.calls = 0
    t0 = time.perf_counter()
    ts = findTransitionState(np.array(x_end[free]), pot, tol=setting["tol"], nsteps=setting["nsteps"],
                             orthogZeroEigs=None, verbosity=0, iprint=-1, index_seed=seed)
    x_ts = pot.full(ts.coords)
    ver = verify(potential, x_ts, 1)
    linked = False
    dist = None
    if ts.success and ver.ok:
        m1, m2 = minima_from_ts(pot, ts.coords, n=ts.eigenvec, quench=lambda c: mylbfgs(c, pot, tol=1e-8, nsteps=10000))
        dist = min(state_gap(potential, pot.full(m.coords), x_min) for m in (m1, m2))
        linked = dist <= tol_min
    wall = time.perf_counter() - t0
    row = {"seed": seed, "ts_success": bool(ts.success), "n_negative": ver.n_negative, "verified": bool(ts.success and ver.ok),
           "linked": bool(linked), "link_distance": dist, "wall_s": wall, "grad_calls": pot.calls,
           "energy": float(ts.energy), "grad_max": ver.grad_max}
    if linked:
        row["error"] = saddle_error(potential, x_ts, row["energy"], ver.grad_max)
    return row, (x_ts if linked else None)


def _ours(potential, x_min, params, seed: int) -> tuple[dict, np.ndarray | None]:
    from hydra_db.engine import climb

    from .common import saddle_error

    t0 = time.perf_counter()
    c = climb(potential, x_min, params, seed)
    wall = time.perf_counter() - t0
    row = {"seed": seed, "status": c.status, "verified": c.n_negative == 1, "linked": bool(c.linked),
           "success": bool(c.success), "wall_s": wall, "grad_calls": c.grad_calls, "energy": c.energy,
           "grad_max": c.grad_max}
    if c.success:
        row["error"] = saddle_error(potential, c.saddle, c.energy, c.grad_max)
    return row, (c.saddle.copy() if c.success else None)


def _summary(rows: list[dict], saddles: list, potential, tol: float) -> dict:
    from .common import spread, state_gap

    ok = [r for r in rows if r["linked"] and r["verified"]]
    unique: list = []
    for s in saddles:
        if s is not None and not any(state_gap(potential, s, u) <= tol for u in unique):
            unique.append(s)
    wall = sum(r["wall_s"] for r in rows)
    calls = sum(r["grad_calls"] for r in rows)
    succ_wall = [r["wall_s"] for r in ok]
    fail_wall = [r["wall_s"] for r in rows if r not in ok]
    return {
        "n": len(rows), "n_verified": sum(r["verified"] for r in rows), "n_linked": len(ok), "n_unique_linked": len(unique),
        "s_per_linked_saddle": wall / len(ok) if ok else None,
        "grad_calls_per_linked_saddle": calls / len(ok) if ok else None,
        "s_per_search": spread([r["wall_s"] for r in rows]),
        "s_success": spread(succ_wall), "s_failure": spread(fail_wall),
        "distance_to_polished": spread([r["error"]["distance"] for r in ok if r["error"]["distance"] is not None]),
        "grad_max": spread([r["grad_max"] for r in ok]),
    }


def child(quick: bool) -> dict:
    import pele

    from hydra_db.engine import extension_end, string_seed
    from hydra_db.params import HSMParams

    from .common import machine_info, prepared, ratio_spread

    n = 6 if quick else 24
    bench = prepared("paper24")
    potential, x_min = bench.system.potential, bench.x_min
    params = HSMParams(method="fast")
    pot = _pele_potential(potential, x_min)
    settings = {"pele_default": PELE_SETTINGS["pele_default"]} if quick else PELE_SETTINGS
    # warm: numba loads, pele imports
    _ours(potential, x_min, params, string_seed(0, 0))
    _pele_search(potential, pot, x_min, extension_end(potential, x_min, params, np.random.default_rng(string_seed(0, 0))),
                 {"tol": 1e-3, "nsteps": 20}, 0, params.tol_min)
    rows = {"hydra_fast": [], **{k: [] for k in settings}}
    saddles = {k: [] for k in rows}
    for i in range(n):
        seed = string_seed(0, i)
        row, s = _ours(potential, x_min, params, seed)
        rows["hydra_fast"].append(row)
        saddles["hydra_fast"].append(s)
        x_end = extension_end(potential, x_min, params, np.random.default_rng(seed))
        for name, setting in settings.items():
            row, s = _pele_search(potential, pot, x_min, x_end, setting, seed, params.tol_min)
            rows[name].append(row)
            saddles[name].append(s)
        print(f"[pele child] string {i}", file=sys.stderr, flush=True)
    summary = {k: _summary(rows[k], saddles[k], potential, params.tol_sad) for k in rows}
    ratios = {}
    for name in settings:
        ratios[name] = {
            "per_linked_saddle_pele_over_fast": (summary[name]["s_per_linked_saddle"] / summary["hydra_fast"]["s_per_linked_saddle"]
                                                 if summary[name]["s_per_linked_saddle"] and summary["hydra_fast"]["s_per_linked_saddle"] else None),
            "grad_calls_per_linked_saddle_pele_over_fast": (
                summary[name]["grad_calls_per_linked_saddle"] / summary["hydra_fast"]["grad_calls_per_linked_saddle"]
                if summary[name]["grad_calls_per_linked_saddle"] and summary["hydra_fast"]["grad_calls_per_linked_saddle"] else None),
            "per_search_pele_over_fast": ratio_spread([r["wall_s"] for r in rows[name]], [r["wall_s"] for r in rows["hydra_fast"]]),
        }
    return {"benchmark": "pele", "status": "ok", "quick": quick, "pele_version": getattr(pele, "__version__", "unknown"),
            "child_machine": machine_info(), "settings": settings, "summary": summary, "ratios": ratios, "rows": rows}


def table(result: dict) -> str:
    from .common import fmt, markdown_table

    if result.get("status") != "ok":
        return f"pele: {result.get('status')} ({result.get('message', '')[:200]})"
    head = ["method", "searches", "verified", "linked", "unique linked", "s per linked saddle", "grad calls per linked saddle",
            "median s success", "median s failure", "dist to polished (med)"]
    rows = [[k, s["n"], s["n_verified"], s["n_linked"], s["n_unique_linked"], s["s_per_linked_saddle"],
             s["grad_calls_per_linked_saddle"], s["s_success"]["median"], s["s_failure"]["median"],
             s["distance_to_polished"]["median"]] for k, s in result["summary"].items()]
    text = markdown_table(head, rows)
    for name, r in result["ratios"].items():
        p = r["per_search_pele_over_fast"]
        text += (f"\n\n{name} / hydra fast: per linked saddle {fmt(r['per_linked_saddle_pele_over_fast'])} (wall), "
                 f"{fmt(r['grad_calls_per_linked_saddle_pele_over_fast'])} (gradient calls); per search, same start: median "
                 f"{fmt(p['median'])}, IQR {fmt(p['q1'])}-{fmt(p['q3'])}, min-max {fmt(p['min'])}-{fmt(p['max'])}.")
    return text


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", default=None)
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        from .common import _jsonable

        print(json.dumps(_jsonable(child(args.quick)), allow_nan=False))
        return 0
    print(table(run(quick=args.quick, out_dir=args.out)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Side by side with pele (the closest peer): cost per verified saddle that is linked to the start minimum, on
paper24 and on periodic harmonic disks at N = 64 and N = 256 (phi = 0.9, system seed 0).

    /work/venv/bin/python -m benchmarks.bench_pele [--quick] [--systems paper24,disks64,disks256]

pele (``pip install pele``; ``bench`` extra of pyproject.toml) is never a dependency of hydra-db. It lives in
its own environment (default ``/work/pele-venv``, which also needs numba; set ``HYDRA_PELE_PYTHON`` to another
interpreter), so this module starts that interpreter as a subprocess per system, with this checkout on
PYTHONPATH, and runs ``--child SYSTEM`` there. When no interpreter can import pele, the result is
``{"status": "pele not installed"}``.

Per system: the start is descended to a verified minimum x_min; the parameters are Table 1 in the system's
units (``HSMParams.for_system(potential, method="fast")``). For string i with seed ``string_seed(0, i)``:

1. hydra-db: ``climb(potential, x_min, params, seed)`` -- extension, climb, refinement, Hessian verification
   and the link check (one descent from the saddle towards x_min).
2. pele: ``pele.transition_states.findTransitionState`` (hybrid eigenvector following) from the *same*
   perturbed minimum, the end of the string's initial extension (``hydra_db.engine.extension_end`` with the
   same seed), on the same potential: a ``pele.potentials.BasePotential`` over the free DOF whose
   ``getEnergyGradient`` calls hydra-db's numba kernel (the kernels are identical; only the search differs).
   The TS is judged as hydra-db's saddles are: converged (RMS gradient <= pele's tol) and index 1 by the
   Hessian (``hydra_db.engine.verify``). pele's own verdict, ``ts.success``, adds an iterative transverse
   screen that at N = 256 gives up on most index-1 points ("could not complete transverse stability screen");
   it is kept beside (``n_linked_and_pele_success``). Then pele's ``minima_from_ts`` (push off both ways along
   the TS eigenvector, pele's L-BFGS quench); linked = one side comes back within tol_min of x_min. pele's
   first eigenvector guess comes from numpy's global generator, seeded with the string's seed.

pele's own defaults are lengths and gradients tuned for unit-sized particles; they are read in the system's
units exactly as ``HSMParams.for_system`` reads Table 1 (lengths x length_scale / TABLE1_LENGTH_UNIT,
gradients / that ratio, energies x energy_scale), so on paper24 they are pele's defaults unchanged.

The strings run interleaved (hydra-db, pele, hydra-db, pele, ...) in one process, and the whole set is
repeated; a repeat gives one time per linked saddle per method (its wall time over its linked saddles) and one
pele/hydra-db ratio. Reported per system: the median and spread of those over repeats (``spread``,
``ratio_spread``), the linked fraction, gradient calls per linked saddle, and the distance of each linked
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
SEED = 0
# label in benchmarks.common.SYSTEMS: (strings, repeats); one hydra-db string takes ~0.02 s, ~0.3 s, ~9 s here
PLAN = {"paper24": (24, 3), "disks64": (12, 3), "disks256": (6, 2)}
QUICK_PLAN = {"paper24": (4, 2), "disks64": (2, 1), "disks256": (1, 1)}
# pele's findTransitionState tolerance is an RMS gradient: 1e-4 is its default; "tight" is hydra-db's own
# refinement tolerance (HSMParams.refine_tol force units). Runs only on the systems listed (time budget).
PELE_SETTINGS = {"pele_default": {"tol": 1e-4, "nsteps": 1000, "systems": ("paper24", "disks64", "disks256")},
                 "pele_tight": {"tol": None, "nsteps": 1000, "systems": ("paper24",)}}
# pele's defaults (findTransitionState, minima_from_ts, LBFGS) that carry units: length, gradient or energy
PELE_LENGTHS = {"max_uphill_step": 0.5, "max_uphill_step_initial": 0.2, "stepmin": 0.01, "maxstep": 0.1}
PELE_ENERGIES = {"maxErise": 1e-4}
QUENCH_TOL = 1e-8  # RMS gradient of pele's quench from the TS, in force units: far below what decides the basin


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


def _run_child(exe: str, label: str, quick: bool, timeout_s: float) -> dict:
    """One system in pele's interpreter (its own process); a failure is a status in the result."""
    from .common import ROOT, log

    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    cmd = [exe, "-m", "benchmarks.bench_pele", "--child", label] + (["--quick"] if quick else [])
    log(f"[pele] {' '.join(cmd)}")
    try:
        proc = subprocess.run(cmd, cwd=str(ROOT), env=env, stdout=subprocess.PIPE, stderr=None, text=True,
                              timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return {"system": label, "status": "timeout", "message": f"child did not finish in {timeout_s:.0f} s"}
    if proc.returncode != 0:
        return {"system": label, "status": "failed", "message": f"child exited {proc.returncode}"}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def run(quick: bool = False, out_dir=None, systems=None, timeout_s: float = 900.0) -> dict:
    """Run the comparison in pele's interpreter, one child per system; write pele.json; return its result (or
    the reason it did not run)."""
    from .common import write_json

    exe = pele_python()
    if exe is None:
        result = {"benchmark": "pele", "status": "pele not installed",
                  "message": "no Python that can import pele (set HYDRA_PELE_PYTHON or pip install pele in a venv)"}
        write_json(result, "pele.json", out_dir)
        return result
    labels = list(systems or PLAN)
    per_system = {label: _run_child(exe, label, quick, timeout_s) for label in labels}
    ok = all(r.get("status") == "ok" for r in per_system.values())
    result = {"benchmark": "pele", "status": "ok" if ok else "partial", "quick": quick, "pele_python": exe,
              "seed": SEED, "systems": per_system}
    write_json(result, "pele.json", out_dir)
    return result


# -- the child: runs in pele's interpreter ----------------------------------------------------------------
def _units(potential) -> dict:
    """Factors that read pele's defaults in the system's units (as HSMParams.for_system reads Table 1)."""
    from hydra_db.params import TABLE1_LENGTH_UNIT

    length = float(potential.length_scale) / TABLE1_LENGTH_UNIT
    energy = float(potential.energy_scale)
    return {"length": length, "energy": energy, "force": energy / length}


def _pele_options(potential, setting: dict, params) -> dict:
    """findTransitionState / minima_from_ts / quench options of one pele setting, in the system's units."""
    from hydra_db.engine.scales import force_scale, gradient_tolerance

    u = _units(potential)
    lengths = {k: v * u["length"] for k, v in PELE_LENGTHS.items()}
    tol = setting["tol"] * u["force"] if setting["tol"] is not None else gradient_tolerance(potential, params)
    return {"tol": tol, "nsteps": setting["nsteps"], "max_uphill_step": lengths["max_uphill_step"],
            "max_uphill_step_initial": lengths["max_uphill_step_initial"], "stepmin": lengths["stepmin"],
            "maxstep": lengths["maxstep"], "maxErise": PELE_ENERGIES["maxErise"] * u["energy"],
            "quench_tol": QUENCH_TOL * force_scale(potential)}


def _pele_potential(potential, x_min):
    """The system for pele: a BasePotential over the free DOF calling hydra-db's numba kernel (counts its calls)."""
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


def _pele_search(potential, pot, x_min, x_end, opts: dict, seed: int, tol_min: float):
    from pele.optimize import mylbfgs
    from pele.optimize.optimization_exceptions import LineSearchError
    from pele.transition_states import findTransitionState
    from pele.transition_states._tstools import minima_from_ts

    from hydra_db.engine import verify

    from hydra_db.identity import identity_distance

    from .common import saddle_error

    free = potential.free_index
    pot.calls = 0
    np.random.seed(seed)  # pele draws its first eigenvector guess from numpy's global generator
    t0 = time.perf_counter()
    try:
        ts = findTransitionState(np.array(x_end[free]), pot, tol=opts["tol"], nsteps=opts["nsteps"],
                                 max_uphill_step=opts["max_uphill_step"],
                                 max_uphill_step_initial=opts["max_uphill_step_initial"],
                                 tangentSpaceQuenchParams={"maxstep": opts["maxstep"]},
                                 orthogZeroEigs=None, verbosity=0, iprint=-1, index_seed=seed)
    except LineSearchError as exc:  # pele's L-BFGS (eigenvector or tangent-space search) gave up: a failed search
        wall = time.perf_counter() - t0
        return {"seed": seed, "ts_success": False, "message": f"LineSearchError: {exc}"[:160], "rms": None,
                "n_negative": None, "verified": False, "linked": False, "link_distance": None, "wall_s": wall,
                "grad_calls": pot.calls, "energy": None, "grad_max": None}, None
    x_ts = pot.full(ts.coords)
    ver = verify(potential, x_ts, 1)
    linked = False
    dist = None
    # judged as hydra-db's saddles are: converged (pele's RMS tolerance) and index 1 by the Hessian; pele's own
    # verdict (ts.success, which adds its iterative transverse screen) is kept beside it
    converged = bool(ts.rms <= opts["tol"])
    if converged and ver.ok:
        def quench(c):
            return mylbfgs(c, pot, tol=opts["quench_tol"], nsteps=10000, maxstep=opts["maxstep"],
                           maxErise=opts["maxErise"])

        m1, m2 = minima_from_ts(pot, ts.coords, n=ts.eigenvec, quench=quench, stepmin=opts["stepmin"])
        dist = min(identity_distance(potential, pot.full(m.coords), x_min) for m in (m1, m2))
        linked = dist <= tol_min
    wall = time.perf_counter() - t0
    row = {"seed": seed, "ts_success": bool(ts.success), "message": "; ".join(map(str, ts.message))[:160],
           "rms": float(ts.rms), "n_negative": ver.n_negative, "verified": bool(converged and ver.ok),
           "linked": bool(linked), "link_distance": dist, "wall_s": wall, "grad_calls": pot.calls,
           "energy": float(ts.energy), "grad_max": ver.grad_max}
    if linked:
        row["error"] = saddle_error(potential, x_ts, row["energy"], ver.grad_max)
    return row, (x_ts if linked else None)


def _ours(potential, x_min, params, seed: int):
    from hydra_db.engine import climb

    from .common import saddle_error

    t0 = time.perf_counter()
    c = climb(potential, x_min, params, seed)
    wall = time.perf_counter() - t0
    row = {"seed": seed, "status": c.status, "verified": c.n_negative == 1, "linked": bool(c.success),
           "wall_s": wall, "grad_calls": c.grad_calls, "energy": c.energy, "grad_max": c.grad_max}
    if c.success:
        row["error"] = saddle_error(potential, c.saddle, c.energy, c.grad_max)
    return row, (c.saddle.copy() if c.success else None)


def _per_repeat(rows: list[dict]) -> dict:
    """One repeat of one method: wall seconds and gradient calls per verified linked saddle."""
    n_linked = sum(r["linked"] and r["verified"] for r in rows)
    wall = sum(r["wall_s"] for r in rows)
    calls = sum(r["grad_calls"] for r in rows)
    return {"n": len(rows), "n_verified": sum(r["verified"] for r in rows), "n_linked": n_linked, "wall_s": wall,
            "s_per_linked_saddle": wall / n_linked if n_linked else None,
            "grad_calls_per_linked_saddle": calls / n_linked if n_linked else None}


def _summary(repeats: list[list[dict]], saddles: list, potential, tol: float) -> dict:
    """A method over all repeats: per-repeat figures, their spread, and (first repeat) saddle quality."""
    from hydra_db.identity import identity_distance

    from .common import spread

    per = [_per_repeat(rows) for rows in repeats]
    first = repeats[0]
    ok = [r for r in first if r["linked"] and r["verified"]]
    unique: list = []
    for s in saddles:
        if s is not None and not any(identity_distance(potential, s, u) <= tol for u in unique):
            unique.append(s)
    return {
        "per_repeat": per,
        "n": per[0]["n"], "n_verified": per[0]["n_verified"], "n_linked": per[0]["n_linked"],
        "linked_fraction": per[0]["n_linked"] / per[0]["n"] if per[0]["n"] else None,
        "linked_counts_over_repeats": [p["n_linked"] for p in per],
        # pele only: linked saddles that pele itself also accepted (ts.success)
        "n_linked_and_pele_success": sum(bool(r["linked"] and r["verified"] and r.get("ts_success", True))
                                         for r in first),
        "n_unique_linked": len(unique),
        "s_per_linked_saddle": spread([p["s_per_linked_saddle"] for p in per]),
        "grad_calls_per_linked_saddle": spread([p["grad_calls_per_linked_saddle"] for p in per]),
        "s_per_search": spread([r["wall_s"] for rows in repeats for r in rows]),
        "s_success": spread([r["wall_s"] for rows in repeats for r in rows if r["linked"] and r["verified"]]),
        "s_failure": spread([r["wall_s"] for rows in repeats for r in rows if not (r["linked"] and r["verified"])]),
        "distance_to_polished": spread([r["error"]["distance"] for r in ok if r["error"]["distance"] is not None]),
        "grad_max": spread([r["grad_max"] for r in ok]),
    }


def _prepared(label: str, params):
    """The system of ``label`` with its start descended (``fast``, Table 1 in its units) to a verified minimum."""
    from hydra_db.engine import descend
    from hydra_db.systems import get_system

    from .common import SYSTEMS

    name, options = SYSTEMS[label]
    system = get_system(name, **options)
    m = descend(system.potential, system.start, params)
    if not m.success:
        raise RuntimeError(f"benchmark system {label}: descent of the start gave {m.status}: {m.message}")
    return system, m.x


def child(label: str, quick: bool) -> dict:
    from importlib.metadata import version

    from hydra_db.engine import extension_end, string_seed
    from hydra_db.params import HSMParams
    from hydra_db.systems import get_system

    from .common import SYSTEMS, machine_info, ratio_spread

    n_strings, n_repeats = (QUICK_PLAN if quick else PLAN)[label]
    name, options = SYSTEMS[label]
    params = HSMParams.for_system(get_system(name, **options).potential, method="fast")
    system, x_min = _prepared(label, params)
    potential = system.potential
    pot = _pele_potential(potential, x_min)
    settings = {k: s for k, s in PELE_SETTINGS.items() if label in s["systems"]}
    opts = {k: _pele_options(potential, s, params) for k, s in settings.items()}
    seeds = [string_seed(SEED, i) for i in range(n_strings)]
    # warm: numba loads the kernel's loops, pele imports
    _ours(potential, x_min, params, seeds[0])
    warm = dict(next(iter(opts.values())), nsteps=20)
    _pele_search(potential, pot, x_min, extension_end(potential, x_min, params, np.random.default_rng(seeds[0])),
                 warm, 0, params.tol_min)
    methods = ["hydra_fast", *settings]
    runs = {k: [] for k in methods}
    saddles = {k: [] for k in methods}
    for rep in range(n_repeats):
        rows = {k: [] for k in methods}
        for i, seed in enumerate(seeds):
            x_end = extension_end(potential, x_min, params, np.random.default_rng(seed))
            # alternate which goes first, so that a noisy neighbour does not favour one
            for k in (methods if (rep + i) % 2 == 0 else reversed(methods)):
                if k == "hydra_fast":
                    row, s = _ours(potential, x_min, params, seed)
                else:
                    row, s = _pele_search(potential, pot, x_min, x_end, opts[k], seed, params.tol_min)
                rows[k].append(row)
                if rep == 0:
                    saddles[k].append(s)
        for k in methods:
            runs[k].append(rows[k])
        print(f"[pele child] {label} repeat {rep}: " + ", ".join(
            f"{k} {sum(r['linked'] and r['verified'] for r in rows[k])}/{len(rows[k])} linked" for k in methods),
            file=sys.stderr, flush=True)
    summary = {k: _summary(runs[k], saddles[k], potential, params.tol_sad) for k in methods}
    ratios = {}
    for k in settings:
        pele_rep, ours_rep = summary[k]["per_repeat"], summary["hydra_fast"]["per_repeat"]
        ratios[k] = {
            "per_linked_saddle_pele_over_hydra": ratio_spread([p["s_per_linked_saddle"] for p in pele_rep],
                                                              [p["s_per_linked_saddle"] for p in ours_rep]),
            "grad_calls_per_linked_saddle_pele_over_hydra": ratio_spread(
                [p["grad_calls_per_linked_saddle"] for p in pele_rep],
                [p["grad_calls_per_linked_saddle"] for p in ours_rep]),
            "per_search_pele_over_hydra": ratio_spread([r["wall_s"] for rows in runs[k] for r in rows],
                                                       [r["wall_s"] for rows in runs["hydra_fast"] for r in rows]),
        }
    return {"system": label, "status": "ok", "quick": quick, "pele_version": version("pele"),
            "n_particles": potential.n_particles, "n_free_dof": int(potential.free_index.size),
            "strings": n_strings, "repeats": n_repeats, "params": params.to_dict(),
            "pele_settings": opts, "child_machine": machine_info(), "summary": summary, "ratios": ratios,
            "rows_first_repeat": {k: runs[k][0] for k in methods}}


def table(result: dict) -> str:
    from .common import fmt, markdown_table

    if result.get("status") not in ("ok", "partial"):
        return f"pele: {result.get('status')} ({result.get('message', '')[:200]})"
    head = ["system", "method", "repeats", "linked", "unique linked", "s per linked saddle (median, min-max)",
            "grad calls per linked saddle", "pele / hydra per linked saddle (median, min-max)"]
    rows = []
    notes = []
    for label, res in result["systems"].items():
        if res.get("status") != "ok":
            notes.append(f"{label}: {res.get('status')} ({res.get('message', '')[:200]})")
            continue
        for k, s in res["summary"].items():
            t = s["s_per_linked_saddle"]
            r = res["ratios"].get(k, {}).get("per_linked_saddle_pele_over_hydra")
            accepted = f" ({s['n_linked_and_pele_success']} pele-accepted)" if k != "hydra_fast" else ""
            rows.append([label, k, res["repeats"], f"{s['n_linked']}/{s['n']}{accepted}", s["n_unique_linked"],
                         f"{fmt(t['median'])} ({fmt(t['min'])}-{fmt(t['max'])})",
                         s["grad_calls_per_linked_saddle"]["median"],
                         f"{fmt(r['median'])} ({fmt(r['min'])}-{fmt(r['max'])})" if r else "-"])
    return "\n".join([markdown_table(head, rows), *notes])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", default=None)
    parser.add_argument("--systems", default=None, help=f"comma-separated subset of {','.join(PLAN)}")
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        from .common import _jsonable

        print(json.dumps(_jsonable(child(args.child, args.quick)), allow_nan=False))
        return 0
    systems = args.systems.split(",") if args.systems else None
    unknown = sorted(set(systems or ()) - set(PLAN))
    if unknown:
        parser.error(f"unknown system(s) {unknown}; allowed: {sorted(PLAN)}")
    print(table(run(quick=args.quick, out_dir=args.out, systems=systems)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Skip what the system does not need: each skip's saving, and that results stay the same.

    /work/venv/bin/python -m benchmarks.bench_skips [--quick]

Only what the code actually does is measured; a skip the engine does not implement is reported as
``"available": false`` (with, where it can be measured from outside, the work it could save).

1. ``cell_list`` -- the neighbour (cell) list skips pairs that cannot overlap: kernel time with and without it
   at N = 256 and 1024, and the largest energy / gradient difference (must be <= 1e-12 relative). Full mode also
   descends disks(256) with each and compares the minima.
2. ``freeze_converged_images`` -- not in the engine (no option freezes an image whose move is below tol_diff).
   Opportunity: a paper-method climb on paper24 stepped one step at a time (``ClimbingString.irun``), counting
   interior images whose move in a step is below tol_diff: the share of gradient evaluations freezing could skip
   (an upper bound: frozen images would still move through re-interpolation).
3. ``early_stop_known_saddle`` -- the strings of one paper24 minimum in order, without and with the saddles found
   so far as ``climb(..., known_saddles=...)`` (what the worker passes): gradient calls and time saved, and that
   every string is assigned the same unique saddle.
4. ``hessian_only_when_verifying`` -- Hessian calls and their share of wall time per climb, both methods, counted
   by a proxy potential (every other call passes through).
5. ``rattlers_excluded`` -- on a jammed packing with a rattler: moving the rattler inside its cage leaves the
   state distance (rattlers excluded) at 0 and the contact hash unchanged; without exclusion the distance is the
   rattler's move. Cost of the rattler mask.
6. ``mep_images`` -- the MEP is stored at the asked resolution: path rows == mep_images, end points kept, bytes.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from .common import log, markdown_table, prepared, write_json


class CountingPotential:
    """Pass-through proxy of a potential that counts Hessian calls and the time spent in them."""

    def __init__(self, potential):
        self._p = potential
        self.hessian_calls = 0
        self.hessian_s = 0.0

    def hessian(self, x):
        t0 = time.perf_counter()
        try:
            return self._p.hessian(x)
        finally:
            self.hessian_calls += 1
            self.hessian_s += time.perf_counter() - t0

    def __getattr__(self, name):
        return getattr(self._p, name)


def cell_list(quick: bool) -> dict:
    from .bench_kernels import kernel_case

    cases = [kernel_case(n, repeats=3 if quick else 7) for n in ((256,) if quick else (256, 1024))]
    out = {"available": True, "cases": [
        {"n": c["n"], "ns_all_pairs": c["ns_per_gradient"]["all_pairs"], "ns_cells": c["ns_per_gradient"]["cells"],
         "time_saved_fraction": 1.0 - c["cells_over_all_pairs"]["median"], "max_energy_rel_diff": c["max_energy_rel_diff"],
         "max_gradient_diff": c["max_gradient_diff"], "same_to_1e-12": c["max_energy_rel_diff"] <= 1e-12}
        for c in cases]}
    if not quick:
        out["descent_256"] = _descent_both_ways()
    return out


def _descent_both_ways() -> dict:
    from hydra_db.engine import descend
    from hydra_db.params import HSMParams
    from hydra_db.potentials.softdisks import SoftDisks
    from hydra_db.systems import get_system

    system = get_system("disks", n=256, phi=0.9, seed=0)
    base = system.potential
    res = {}
    for method in ("all_pairs", "cells"):
        p = SoftDisks(base.radii, base.box, boundary=base.boundary, alpha=base.alpha, pinned=list(base.pinned), neighbor=method)
        t0 = time.perf_counter()
        m = descend(p, system.start, HSMParams())
        res[method] = {"status": m.status, "energy": m.energy, "grad_calls": m.grad_calls, "wall_s": time.perf_counter() - t0,
                       "x": m.x}
    d = float(np.linalg.norm(base.displacement(res["cells"]["x"], res["all_pairs"]["x"])))
    for r in res.values():
        r.pop("x")
    res["minimum_distance"] = d
    res["energy_diff"] = abs(res["cells"]["energy"] - res["all_pairs"]["energy"])
    return res


def freeze_converged_images(quick: bool) -> dict:
    from hydra_db.engine import ClimbingString, extension_end, initial_string, string_seed
    from hydra_db.params import HSMParams

    bench = prepared("paper24")
    potential = bench.system.potential
    params = HSMParams(method="paper", n_step_max=4000 if quick else 30000)
    x_end = extension_end(potential, bench.x_min, params, np.random.default_rng(string_seed(0, 0)))
    string = ClimbingString(potential, initial_string(potential, bench.x_min, x_end, params.n_images), params,
                            params.dt * params.paper_grad_scale, float("inf"))
    prev = string.X.copy()
    still = total = 0
    code = None
    for _, code in string.irun():
        move = np.max(np.abs(potential.displacement(string.X, prev)), axis=1)
        prev = string.X.copy()
        interior = move[1:-1]  # image 0 is fixed and never evaluated again in a frozen scheme either
        still += int(np.count_nonzero(interior <= params.tol_diff))
        total += interior.size
    return {"available": False,
            "reason": "the engine has no option to freeze an image whose move is below tol_diff",
            "opportunity": {"system": "paper24", "method": "paper", "steps": string.steps, "stop_code": code,
                            "interior_image_steps": total, "below_tol_diff": still,
                            "skippable_fraction_upper_bound": still / total if total else None}}


def early_stop_known_saddle(quick: bool) -> dict:
    """The strings of one minimum in order, as the workers run them: once without known saddles (every string
    climbs, refines and link-checks), once with the saddles found so far passed as ``known_saddles``. Both
    passes must assign every string to the same unique saddle."""
    from hydra_db.engine import Status, climb, string_seed
    from hydra_db.identity import identity_distance
    from hydra_db.params import HSMParams

    bench = prepared("paper24")
    p, params = bench.system.potential, HSMParams(method="fast")
    n = 8 if quick else 24

    def unique_index(found: list, x) -> int:
        for k, (y, _) in enumerate(found):
            if identity_distance(p, x, y) <= params.tol_sad:
                return k
        return -1

    passes = {}
    for mode in ("without", "with"):
        found, assigned, calls, wall, early = [], [], 0, 0.0, 0
        for i in range(n):
            r = climb(p, bench.x_min, params, string_seed(0, i), known_saddles=found if mode == "with" else None)
            calls += r.grad_calls
            wall += r.wall_s
            if r.status == Status.KNOWN_SADDLE:
                early += 1
                assigned.append(r.known_saddle)
            elif r.success:
                k = unique_index(found, r.saddle)
                if k < 0:
                    found.append((r.saddle, r.energy))
                    k = len(found) - 1
                assigned.append(k)
            else:
                assigned.append(None)
        passes[mode] = {"grad_calls": calls, "wall_s": wall, "stopped_early": early, "unique_saddles": len(found),
                        "assignment": assigned, "energies": [e for _, e in found]}
    a, b = passes["without"], passes["with"]
    same = a["unique_saddles"] == b["unique_saddles"] and a["assignment"] == b["assignment"]
    return {"available": True, "system": "paper24", "strings": n, "passes": passes,
            "grad_calls_saved_fraction": 1.0 - b["grad_calls"] / a["grad_calls"],
            "wall_saved_fraction": 1.0 - b["wall_s"] / a["wall_s"], "same_saddles": same}


def hessian_calls(quick: bool) -> dict:
    from hydra_db.engine import climb, string_seed
    from hydra_db.params import HSMParams

    bench = prepared("paper24")
    out = {"available": True, "system": "paper24", "methods": {}}
    n = 2 if quick else 4
    for method in ("fast", "paper"):
        rows = []
        for i in range(n):
            proxy = CountingPotential(bench.system.potential)
            t0 = time.perf_counter()
            c = climb(proxy, bench.x_min, HSMParams(method=method), string_seed(0, i))
            wall = time.perf_counter() - t0
            rows.append({"status": c.status, "hessian_calls": proxy.hessian_calls, "grad_calls": c.grad_calls,
                         "hessian_s": proxy.hessian_s, "wall_s": wall, "hessian_time_share": proxy.hessian_s / wall})
        out["methods"][method] = {
            "hessian_calls_median": float(np.median([r["hessian_calls"] for r in rows])),
            "hessian_time_share_median": float(np.median([r["hessian_time_share"] for r in rows])),
            "grad_calls_median": float(np.median([r["grad_calls"] for r in rows])),
            "rows": rows,
        }
    out["note"] = ("paper: Hessians only to verify the stopping point (and the minima its link descent reaches); "
                   "fast: also for the stiffness estimate, P-RFO refinement and Newton finishes of descents")
    return out


def rattlers_excluded() -> dict:
    from hydra_db.engine import descend
    from hydra_db.identity import contact_hash, rattler_mask, state_distance
    from hydra_db.params import HSMParams
    from hydra_db.systems import get_system

    system = get_system("disks", n=64, phi=0.86, seed=1)  # its minimum has one rattler (measured)
    p = system.potential
    m = descend(p, system.start, HSMParams())
    mask = rattler_mask(p, m.x)
    if not mask.any():
        return {"available": True, "skipped": "this packing's minimum has no rattler"}
    i = int(np.flatnonzero(mask)[0])
    # move the rattler inside its cage: the largest move (up to 0.5 radius, over 16 seeded directions) that leaves
    # the energy unchanged, i.e. the rattler overlaps nothing where it lands
    moved = m.x.copy()
    rng = np.random.default_rng(0)
    step = 0.0
    for _ in range(16):
        direction = rng.standard_normal(p.dim)
        direction /= np.linalg.norm(direction)
        for trial in np.linspace(0.5, 0.01, 50) * p.radii[i]:
            if trial <= step:
                break
            y = m.x.copy()
            y[i * p.dim:(i + 1) * p.dim] += trial * direction
            if abs(p.energy(y) - m.energy) <= 1e-14:
                moved, step = y, float(trial)
                break
    t0 = time.perf_counter()
    reps = 200
    for _ in range(reps):
        rattler_mask(p, m.x)
    mask_us = (time.perf_counter() - t0) / reps * 1e6
    excl = mask | rattler_mask(p, moved)
    return {"available": True, "system": system.name, "n_rattlers": int(mask.sum()), "rattler_move": step,
            "distance_excluded": float(state_distance(p, m.x, moved, exclude=excl)),
            "distance_not_excluded": float(state_distance(p, m.x, moved)),
            "same_contact_hash": contact_hash(p, m.x) == contact_hash(p, moved),
            "energy_change": abs(p.energy(moved) - m.energy), "rattler_mask_us": mask_us,
            # the cage decides whether the move alone exceeds tol; excluded, the copies are identical at any tol
            "distinct_at_tol_without_exclusion": bool(state_distance(p, m.x, moved) > 0.01)}


def mep_images() -> dict:
    from hydra_db.engine import climb, descend_from_saddle, string_seed
    from hydra_db.params import HSMParams

    bench = prepared("paper24")
    p = bench.system.potential
    rows = []
    for k in (3, 10, 50):
        params = HSMParams(method="fast", mep_images=k)
        c = climb(p, bench.x_min, params, string_seed(0, 1))
        d = descend_from_saddle(p, c.saddle, bench.x_min, params, c.unstable_mode) if c.success else None
        rows.append({"mep_images": k, "status": c.status, "climb_rows": int(c.path.shape[0]),
                     "descent_rows": None if d is None else int(d.path.shape[0]),
                     "first_is_x_min": bool(np.linalg.norm(p.displacement(c.path[0], bench.x_min)) <= 1e-12),
                     "last_is_saddle": bool(np.linalg.norm(p.displacement(c.path[-1], c.saddle)) <= 1e-12),
                     "bytes_per_half_path": int(c.path.size * 8)})
    return {"available": True, "rows": rows, "ok": all(r["climb_rows"] == r["mep_images"] and
                                                       r["descent_rows"] in (None, r["mep_images"]) for r in rows)}


def run(quick: bool = False, out_dir=None) -> dict:
    result = {"benchmark": "skips", "quick": quick}
    for name, fn in (("cell_list", lambda: cell_list(quick)), ("freeze_converged_images", lambda: freeze_converged_images(quick)),
                     ("early_stop_known_saddle", lambda: early_stop_known_saddle(quick)), ("hessian_only_when_verifying", lambda: hessian_calls(quick)),
                     ("rattlers_excluded", rattlers_excluded), ("mep_images", mep_images)):
        log(f"[skips] {name}")
        result[name] = fn()
    write_json(result, "skips.json", out_dir)
    return result


def table(result: dict) -> str:
    from .common import fmt

    rows = []
    for c in result["cell_list"]["cases"]:
        rows.append([f"cell list, N={c['n']}", "yes", f"{100 * c['time_saved_fraction']:.1f}% of kernel time",
                     f"max rel dE {fmt(c['max_energy_rel_diff'])}, max abs dG {fmt(c['max_gradient_diff'])}"])
    if "descent_256" in result["cell_list"]:
        d = result["cell_list"]["descent_256"]
        rows.append(["cell list, descent disks(256)", "yes",
                     f"{fmt(d['all_pairs']['wall_s'])} s -> {fmt(d['cells']['wall_s'])} s",
                     f"minima {fmt(d['minimum_distance'])} apart, abs dE {fmt(d['energy_diff'])}"])
    f = result["freeze_converged_images"]
    o = f["opportunity"]
    rows.append(["freeze converged images", "no", f"up to {fmt(100 * (o['skippable_fraction_upper_bound'] or 0))}% of "
                 f"interior image-steps (paper24, paper, {o['steps']} steps)", f["reason"]])
    e = result["early_stop_known_saddle"]
    rows.append(["early stop into a known saddle", "yes",
                 f"{e['passes']['with']['stopped_early']}/{e['strings']} strings stopped early (paper24): "
                 f"{fmt(100 * e['grad_calls_saved_fraction'])}% of gradient calls, {fmt(100 * e['wall_saved_fraction'])}% of time",
                 f"same saddle for every string: {e['same_saddles']}"])
    h = result["hessian_only_when_verifying"]["methods"]
    rows.append(["Hessian only when verifying", "paper: yes; fast: no",
                 f"Hessians per climb: paper {fmt(h['paper']['hessian_calls_median'])}, fast {fmt(h['fast']['hessian_calls_median'])}",
                 f"time share: paper {fmt(100 * h['paper']['hessian_time_share_median'])}%, fast {fmt(100 * h['fast']['hessian_time_share_median'])}%"])
    r = result["rattlers_excluded"]
    if "distance_excluded" in r:
        rows.append(["rattlers excluded from identity", "yes", f"rattler mask {fmt(r['rattler_mask_us'])} us",
                     f"rattler moved {fmt(r['rattler_move'])}: distance {fmt(r['distance_excluded'])} excluded vs "
                     f"{fmt(r['distance_not_excluded'])} not; same contact hash: {r['same_contact_hash']}"])
    m = result["mep_images"]
    rows.append(["MEP at asked resolution", "yes" if m["ok"] else "NO",
                 ", ".join(f"{x['mep_images']} -> {x['climb_rows']}/{x['descent_rows']} rows ({x['bytes_per_half_path']} B)" for x in m["rows"]),
                 "end points kept" if all(x["first_is_x_min"] and x["last_is_saddle"] for x in m["rows"]) else "END POINTS MOVED"])
    return markdown_table(["skip", "in the code", "saving", "results the same?"], rows)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    print(table(run(quick=args.quick, out_dir=args.out)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

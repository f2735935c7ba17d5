"""The engine on the packings users study: ``fast`` against ``paper`` from the same initial strings, per scene.

    python -m benchmarks.bench_scenes [--scenes NAME,...] [--quick] [--repeats R] [--out DIR]
    python -m benchmarks.bench_scenes --merge A/scenes.json B/scenes.json [--out DIR]

Scenes: paper24; periodic harmonic disks at N = 64, 256, 1024, 4096 and phi = 0.86, 0.90, 0.95; Hertzian
(alpha = 2.5) disks in walled boxes (N = 19 close to jamming, N = 64); disks at N = 64 with epsilon = 1e-6 (an
energy scale other than 1); alpha = 1.5 and alpha = 3 disks; 3-D spheres at N = 64 and 512. Every scene runs in its own process (one BLAS thread; its peak RSS is the process's), descends its
start with ``fast`` to a verified minimum and climbs the same strings (seeds ``string_seed(SEED, i)``) with
both methods, interleaved paper, fast, paper, ... so a noisy neighbour hits both alike. Parameters are Table 1
in the system's units (``HSMParams.for_system``).

Per string and method: status, whether it ended on a verified linked saddle, wall time of the climb plus the
descent from the saddle to the next minimum, and the link check's share. Per scene: success fractions,
agreement (the fast saddle within tol_sad of the paper saddle, over strings where paper linked), time per
verified linked saddle with and without the link check (median over repeats) and the paper/fast ratio.
``paper`` runs where it finishes in reasonable time (up to N = 256). Writes benchmarks/results/scenes.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field

import numpy as np

from benchmarks.common import fmt, log, loglog_slope, markdown_table, write_json

SEED = 1
# statuses of a climb that ended on a verified index-1 saddle (linked to its start, or not)
VERIFIED_SADDLE = ("converged", "not_linked")
PAPER_STEPS = 1_000_000


@dataclass(frozen=True)
class Scene:
    name: str
    system: str  # get_system name
    options: dict = field(default_factory=dict)
    n_strings: int = 8
    paper: bool = True  # run the paper method beside fast
    jammed: bool = True  # above jamming (counts towards the >= 90 % success target)


def _disks(n, phi, strings, paper, **extra):
    return Scene(f"disks{n}-phi{phi:g}" + "".join(f"-{k}{v}" for k, v in extra.items() if k != "seed"), "disks",
                 {"n": n, "phi": phi, "seed": extra.pop("seed", 0), **extra}, strings, paper)


SCENES = (
    [Scene("paper24", "paper24", {}, 24, True)]
    + [_disks(64, phi, 8, True) for phi in (0.86, 0.90, 0.95)]
    + [_disks(256, phi, 4, True) for phi in (0.86, 0.90, 0.95)]
    # fast alone above N = 256, over as many strings as at N = 64: CPU per linked saddle varies 3-4x between
    # strings of one scene (disks 4096 phi 0.86: 24.6-89.7 s over eight strings), so two strings could not tell
    # the growth from N = 64 to 4096 from the sampling error (their mean, 1.6x the eight strings', put the
    # exponent at 1.41 against 1.29)
    + [_disks(1024, phi, 8, False) for phi in (0.86, 0.90, 0.95)]
    + [_disks(4096, phi, 8, False) for phi in (0.86, 0.90, 0.95)]
    + [Scene("hertz-walls19", "disks", {"n": 19, "phi": 0.86, "alpha": 2.5, "boundary": "walls", "seed": 0}, 12, True),
       Scene("hertz-walls64", "disks", {"n": 64, "phi": 0.88, "alpha": 2.5, "boundary": "walls", "seed": 0}, 8, True),
       _disks(64, 0.9, 8, True, epsilon=1e-6),  # any energy scale: the same strings as disks64-phi0.9
       Scene("alpha1.5-disks64", "disks", {"n": 64, "phi": 0.9, "alpha": 1.5, "seed": 0}, 8, True),
       # the top of the supported range of contact exponents (issue 10: the hand-off works for alpha 1.5 to 3)
       Scene("alpha3-disks64", "disks", {"n": 64, "phi": 0.9, "alpha": 3.0, "seed": 0}, 8, True),
       Scene("spheres64-phi0.68", "disks", {"n": 64, "phi": 0.68, "dim": 3, "seed": 0}, 6, True),
       Scene("spheres512-phi0.68", "disks", {"n": 512, "phi": 0.68, "dim": 3, "seed": 0}, 2, False)]
)
QUICK = ("paper24", "disks64-phi0.9", "disks256-phi0.9", "disks1024-phi0.9", "hertz-walls19", "spheres64-phi0.68")


def _string(potential, x_min, params, seed):
    from hydra_db.engine import climb, descend_from_saddle

    t0, c0 = time.perf_counter(), time.process_time()
    c = climb(potential, x_min, params, seed)
    d = descend_from_saddle(potential, c.saddle, x_min, params, c.unstable_mode) if c.success else None
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"status": c.status, "message": c.message[:160], "linked": bool(c.success and d is not None
                                                                           and d.status == "converged"),
            "index_one_linked": bool(c.success), "energy": c.energy, "grad_max": c.grad_max, "saddle": c.saddle,
            "wall_s": wall, "cpu_s": cpu, "link_s": float(c.timings.get("link_s", 0.0)), "climb_steps": c.climb_steps,
            "grad_calls": c.grad_calls + (0 if d is None else d.grad_calls),
            "descent_status": None if d is None else d.status,
            # fast, bridge_unlinked: the verified not_linked saddle of the first string, before the bridge
            "bridged": c.unlinked_saddle is not None, "unlinked_saddle": c.unlinked_saddle,
            "unlinked_energy": None if c.unlinked_saddle is None else float(potential.energy(c.unlinked_saddle))}


def _per_saddle(records):
    n = sum(r["linked"] for r in records)
    total = sum(r["wall_s"] for r in records)
    link = sum(r["link_s"] for r in records)
    cpu = sum(r["cpu_s"] for r in records)
    # the link check's CPU share is taken as its wall share (it runs in this one thread)
    cpu_link = link * cpu / total if total > 0 else 0.0
    return {"n_linked": n, "n_strings": len(records),
            "wall_s_per_saddle": total / n if n else None,
            "wall_s_per_saddle_without_link": (total - link) / n if n else None,
            "cpu_s_per_saddle": cpu / n if n else None,
            "cpu_s_per_saddle_without_link": (cpu - cpu_link) / n if n else None}


def run_scene(scene: Scene, repeats: int, paper_steps: int = PAPER_STEPS) -> dict:
    """One scene in this process (see the module docstring)."""
    from hydra_db.engine import descend
    from hydra_db.engine.hydra import string_seed
    from hydra_db.identity import rattler_mask, state_distance
    from hydra_db.params import HSMParams
    from hydra_db.systems import get_system

    system = get_system(scene.system, **scene.options)
    pot = system.potential
    fast = HSMParams.for_system(pot, method="fast")
    # Table 1's n_step_max cuts the paper method short beyond paper24 (softer modes: its strings and its
    # descent strings need more steps); give it PAPER_STEPS so that it finishes where it can
    paper = HSMParams.for_system(pot, method="paper", n_step_max=paper_steps if pot.n_particles > 24 else 100_000)
    t0 = time.perf_counter()
    start = descend(pot, system.start, fast)
    out = {"scene": scene.name, "system": system.name, "n_particles": pot.n_particles, "dim": pot.dim,
           "params_fast": fast.to_dict(), "start_descent": {"status": start.status, "message": start.message,
                                                            "wall_s": time.perf_counter() - t0}}
    if start.status != "converged":
        out["error"] = f"start descent: {start.status}: {start.message}"
        return out
    x_min = start.x
    methods = {"fast": fast, **({"paper": paper} if scene.paper else {})}
    seeds = [string_seed(SEED, i) for i in range(scene.n_strings)]
    _string(pot, x_min, fast, seeds[0])  # load the compiled loops of this kernel before timing
    runs = []
    for r in range(repeats):
        recs = {name: [] for name in methods}
        for seed in seeds:
            for name, params in (methods.items() if r % 2 == 0 else reversed(list(methods.items()))):
                if name == "paper" and r > 0 and not scene.name.startswith(("paper24", "disks64")):
                    continue  # paper repeats only where they are cheap
                recs[name].append(_string(pot, x_min, params, seed))
        runs.append(recs)
        log(f"{scene.name} repeat {r}: " + ", ".join(
            f"{k} {sum(x['linked'] for x in v)}/{len(v)} linked" for k, v in recs.items()))
    first = runs[0]
    stats = {name: {"per_repeat": [_per_saddle(rep[name]) for rep in runs if rep[name]]} for name in methods}
    for name, st in stats.items():
        per = st["per_repeat"]
        st["linked_fraction"] = per[0]["n_linked"] / per[0]["n_strings"]
        for key in ("wall_s_per_saddle", "wall_s_per_saddle_without_link", "cpu_s_per_saddle",
                    "cpu_s_per_saddle_without_link"):
            vals = [p[key] for p in per if p[key] is not None]
            st[key] = float(np.median(vals)) if vals else None
    out["methods"] = stats
    if scene.paper:
        def same_saddle(p_rec, f_rec, key="saddle"):
            if f_rec.get(key) is None:
                return False
            excl = rattler_mask(pot, p_rec["saddle"]) | rattler_mask(pot, f_rec[key])
            return float(state_distance(pot, p_rec["saddle"], f_rec[key], exclude=excl)) <= fast.tol_sad

        pairs = list(zip(first["paper"], first["fast"]))
        linked = [(p_rec, f_rec) for p_rec, f_rec in pairs if p_rec["linked"]]
        out["agreement"] = {"compared": len(linked),
                            "same_saddle": sum(f["linked"] and same_saddle(p, f) for p, f in linked)}
        # the wording: over the strings where paper converges, i.e. ends on a verified index-1 saddle,
        # linked to the start or not (a shared not_linked saddle is the same saddle found, also when fast went on
        # from it to a linked saddle: bridge_unlinked)
        saddle = [(p_rec, f_rec) for p_rec, f_rec in pairs if p_rec["status"] in VERIFIED_SADDLE]
        out["agreement_converged"] = {"compared": len(saddle), "same_saddle": sum(
            (f["status"] in VERIFIED_SADDLE and same_saddle(p, f)) or same_saddle(p, f, "unlinked_saddle")
            for p, f in saddle)}
        p_, f_ = stats["paper"], stats["fast"]
        if p_["wall_s_per_saddle"] and f_["wall_s_per_saddle"]:
            out["speedup"] = p_["wall_s_per_saddle"] / f_["wall_s_per_saddle"]
            out["speedup_without_link"] = p_["wall_s_per_saddle_without_link"] / f_["wall_s_per_saddle_without_link"]
        if p_["cpu_s_per_saddle"] and f_["cpu_s_per_saddle"]:
            out["cpu_speedup"] = p_["cpu_s_per_saddle"] / f_["cpu_s_per_saddle"]
            out["cpu_speedup_without_link"] = (p_["cpu_s_per_saddle_without_link"]
                                               / f_["cpu_s_per_saddle_without_link"])
    out["strings"] = [{name: {k: v for k, v in rec.items() if k not in ("saddle", "unlinked_saddle")} for name, rec in
                       zip(methods, recs)} for recs in zip(*(first[name] for name in methods))]
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return out


def _child(scene_name: str, repeats: int, timeout: float, strings: int | None, paper_steps: int) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "scene.json")
        cmd = [sys.executable, "-m", "benchmarks.bench_scenes", "--child", scene_name, "--repeats", str(repeats),
               "--child-out", path, "--paper-steps", str(paper_steps)] + (["--strings", str(strings)] if strings else [])
        t0 = time.perf_counter()
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
        except subprocess.TimeoutExpired:
            return {"scene": scene_name, "error": f"timed out after {timeout:.0f} s"}
        if proc.returncode != 0 or not os.path.exists(path):
            return {"scene": scene_name, "error": proc.stderr[-800:]}
        with open(path) as fh:
            result = json.load(fh)
        result["process_wall_s"] = time.perf_counter() - t0
        return result


def _row(r):
    if "error" in r and "methods" not in r:
        return [r["scene"], "-", "-", "-", "-", "-", "-", "-", "-", r["error"][:60]]
    f = r["methods"]["fast"]
    p = r["methods"].get("paper")
    agree, agree_c = r.get("agreement"), r.get("agreement_converged")
    return [r["scene"], f"{f['per_repeat'][0]['n_linked']}/{f['per_repeat'][0]['n_strings']}",
            f"{p['per_repeat'][0]['n_linked']}/{p['per_repeat'][0]['n_strings']}" if p else "-",
            (f"{agree['same_saddle']}/{agree['compared']}" if agree else "-")
            + (f"; {agree_c['same_saddle']}/{agree_c['compared']}" if agree_c else ""),
            fmt(f["wall_s_per_saddle"]), fmt(p["wall_s_per_saddle"]) if p else "-",
            fmt(r.get("speedup")) + " / " + fmt(r.get("speedup_without_link")) if r.get("speedup") else "-",
            fmt(r.get("cpu_speedup")) + " / " + fmt(r.get("cpu_speedup_without_link")) if r.get("cpu_speedup") else "-",
            fmt(f.get("cpu_s_per_saddle")), fmt(r.get("peak_rss_mb"))]


HEADER = ["scene", "fast linked", "paper linked", "same saddle (paper linked; paper on a saddle)", "fast s/saddle", "paper s/saddle",
          "speed-up, wall (with / without link check)", "speed-up, CPU (with / without)", "fast CPU s/saddle",
          "peak RSS MB"]


def table(result: dict) -> str:
    return markdown_table(HEADER, [_row(r) for r in result["scenes"]])


SCENES_BY_NAME = {s.name: s for s in SCENES}


def growth_by_phi(seconds_per_scene) -> dict:
    """Per packing fraction of the plain periodic disk scenes (no walls, alpha, epsilon or 3-D), fast's CPU per
    linked saddle against N, from (scene name, seconds or None) pairs: ``exponent_64_4096``, the slope from
    N = 64 to 4096 (issue 10's target, <= 1.3), and ``fitted_exponent``, the least-squares slope over every N.
    Both ends must come from one run, on the same machine at the same time: the same code's N = 4096 strings
    took 2.7x as long beside another N = 4096 run as alone, its N = 64 strings 2.2x (2026-12-24)."""
    by_phi: dict[str, list] = {}
    for name, seconds in seconds_per_scene:
        scene = SCENES_BY_NAME[name]
        if scene.system == "disks" and set(scene.options) == {"n", "phi", "seed"} and seconds:
            by_phi.setdefault(f"{scene.options['phi']:g}", []).append((scene.options["n"], seconds))
    out = {}
    for phi, points in by_phi.items():
        points.sort()
        ends = dict(points)
        out[phi] = {"points": points,
                    "exponent_64_4096": loglog_slope([64, 4096], [ends[64], ends[4096]])
                    if 64 in ends and 4096 in ends else None,
                    "fitted_exponent": loglog_slope([p[0] for p in points], [p[1] for p in points])}
    return out


def _summary(results, args) -> dict:
    done = [r for r in results if "methods" in r]
    compared = sum(r.get("agreement", {}).get("compared", 0) for r in done)
    same = sum(r.get("agreement", {}).get("same_saddle", 0) for r in done)
    def where_paper_converges(r):  # a result written before agreement_converged: where paper linked every
        # string, the strings it converged on are the ones it linked
        if "agreement_converged" in r or "paper" not in r["methods"]:
            return r.get("agreement_converged", {})
        return r.get("agreement", {}) if r["methods"]["paper"]["linked_fraction"] == 1.0 else {}

    compared_c = sum(where_paper_converges(r).get("compared", 0) for r in done)
    same_c = sum(where_paper_converges(r).get("same_saddle", 0) for r in done)
    jammed = [r["methods"]["fast"]["per_repeat"][0] for r in done if SCENES_BY_NAME[r["scene"]].jammed]
    linked, strings = sum(p["n_linked"] for p in jammed), sum(p["n_strings"] for p in jammed)
    behind = [r["scene"] for r in done if "paper" in r["methods"]
              and r["methods"]["fast"]["linked_fraction"] < r["methods"]["paper"]["linked_fraction"]]
    targets = {"agreement": {"same_saddle": same, "compared": compared,
                             "fraction": same / compared if compared else None},
               "agreement_where_paper_converges": {"same_saddle": same_c, "compared": compared_c,
                                                   "fraction": same_c / compared_c if compared_c else None},
               "success_above_jamming": {"linked": linked, "strings": strings,
                                         "fraction": linked / strings if strings else None},
               "scenes_where_fast_links_fewer_than_paper": behind}
    # CPU time: on a shared machine wall time measures the neighbours as much as the engine
    growth = growth_by_phi([(r["scene"], r["methods"]["fast"].get("cpu_s_per_saddle")) for r in done])
    return {"scenes": results, "targets": targets, "seed": SEED, "repeats": args.repeats, "paper_steps": args.paper_steps,
            "growth": growth}


def _merge(paths, out) -> int:
    """One scenes.json from the runs in ``paths``: every scene once (a scene in two runs is refused, not
    silently picked), in the table's order, the targets and growth recomputed; ``repeats`` becomes each
    scene's own count."""
    from hydra_db.errors import HydraInputError

    by_name, paper_steps = {}, set()
    for path in paths:
        with open(path) as fh:
            run = json.load(fh)
        paper_steps.add(run.get("paper_steps"))
        for r in run["scenes"]:
            if r["scene"] in by_name:
                raise HydraInputError(f"--merge: scene {r['scene']!r} is in {by_name[r['scene']][0]} and in {path}; "
                                      "each scene may come from one run only")
            by_name[r["scene"]] = (path, r)
    if len(paper_steps) != 1:
        raise HydraInputError(f"--merge: the runs gave paper different step budgets {sorted(map(str, paper_steps))}; "
                              "merge only runs made with the same --paper-steps")
    results = [by_name[s.name][1] for s in SCENES if s.name in by_name]
    summary = _summary(results, argparse.Namespace(repeats=None, paper_steps=paper_steps.pop()))
    summary["repeats"] = {r["scene"]: len(r["methods"]["fast"]["per_repeat"]) for r in results if "methods" in r}
    summary["merged_from"] = list(paths)
    path = write_json(summary, "scenes.json", out)
    print(table(summary))
    print(f"targets: {json.dumps(summary['targets'])}")
    print(f"wrote {path}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", default=None, help="comma-separated scene names (default: all)")
    ap.add_argument("--quick", action="store_true", help=f"only {', '.join(QUICK)}")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds per scene")
    ap.add_argument("--strings", type=int, default=None, help="strings per scene (default: the scene's own)")
    ap.add_argument("--paper-steps", type=int, default=PAPER_STEPS,
                    help=f"n_step_max of the paper method beyond paper24 (default {PAPER_STEPS})")
    ap.add_argument("--out", default=None)
    ap.add_argument("--merge", nargs="+", default=None, metavar="SCENES_JSON",
                    help="combine the scenes of these runs (split across cores, say) into one scenes.json, in the "
                         "table's order, the targets recomputed over all of them; nothing is run")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--child-out", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        scene = SCENES_BY_NAME[args.child]
        if args.strings:
            scene = dataclasses.replace(scene, n_strings=args.strings)
        result = run_scene(scene, args.repeats, args.paper_steps)
        with open(args.child_out, "w") as fh:
            json.dump(result, fh, default=lambda o: o.tolist() if isinstance(o, np.ndarray) else str(o))
        return 0
    if args.merge:
        from hydra_db.errors import HydraInputError

        try:
            return _merge(args.merge, args.out)
        except (HydraInputError, OSError, ValueError, KeyError) as exc:  # a missing, unreadable or foreign file
            ap.error(str(exc))
    names = args.scenes.split(",") if args.scenes else (list(QUICK) if args.quick else [s.name for s in SCENES])
    unknown = [n for n in names if n not in SCENES_BY_NAME]
    if unknown:
        ap.error(f"unknown scene(s) {unknown}; allowed: {sorted(SCENES_BY_NAME)}")
    results = []
    for name in names:
        log(f"scene {name}")
        results.append(_child(name, args.repeats, args.timeout, args.strings, args.paper_steps))
        print(markdown_table(HEADER, [_row(results[-1])]), flush=True)
        summary = _summary(results, args)
        path = write_json(summary, "scenes.json", args.out)  # after every scene: a cut-short run keeps its part
    print(table(summary))
    for phi, g in summary["growth"].items():
        print(f"growth of fast CPU s/saddle with N, phi {phi}: exponent N = 64 to 4096 {fmt(g['exponent_64_4096'])}, "
              f"fitted {fmt(g['fitted_exponent'])}")
    print(f"targets: {json.dumps(summary['targets'])}")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

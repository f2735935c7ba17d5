"""``fast`` alone on the scenes of bench_scenes, against the paper outcomes a full bench_scenes run recorded.

    python -m benchmarks.bench_scenes_fast --against benchmarks/results/scenes.json [--scenes NAME,...]
                                           [--set KNOB=VALUE ...] [--strings N] [--out DIR]

The paper method costs 100-400x fast's time per string (hours for the whole scene table on this machine), and
its outcome does not change while only ``fast`` does: the same minimum (descended with ``fast``'s defaults, as
bench_scenes does, whatever ``--set`` says) and the same strings (seeds ``string_seed(SEED, i)``) give the same
paper saddles. So an engine change to ``fast``, or a knob (``--set move_cap=0.25``), is judged here in minutes:
per string, fast's status and whether it linked, beside what paper and fast did in the recorded run.

The recorded file holds energies, not coordinates, so "same saddle" is judged here by energy: fast's saddle (or
the saddle it bridged from, ``unlinked_saddle``) within a relative 1e-5 of paper's. Distinct saddles of the scene
table differ by more than 1e-4 relative; the same saddle found by both methods agrees to 1e-6 (paper stops at
|grad V| ~ 1e-5). Speed is not measured here: CPU time per string (the first one's includes loading the compiled
loops) is reported only beside the recorded fast time of the same string, which another machine may have set. ``--recheck-paper`` re-runs paper on the strings
it ended ``not_linked`` (only its saddle check can differ from the recorded run's: the climb is the same), for
an engine change to that check. Writes ``scenes_fast_only.json`` (default benchmarks/results/).
"""

from __future__ import annotations

import argparse
import json
import resource
import time

from benchmarks.bench_scenes import PAPER_STEPS, SCENES_BY_NAME, SEED, VERIFIED_SADDLE, growth_by_phi
from benchmarks.common import log, write_json

SAME_ENERGY_REL = 1e-5


def _same_energy(a, b) -> bool:
    return a is not None and b is not None and abs(a - b) <= SAME_ENERGY_REL * max(abs(a), abs(b))


def _knob(text: str):
    from hydra_db.errors import HydraInputError
    from hydra_db.params import HSMParams

    name, sep, value = text.partition("=")
    defaults = HSMParams()
    if not sep or not hasattr(defaults, name):
        raise HydraInputError(f"--set takes KNOB=VALUE with an HSMParams field as KNOB, got {text!r}")
    kind = type(getattr(defaults, name))
    if kind is bool:
        if value not in ("true", "false"):
            raise HydraInputError(f"--set {name} takes true or false, got {value!r}")
        return name, value == "true"
    return name, kind(value)


def _paper_again(pot, x_min, seed: int) -> dict:
    """paper on one string with this tree's saddle check (the paper climb itself is the recorded one)."""
    from hydra_db.engine import climb, descend_from_saddle
    from hydra_db.params import HSMParams

    paper = HSMParams.for_system(pot, method="paper", n_step_max=PAPER_STEPS if pot.n_particles > 24 else 100_000)
    c = climb(pot, x_min, paper, seed)
    d = descend_from_saddle(pot, c.saddle, x_min, paper, c.unstable_mode) if c.success else None
    return {"status": c.status, "linked": bool(c.success and d is not None and d.status == "converged"),
            "energy": c.energy, "rechecked": True}


def run_scene(name: str, recorded: dict, overrides: dict, recheck_paper: bool = False,
              n_strings: int | None = None) -> dict:
    """fast on the scene's strings (``n_strings``, default the scene's own count; strings beyond the recorded
    ones have no recorded outcome to compare with, only fast's own)."""
    from hydra_db.engine import climb, descend, descend_from_saddle
    from hydra_db.engine.hydra import string_seed
    from hydra_db.params import HSMParams
    from hydra_db.systems import get_system

    scene = SCENES_BY_NAME[name]
    system = get_system(scene.system, **scene.options)
    pot = system.potential
    x_min = descend(pot, system.start, HSMParams.for_system(pot, method="fast")).x
    fast = HSMParams.for_system(pot, method="fast", **overrides)
    strings = []
    n_strings = scene.n_strings if n_strings is None else n_strings
    for i in range(n_strings):
        rec = recorded["strings"][i] if i < len(recorded["strings"]) else {"fast": {}}
        c0 = time.process_time()
        c = climb(pot, x_min, fast, string_seed(SEED, i))
        d = descend_from_saddle(pot, c.saddle, x_min, fast, c.unstable_mode) if c.success else None
        energy = c.energy if c.status in VERIFIED_SADDLE else None
        unlinked = None if c.unlinked_saddle is None else float(pot.energy(c.unlinked_saddle))
        paper = rec.get("paper")
        if recheck_paper and paper and paper["status"] == "not_linked":
            paper = _paper_again(pot, x_min, string_seed(SEED, i))
        out = {"status": c.status, "linked": bool(c.success and d is not None and d.status == "converged"),
               "energy": energy, "unlinked_energy": unlinked, "cpu_s": time.process_time() - c0,
               "recorded_fast": {k: rec["fast"].get(k) for k in ("status", "linked", "energy", "cpu_s")}}
        if paper:
            out["paper"] = {k: paper.get(k) for k in ("status", "linked", "energy", "rechecked")}
            out["same_saddle"] = (_same_energy(energy, paper["energy"]) or _same_energy(unlinked, paper["energy"])
                                  if paper["status"] in VERIFIED_SADDLE else None)
        strings.append(out)
        log(f"{name} {i}: {c.status} linked={out['linked']} E={energy} (bridged from {unlinked}) | recorded fast "
            f"{rec['fast'].get('status')} | paper {paper and paper['status']} same={out.get('same_saddle')} | "
            f"{out['cpu_s']:.1f} s CPU")
    paper_linked = [s for s in strings if s.get("paper", {}).get("linked")]
    paper_on_saddle = [s for s in strings if s.get("same_saddle") is not None]
    n_linked = sum(s["linked"] for s in strings)
    return {"scene": name, "n_strings": len(strings), "fast_linked": n_linked,
            # every string's CPU time (the first one's includes loading the compiled loops) over the linked ones
            "cpu_per_linked_s": sum(s["cpu_s"] for s in strings) / n_linked if n_linked else None,
            "cpu_s_range": [min(s["cpu_s"] for s in strings), max(s["cpu_s"] for s in strings)],
            "recorded_fast_linked": sum(bool(s["recorded_fast"].get("linked")) for s in strings),
            "paper_linked": len(paper_linked) if "paper" in recorded["strings"][0] else None,
            "paper_rechecked": sum(bool(s.get("paper", {}).get("rechecked")) for s in strings),
            "same_saddle_where_paper_linked": [sum(s["linked"] and s["same_saddle"] for s in paper_linked),
                                               len(paper_linked)],
            "same_saddle_where_paper_on_saddle": [sum(bool(s["same_saddle"]) for s in paper_on_saddle),
                                                  len(paper_on_saddle)],
            "jammed": SCENES_BY_NAME[name].jammed, "strings": strings,
            # the process's peak so far (scenes run in order in one process: a scene's own with --scenes NAME)
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--against", required=True, help="a scenes.json written by bench_scenes")
    ap.add_argument("--scenes", default=None, help="comma-separated scene names (default: every scene recorded)")
    ap.add_argument("--set", action="append", default=[], metavar="KNOB=VALUE", help="an HSMParams knob for fast")
    ap.add_argument("--recheck-paper", action="store_true",
                    help="re-run paper where it ended not_linked, to judge its saddle with this tree's link check")
    ap.add_argument("--strings", type=int, default=None, metavar="N",
                    help="strings per scene (default: each scene's own; those beyond the recorded ones are compared "
                         "with nothing, e.g. disks4096-phi0.86 over 8 strings for its CPU time per linked saddle)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    if args.strings is not None and args.strings < 1:
        ap.error(f"--strings must be a positive integer, got {args.strings}")
    from hydra_db.blas import one_blas_thread

    one_blas_thread()
    with open(args.against) as fh:
        recorded = {s["scene"]: s for s in json.load(fh)["scenes"] if s.get("strings")}
    names = args.scenes.split(",") if args.scenes else [n for n in SCENES_BY_NAME if n in recorded]
    missing = [n for n in names if n not in recorded]
    if missing:
        ap.error(f"scene(s) {missing} not in {args.against}; recorded: {sorted(recorded)}")
    overrides = dict(_knob(text) for text in args.set)
    results = []
    for name in names:
        results.append(run_scene(name, recorded[name], overrides, args.recheck_paper, args.strings))
        jammed = [r for r in results if r["jammed"]]
        totals = {"fast_linked": [sum(r["fast_linked"] for r in jammed), sum(r["n_strings"] for r in jammed)],
                  "recorded_fast_linked": [sum(r["recorded_fast_linked"] for r in jammed),
                                           sum(r["n_strings"] for r in jammed)]}
        for key in ("same_saddle_where_paper_linked", "same_saddle_where_paper_on_saddle"):
            totals[key] = [sum(r[key][0] for r in results), sum(r[key][1] for r in results)]
        totals["scenes_where_fast_links_fewer_than_paper"] = [
            r["scene"] for r in results if r["paper_linked"] is not None and r["fast_linked"] < r["paper_linked"]]
        totals["growth"] = growth_by_phi([(r["scene"], r["cpu_per_linked_s"]) for r in results])
        path = write_json({"against": args.against, "overrides": overrides, "seed": SEED, "totals": totals,
                           "scenes": results}, "scenes_fast_only.json", args.out)
        log(f"{name}: fast {results[-1]['fast_linked']}/{results[-1]['n_strings']} linked (recorded "
            f"{results[-1]['recorded_fast_linked']}); totals {json.dumps(totals)}")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

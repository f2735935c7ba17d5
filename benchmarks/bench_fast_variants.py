"""CPU of ``fast`` under knob sets side by side: a change to fast judged for its cost in one run.

    python -m benchmarks.bench_fast_variants --scenes paper24,disks64-phi0.9 --variant "" \\
        --variant "fast_integrator=rkl2 move_cap=1.0" [--repeats 3] [--out DIR]

Per scene of bench_scenes (its minimum, descended with fast's defaults, and its strings), every variant climbs
every string and descends from every verified saddle, as bench_scenes times fast: CPU (process time) per
variant and round, the variants interleaved round by round so a noisy neighbour hits them alike, after one
warm-up round (compilation). Reported: the median and spread of each variant's CPU and of its ratio to the
first variant, its gradient calls and linked strings (both deterministic), and CPU per linked string. The
paper method's time does not change with fast's knobs, so a ratio here rescales a paper-vs-fast speed-up
bench_scenes measured. Writes ``fast_variants.json`` (default benchmarks/results/).
"""

from __future__ import annotations

import argparse

from benchmarks.bench_scenes import SCENES_BY_NAME, SEED, _string
from benchmarks.bench_scenes_fast import _knob
from benchmarks.common import log, ratio_spread, spread, write_json


def _variant(text: str) -> dict:
    return dict(_knob(item) for item in text.split())


def _one_round(pot, x_min, params, n_strings: int) -> tuple[float, int, int]:
    """CPU seconds, gradient calls and linked strings of one pass over the scene's strings, each string climbed
    and descended as bench_scenes times it (bench_scenes._string)."""
    from hydra_db.engine.hydra import string_seed

    records = [_string(pot, x_min, params, string_seed(SEED, i)) for i in range(n_strings)]
    return (sum(r["cpu_s"] for r in records), sum(r["grad_calls"] for r in records),
            sum(r["linked"] for r in records))


def run_scene(name: str, variants: list[dict], repeats: int) -> dict:
    from hydra_db.engine import descend
    from hydra_db.params import HSMParams
    from hydra_db.systems import get_system

    scene = SCENES_BY_NAME[name]
    system = get_system(scene.system, **scene.options)
    pot = system.potential
    x_min = descend(pot, system.start, HSMParams.for_system(pot, method="fast")).x
    params = [HSMParams.for_system(pot, method="fast", **v) for v in variants]
    rounds: list[list[tuple[float, int, int]]] = [[] for _ in variants]
    for r in range(repeats + 1):  # round 0 warms up (compilation) and is not kept
        for k, p in enumerate(params):
            result = _one_round(pot, x_min, p, scene.n_strings)
            if r:
                rounds[k].append(result)
    cpu = [[t for t, _, _ in rs] for rs in rounds]
    out = []
    for k, v in enumerate(variants):
        _, calls, linked = rounds[k][0]
        med = spread(cpu[k])["median"]
        out.append({"knobs": v, "cpu_s": spread(cpu[k]), "ratio_to_first": ratio_spread(cpu[k], cpu[0]),
                    "grad_calls": calls, "linked": linked, "n_strings": scene.n_strings,
                    "cpu_ms_per_linked": None if not linked else 1e3 * med / linked})
        log(f"{name} {v or 'defaults'}: CPU {med:.3f} s, x{out[-1]['ratio_to_first']['median']:.3f} of the first, "
            f"{calls} gradient calls, {linked}/{scene.n_strings} linked")
    return {"scene": name, "variants": out}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", required=True, help="comma-separated bench_scenes scene names")
    ap.add_argument("--variant", action="append", required=True, metavar="'KNOB=VALUE ...'",
                    help="a set of HSMParams knobs for fast ('' for the defaults); the first is the baseline")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    names = args.scenes.split(",")
    unknown = [n for n in names if n not in SCENES_BY_NAME]
    if unknown:
        ap.error(f"unknown scene(s) {unknown}; known: {sorted(SCENES_BY_NAME)}")
    if args.repeats < 1:
        ap.error(f"--repeats must be >= 1, got {args.repeats}")
    variants = [_variant(v) for v in args.variant]
    results = [run_scene(name, variants, args.repeats) for name in names]
    path = write_json({"seed": SEED, "repeats": args.repeats, "scenes": results},
                      "fast_variants.json", args.out)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

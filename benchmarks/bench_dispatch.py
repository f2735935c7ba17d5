"""What it costs to call a compiled engine loop, with and without the memo of the kernel's addresses.

    python -m benchmarks.bench_dispatch [--quick] [--repeats R] [--out DIR]

The compiled loops take the potential's kernel as a first-class function; numba looks up its addresses on
every call of a loop (engine.loops.use_kernel_address_memo). Measured side by side in one process, the memo
switched on and off between rounds (interleaved):
- one call of the flow loop that takes no step (one kernel evaluation): what a call costs beyond its work;
- the fast method's 24 paper24 strings, descent to the next minimum included, CPU per string without the link
  check (as bench_scenes counts it): what the lookups cost a user. The strings must end the same either way.
Writes benchmarks/results/dispatch.json.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from benchmarks.common import fmt, log, markdown_table, ratio_spread, side_by_side, spread, write_json


def _loop_call(system):
    from hydra_db.engine import loops

    fn, args = system.potential.numba_kernel()
    x = np.array(system.start, dtype=np.float64).ravel()  # a writable copy: the loop moves x in place
    path = np.empty((4, x.size))
    state = np.zeros(1, dtype=loops.FLOW_STATE)
    controls = loops.flow_controls(1e-3, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0)  # n_step_max 0: evaluate, stop
    loop = loops.compiled("flow", args)

    def call():
        loop(fn, args, x, controls, path, state)

    return call


def _strings(system, n_strings: int):
    from hydra_db.engine import climb, descend, descend_from_saddle
    from hydra_db.engine.hydra import string_seed
    from hydra_db.params import HSMParams

    pot = system.potential
    params = HSMParams.for_system(pot, method="fast")
    x_min = descend(pot, system.start, params).x
    seeds = [string_seed(1, i) for i in range(n_strings)]

    def run():
        cpu, ends = 0.0, []
        for seed in seeds:
            t0 = time.process_time()
            c = climb(pot, x_min, params, seed)
            d = descend_from_saddle(pot, c.saddle, x_min, params, c.unstable_mode) if c.success else None
            cpu += time.process_time() - t0 - c.timings.get("link_s", 0.0)
            ends.append((str(c.status), c.saddle.tobytes(), None if d is None else d.minimum.tobytes()))
        return cpu / n_strings, ends

    return run


def run(quick: bool = False, out_dir=None, repeats: int | None = None) -> dict:
    from hydra_db.engine import loops
    from hydra_db.systems import get_system

    system = get_system("paper24")
    repeats = repeats or (3 if quick else 9)
    call = _loop_call(system)

    def with_memo():
        loops.use_kernel_address_memo(True)
        call()

    def numba_lookup():
        loops.use_kernel_address_memo(False)
        call()

    log("[dispatch] one flow-loop call, memo on / off")
    calls = side_by_side({"memo": with_memo, "numba_lookup": numba_lookup}, repeats=repeats, warmup=2, inner=200,
                         timer=time.process_time)
    loops.use_kernel_address_memo(True)

    log("[dispatch] paper24 fast strings, memo on / off")
    strings = _strings(system, 8 if quick else 24)
    strings()  # load the compiled loops
    times = {"memo": [], "numba_lookup": []}
    ends = {}
    for _ in range(repeats):
        for name, on in (("memo", True), ("numba_lookup", False)):
            loops.use_kernel_address_memo(on)
            t, ends[name] = strings()
            times[name].append(t)
    loops.use_kernel_address_memo(True)
    result = {
        "benchmark": "dispatch", "quick": quick,
        "loop_call_s": calls,
        "paper24_fast_cpu_s_per_string_without_link": {name: spread(v) for name, v in times.items()},
        "paper24_memo_over_numba_lookup": ratio_spread(times["memo"], times["numba_lookup"]),
        "same_strings": ends["memo"] == ends["numba_lookup"],
    }
    write_json(result, "dispatch.json", out_dir)
    return result


def table(result: dict) -> str:
    call = result["loop_call_s"]["times_s"]
    strings = result["paper24_fast_cpu_s_per_string_without_link"]
    ratio = result["paper24_memo_over_numba_lookup"]
    rows = [
        ["one compiled-loop call (flow loop, no step)", f"{fmt(1e6 * call['memo']['median'])} us",
         f"{fmt(1e6 * call['numba_lookup']['median'])} us", "-"],
        ["paper24, fast, CPU per string without the link check", f"{fmt(1e3 * strings['memo']['median'])} ms",
         f"{fmt(1e3 * strings['numba_lookup']['median'])} ms",
         f"{fmt(ratio['median'])} (min-max {fmt(ratio['min'])}-{fmt(ratio['max'])}); same strings: "
         f"{result['same_strings']}"],
    ]
    return markdown_table(["what", "memo", "numba's lookup", "memo / lookup"], rows)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--repeats", type=int, default=None, help="rounds of each side (default 9, --quick 3)")
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    print(table(run(quick=args.quick, out_dir=args.out, repeats=args.repeats)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""BLAS threads: the engine's process pools as a user starts them, against the same runs with one BLAS thread
set by hand.

    /work/venv/bin/python -m benchmarks.bench_blas [--quick] [--repeats R] [--code DIR] [--out DIR]

Two commands at N = 64 (``--system disks --n 64 --phi 0.9``, method fast), each a fresh ``hydra-db`` process:

- ``explore --workers 2`` into a fresh SQLite file, stopped after ``--max-minima`` opened minima;
- ``climb --processes 2``: one Hydra step whose strings run on the string pool (two spawned children).

Each runs *as is* (the environment without any thread-count variable, so every BLAS library would start a
thread per core) and *by hand* (``OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1``), interleaved (as is, by hand,
as is, ...) after one warm-up run, and the result is the spread of the per-round ratios t(as is) /
t(by hand): 1 when the code limits its own processes (hydra_db.blas), up to 1.8x here before it did (issue 10).
``--code DIR`` runs another checkout's code (e.g. a commit before the limit) for comparison.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from .common import ROOT, fmt, log, markdown_table, ratio_spread, spread, write_json

SYSTEM = ["--system", "disks", "--n", "64", "--phi", "0.9"]
BY_HAND = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
TARGET_RATIO = 1.15  # issue 10: as-is wall time at most 1.15x the by-hand run's


def _environment(by_hand: bool, code: Path) -> dict[str, str]:
    from hydra_db.blas import THREAD_ENV_VARS

    env = {k: v for k, v in os.environ.items() if k not in THREAD_ENV_VARS}  # "as is": no thread count anywhere
    env["PYTHONPATH"] = str(code)
    if by_hand:
        env.update(BY_HAND)
    return env


def _commands(max_minima: int, n_strings: int, workdir: Path) -> dict[str, callable]:
    """name -> (fresh database per call) argument list of a ``hydra-db`` command."""
    counter = iter(range(10**6))

    def explore_args() -> list[str]:
        db = workdir / f"explore-{next(counter)}.db"
        return ["explore", "--db", f"sqlite:///{db}", *SYSTEM, "--workers", "2", "--max-minima", str(max_minima),
                "--n-strings", str(n_strings), "--seed", "1"]

    def climb_args() -> list[str]:
        return ["climb", *SYSTEM, "--processes", "2", "--n-strings", str(n_strings), "--seed", "1"]

    return {"explore_workers_2": explore_args, "climb_processes_2": climb_args}


def _timed(args: list[str], env: dict[str, str], cwd: Path, timeout_s: float) -> float:
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "hydra_db", *args], env=env, cwd=cwd, capture_output=True, text=True,
                          timeout=timeout_s)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"hydra-db {' '.join(args)} exited {proc.returncode}: {proc.stderr[-2000:]}")
    return wall


def run(quick: bool = False, out_dir=None, repeats: int | None = None, code: str | None = None) -> dict:
    repeats = repeats or (1 if quick else 3)
    max_minima, n_strings = 1, (2 if quick else 4)
    code_dir = Path(code).resolve() if code else ROOT
    cases: dict[str, dict] = {}
    with tempfile.TemporaryDirectory(prefix="bench_blas_") as tmp:
        workdir = Path(tmp)
        for name, make_args in _commands(max_minima, n_strings, workdir).items():
            # one warm-up run fills the numba and page caches
            log(f"[blas] {name} warm-up: {_timed(make_args(), _environment(True, code_dir), workdir, 600):.2f} s")
            times = {"as_is": [], "by_hand": []}
            for rnd in range(repeats):
                for variant in times:
                    wall = _timed(make_args(), _environment(variant == "by_hand", code_dir), workdir, 600)
                    log(f"[blas] {name} {variant} round {rnd + 1}: {wall:.2f} s")
                    times[variant].append(wall)
            ratio = ratio_spread(times["as_is"], times["by_hand"])
            cases[name] = {"command": " ".join(["hydra-db", *make_args()]), "wall_s": {k: spread(v) for k, v in times.items()},
                           "walls_s": times, "ratio_as_is_over_by_hand": ratio,
                           "meets_target": ratio["median"] is not None and ratio["median"] <= TARGET_RATIO}
    result = {"benchmark": "blas", "quick": quick, "code": str(code_dir), "system": " ".join(SYSTEM),
              "max_minima": max_minima, "n_strings": n_strings, "repeats": repeats, "by_hand_env": BY_HAND,
              "target_ratio": TARGET_RATIO, "cases": cases}
    write_json(result, "blas.json", out_dir)
    return result


def table(result: dict) -> str:
    rows = []
    for name, c in result["cases"].items():
        r = c["ratio_as_is_over_by_hand"]
        rows.append([name, c["wall_s"]["as_is"]["median"], c["wall_s"]["by_hand"]["median"], r["median"],
                     f"{fmt(r['min'])}-{fmt(r['max'])}", "yes" if c["meets_target"] else "no"])
    text = markdown_table(["run", "as is s (median)", "by hand s (median)", "ratio as is / by hand", "ratio min-max",
                           f"<= {result['target_ratio']}"], rows)
    return text + (f"\n\n`{result['system']}`, {result['n_strings']} strings, explore to {result['max_minima']} opened "
                   f"minima; {result['repeats']} interleaved rounds after a warm-up run; code {result['code']}.")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--repeats", type=int, default=None, help="interleaved rounds after the warm-up (default 3, --quick 1)")
    parser.add_argument("--code", default=None, help="checkout whose code to run (default this one)")
    parser.add_argument("--out", default=None, help="output directory (default benchmarks/results)")
    args = parser.parse_args(argv)
    print(table(run(quick=args.quick, out_dir=args.out, repeats=args.repeats, code=args.code)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

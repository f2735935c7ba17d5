"""`hydra-db climb`: one Hydra step from a minimum, without a database.

    hydra-db climb (--system NAME | --system-file FILE) [--start FILE] [--method fast|paper] [--n-strings K]
                   [--seed S] [--extend random|particle] [--dist-ext D] [--n-images M] [--dt ...] [--tol-diff ...]
                   [--processes P] [--json] [-o FILE]

The start (``--start``: a JSON list of positions, N x d; default the system's start configuration) is first
descended to its minimum; then n_strings climbing strings go out from it, unique saddles are descended from,
and a summary table is printed. ``--json`` prints, instead of the table, and ``-o FILE`` writes a JSON
document: minima (minima[0] = the start minimum), saddles with their links, and one record per string, all
with full positions (pinned particles included).
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from ..errors import HydraInputError
from .common import add_hsm_args, add_system_args, params_from_args, system_from_args


def register(subparsers) -> None:
    parser = subparsers.add_parser("climb", help="climb strings from one minimum (one Hydra step, no database)",
                                   description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_system_args(parser)
    parser.add_argument("--start", default=None, metavar="FILE",
                        help="JSON list of positions (N x d) to descend to the start minimum (default: the system's start)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the string extensions (default 0)")
    parser.add_argument("--processes", type=int, default=None,
                        help="worker processes for the strings (default: a pool only when the work pays for it)")
    parser.add_argument("--json", action="store_true",
                        help="print the result as one JSON document on stdout instead of the table")
    parser.add_argument("-o", "--output", default=None, metavar="FILE", help="also write the JSON document to FILE")
    add_hsm_args(parser)
    parser.set_defaults(func=run)


def _read_start(path: str, potential) -> np.ndarray:
    try:
        with open(path) as fh:
            data = json.load(fh)
    except FileNotFoundError:
        raise HydraInputError(f"--start file {path!r} does not exist") from None
    except json.JSONDecodeError as exc:
        raise HydraInputError(f"--start file {path!r} is not valid JSON: {exc}") from None
    if isinstance(data, dict) and "positions" in data:
        data = data["positions"]
    try:
        arr = np.array(data, dtype=np.float64)
    except (TypeError, ValueError):
        raise HydraInputError(f"--start must hold a list of {potential.n_particles} positions of dimension "
                              f"{potential.dim}") from None
    if arr.size != potential.ndof:
        raise HydraInputError(f"--start must hold {potential.n_particles} positions of dimension {potential.dim} "
                              f"({potential.ndof} numbers), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise HydraInputError("--start has NaN or infinite coordinates")
    return arr.reshape(potential.ndof)


def _positions(potential, x) -> list:
    return np.asarray(x, dtype=np.float64).reshape(potential.n_particles, potential.dim).tolist()


def result_json(system, params, step) -> dict:
    """The `--json` document of a HydraStepResult."""
    pot = system.potential
    return {
        "system": system.spec(),
        "params": params.to_dict(),
        "method": params.method,
        "minima": [{"energy": float(m["energy"]), "coords": _positions(pot, m["coords"])} for m in step.minima],
        "saddles": [{"energy": float(s["energy"]), "coords": _positions(pot, s["coords"]),
                     "n_negative": int(s["n_negative"]), "grad_max": float(s["grad_max"]), "linked": bool(s["linked"]),
                     "minima": [0, s["minima"][1]]} for s in step.saddles],
        "strings": [{"status": r.status, "saddle": r.saddle, "steps": int(r.steps), "grad_calls": int(r.grad_calls),
                     "wall_s": float(r.wall_s)} for r in step.strings],
    }


def run(args: argparse.Namespace) -> int:
    import os

    from ..engine import Status, descend, hydra_step

    if args.processes is not None and args.processes < 1:
        raise HydraInputError(f"--processes must be an integer >= 1, got {args.processes}")
    if args.output is not None and not os.path.isdir(os.path.dirname(os.path.abspath(args.output))):
        raise HydraInputError(f"-o: directory {os.path.dirname(os.path.abspath(args.output))!r} does not exist")
    system = system_from_args(args)
    params = params_from_args(args, potential=system.potential)
    pot = system.potential
    x0 = _read_start(args.start, pot) if args.start else np.asarray(system.start, dtype=np.float64)
    start = descend(pot, x0, params)
    if start.status != Status.CONVERGED:
        print(f"hydra-db climb: the start did not descend to a minimum: {start.status}: {start.message}",
              file=sys.stderr)
        return 1
    step = hydra_step(pot, start.x, params, args.seed, processes=args.processes)

    out = sys.stderr if args.json else sys.stdout  # with --json, stdout is the JSON document alone
    print(f"system {system.name}  method {params.method}  start minimum E = {start.energy:.10g} "
          f"(max|grad V| {start.grad_max:.2g})", file=out)
    print(f"{'string':>6} {'status':<14} {'saddle':>6} {'energy':>14} {'steps':>8} {'grad_calls':>10} {'wall_s':>8}",
          file=out)
    for r in step.strings:
        energy = f"{r.energy:.10g}" if r.energy is not None else "-"
        print(f"{r.index:>6} {r.status:<14} {('-' if r.saddle is None else r.saddle):>6} {energy:>14} {r.steps:>8} "
              f"{r.grad_calls:>10} {r.wall_s:>8.3f}", file=out)
    print(f"{'saddle':>6} {'energy':>14} {'barrier':>12} {'grad_max':>9} {'linked':>6} {'minima':>8} {'strings':>7}",
          file=out)
    for k, s in enumerate(step.saddles):
        j = s["minima"][1]
        print(f"{k:>6} {s['energy']:>14.10g} {s['energy'] - start.energy:>12.6g} {s['grad_max']:>9.2g} "
              f"{str(s['linked']):>6} {'0-' + ('?' if j is None else str(j)):>8} {s['n_strings']:>7}", file=out)
    print(step.message, f"({step.wall_s:.2f} s)", file=out)
    if args.json or args.output:
        text = json.dumps(result_json(system, params, step), indent=1)
        if args.json:
            print(text)
        if args.output:
            with open(args.output, "w") as fh:
                fh.write(text + "\n")
    return 0

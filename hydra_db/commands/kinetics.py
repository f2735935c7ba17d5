"""`hydra-db kinetics`: MFPT, rate, committors and the dominant path between two sets of stored minima."""

from __future__ import annotations

import argparse
import json

from ..errors import HydraInputError
from .common import add_db_arg

COMMITTORS_SHOWN = 20  # text output: the committors of this many minima, the rest in --json


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None


def _integer(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None


def register(subparsers) -> None:
    from ..kinetics import MODELS

    p = subparsers.add_parser(
        "kinetics", help="harmonic rates on the stored network: MFPT A -> B, committors, dominant path, KMC",
        description="Harmonic transition-state rates over the stored saddles (k_B = 1, unit masses, T in units of "
                    "epsilon), then the mean first-passage time from A to B (start in A weighted by harmonic "
                    "populations), rate_ab = 1/mfpt, the committor of every minimum and the path of largest "
                    "reactive flux, by sparse linear solves. A and B are database ids of minima (the number in the "
                    "export's node id m<ID>).")
    add_db_arg(p)
    p.add_argument("--run", type=_integer, default=None, metavar="ID", help="run id, needed when the database holds several runs")
    p.add_argument("--temperature", type=_number, required=True, metavar="T", help="temperature in units of epsilon (k_B = 1)")
    p.add_argument("--from", dest="source", required=True, metavar="A[,A2...]", help="start minima (database ids)")
    p.add_argument("--to", dest="sink", required=True, metavar="B[,B2...]", help="target minima (database ids)")
    p.add_argument("--model", choices=MODELS, default="htst",
                   help="htst: Vineyard (inertial dynamics, default); overdamped: Langer/Kramers with friction 1")
    p.add_argument("--kmc", type=_integer, default=None, metavar="N",
                   help="also run N kinetic Monte Carlo trajectories and report their MFPT and standard error")
    p.add_argument("--seed", type=_integer, default=0, help="KMC seed (default 0)")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=cmd_kinetics)


def kinetics_of_run(db_url: str, run_id: int | None, **request) -> dict:
    """Open the database, read the run's network and compute (hydra_db.kinetics.compute_kinetics)."""
    from ..kinetics import compute_kinetics
    from ..store import open_db
    from ..store.harmonic import read_network
    from ..store.runs import select_run

    db = open_db(db_url, create=False, write=False)
    try:
        run = db.read(select_run, run_id)
        if run is None:
            raise HydraInputError("--db: the database has no run yet; start one with `hydra-db explore`")
        minima, saddles = read_network(db, run.id)
    finally:
        db.dispose()
    return compute_kinetics(minima, saddles, run_id=run.id, **request)


def cmd_kinetics(args: argparse.Namespace) -> int:
    from ..kinetics import check_kmc, check_model, check_temperature, parse_ids

    # the inputs that need no database first (nothing is opened or computed for a bad one)
    temperature = check_temperature(args.temperature)
    check_model(args.model)
    source, sink = parse_ids(args.source, "--from"), parse_ids(args.sink, "--to")
    if args.kmc is not None:
        check_kmc(args.kmc)
    out = kinetics_of_run(args.db, args.run, temperature=temperature, source=source, sink=sink, model=args.model,
                          kmc=args.kmc, seed=args.seed)
    if args.json:
        print(json.dumps(out, indent=2, allow_nan=False))
        return 0
    print(f"run {out['run']}: {out['model']} at T = {out['temperature']:g}, from {out['from']} to {out['to']} "
          f"({out['n_minima']} minima, {out['n_saddles']} saddles in their part of the network)")
    print(f"  mfpt    = {_g(out['mfpt'], out['ln_mfpt'])}")
    print(f"  rate_ab = {_g(out['rate_ab'], -out['ln_mfpt'])}")
    if "kmc" in out:
        k = out["kmc"]
        print(f"  kmc     = {k['mfpt']:.6g} +- {k['stderr']:.2g} (standard error; {k['completed']} of {k['n']} "
              f"trajectories, seed {k['seed']}, {k['mean_hops']:.3g} hops each on average)")
    path = out["dominant_path"]
    steps = [f"m{m}" + (f" -s{s}-" if k < len(path["saddles"]) else "")
             for k, (m, s) in enumerate(zip(path["minima"], path["saddles"] + [None]))]
    share = "" if path["bottleneck_share"] is None else f"; its bottleneck carries {path['bottleneck_share']:.3g} of the flux"
    print(f"  dominant path: {' '.join(steps)}{share}")
    if out["dimension_mismatch"]:
        print(f"  warning: saddles {out['dimension_mismatch']} differ from a minimum of theirs in the number of zero "
              "modes; their rates mix dimensions (README, kinetics)")
    q = sorted(out["committor"].items(), key=lambda kv: (kv[1], int(kv[0])))
    shown = q if len(q) <= COMMITTORS_SHOWN else q[:COMMITTORS_SHOWN // 2] + q[-COMMITTORS_SHOWN // 2:]
    print(f"  committor (probability to reach B before A){'' if len(q) <= COMMITTORS_SHOWN else ', lowest and highest; all with --json'}:")
    print("   " + "  ".join(f"{m}: {v:.4g}" for m, v in shown))
    print(f"  solver: {out['solver']}, relative residual {out['residual']:.1e}")
    return 0


def _g(value: float | None, ln_value: float) -> str:
    return f"{value:.6g}" if value is not None else f"exp({ln_value:.6g}) (beyond double precision)"

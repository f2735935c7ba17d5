"""`hydra-db analyze pairwise | basin-radius | saddles` (the paper's Sec. 4 experiments) and `hydra-db tune`.

Every analysis reads a stored run (``--db URL [--run ID]``) or, given ``--system``/``--system-file``,
computes its sample from scratch (a short breadth-first exploration, then the experiment). It writes
``OUT/<analysis>.png`` and ``OUT/<analysis>.json`` (data behind the figure, suggested value under
``suggested``) and prints the suggestion.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from ..errors import HydraInputError
from .common import add_db_arg, add_hsm_args, add_json_arg, add_system_args, emit, group_usage, params_from_args, system_from_args

DEFAULT_DELTAS = "0.02:0.40:20"
DEFAULT_GRID = "20,40,60,80,100"
# Stored minima analysed by basin-radius (and by saddles when it must climb fresh strings) without --n-minima.
DB_SAMPLE_MINIMA = 20


def parse_grid(text: str, name: str, integer: bool = False) -> np.ndarray:
    """``"a:b:n"`` (n evenly spaced values from a to b) or a comma list; must be non-empty and increasing."""
    from ..analysis.knee import check_grid

    try:
        if ":" in text:
            a, b, n = text.split(":")
            values = np.linspace(float(a), float(b), int(n))
        else:
            values = np.array([float(v) for v in text.split(",") if v.strip()])
    except ValueError:
        raise HydraInputError(f"{name}: cannot read {text!r}; give 'start:stop:count' or a comma list") from None
    g = check_grid(values, name, min_size=1)
    if integer:
        if np.any(g != np.round(g)) or np.any(g < 1):
            raise HydraInputError(f"{name} must hold integers >= 1, got {text!r}")
        g = g.astype(int)
    return g


def at_least(low: int):
    """argparse type: an integer >= low (argparse names the flag in its error message)."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer >= {low}, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be an integer >= {low}, got {value}")
        return value

    parse.__name__ = f"integer >= {low}"
    return parse


def _from_scratch(args) -> bool:
    return bool(getattr(args, "system", None) or getattr(args, "system_file", None))


def _common(p: argparse.ArgumentParser, default_out: str = "analysis") -> None:
    add_db_arg(p)
    p.add_argument("--run", type=int, default=None, help="run id (default: the database's only run)")
    add_system_args(p, default=None)
    add_hsm_args(p)
    p.add_argument("--out", default=default_out, metavar="DIR", help=f"output directory (default {default_out})")
    p.add_argument("--seed", type=at_least(0), default=0, help="seed of every random draw (default 0)")
    p.add_argument("--processes", type=at_least(1), default=None, help="worker processes (default: all cores)")
    p.add_argument("--n-minima", type=at_least(1), default=None,
                   help=f"minima to analyse: a seeded sample of the stored ones (basin-radius and fresh saddle climbs "
                        f"default to {DB_SAMPLE_MINIMA}); from scratch: how many to find")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar on stderr (there is none anyway when stdout is not a terminal)")
    add_json_arg(p)


def _progress(args) -> bool:
    return not args.no_progress


class Source:
    """The minima (and their potential, parameters, stored run) an analysis starts from."""

    def __init__(self, args, default_n_minima: int, need_attempts: bool = False,
                 db_sample: int | None = None) -> None:
        """``default_n_minima``: minima found from scratch; ``db_sample``: default seeded sample of a stored
        run's minima (None: all of them) when ``--n-minima`` is not given."""
        self.run = None
        self.saddles: list = []
        if _from_scratch(args):
            from ..analysis.sampling import explore_minima

            self.system = system_from_args(args)
            self.params = params_from_args(args, potential=self.system.potential)
            n = default_n_minima if args.n_minima is None else args.n_minima
            ex = explore_minima(self.system, self.params, n, args.seed, progress=_progress(args))
            self.minima = ex.minima[:n]
            self.ids = list(range(len(self.minima)))
            self.exploration = ex
            self.saddles = ex.saddles
            self.label = f"from scratch: system {self.system.name}, {len(ex.minima)} minima after {ex.n_steps} Hydra steps"
        else:
            from ..analysis.dbread import load_run
            from ..analysis.experiments import choose

            run = load_run(args.db, args.run, attempts=need_attempts)
            self.run = run
            self.system = run.system
            self.params = params_from_args(args, base=run.params)
            pick = choose(len(run.minima), db_sample if args.n_minima is None else args.n_minima, args.seed)
            self.minima = [run.minima[i].coords for i in pick]
            self.ids = [run.minima[i].id for i in pick]
            self.saddles = [s.coords for s in run.saddles]
            self.label = f"{args.db} run {run.run_id}: {len(run.minima)} minima, {len(run.saddles)} saddles stored"

    @property
    def potential(self):
        return self.system.potential


def _report(args, data: dict, written: list[str]) -> None:
    lines = [f"{data['analysis']}: {data.get('source', '')}"]
    if data.get("message"):
        lines.append(f"  {data['message']}")
    lines.append(f"  suggested: {json.dumps(data['suggested'])}")
    lines += [f"  wrote {path}" for path in written]
    emit(args, {"analysis": data["analysis"], "source": data.get("source"), "message": data.get("message"),
                "suggested": data["suggested"], "files": written}, lines)


# -------------------------------------------------------------------------------- pairwise
def cmd_pairwise(args) -> int:
    from ..analysis.experiments import choose, pairwise_experiment
    from ..analysis.report import write_pairwise

    src = Source(args, default_n_minima=4)
    minima, saddles = src.minima, src.saddles
    if _from_scratch(args):
        # every converged string's saddle, degenerate copies included (the experiment's "possibly degenerate" set)
        from ..analysis.sampling import climb_from_minima

        k = args.strings or src.params.n_strings
        sample = climb_from_minima(src.potential, src.minima, k, src.params, args.seed, args.processes,
                                   progress=_progress(args))
        saddles = sample.raw_saddles()
    minima = [minima[i] for i in choose(len(minima), args.max_points, args.seed)]
    saddles = [saddles[i] for i in choose(len(saddles), args.max_points, args.seed + 1)]
    data = pairwise_experiment(src.potential, minima, saddles, args.bin_width, args.noise_fraction, args.min_gap,
                               _progress(args), src.label)
    for s in data["sets"]:
        sug = s["suggestion"]
        if sug:
            data.setdefault("messages", []).append(f"{s['kind']}: {sug['message']}; tol = {sug['tol']:.3g}")
        else:
            data.setdefault("messages", []).append(s["skipped"])
    data["message"] = "\n  ".join(data["messages"])
    _report(args, data, write_pairwise(data, args.out))
    return 0


# -------------------------------------------------------------------------------- basin radius
def cmd_basin(args) -> int:
    from ..analysis.experiments import basin_experiment
    from ..analysis.report import write_basin

    deltas = parse_grid(args.deltas, "--deltas")
    src = Source(args, default_n_minima=6, db_sample=DB_SAMPLE_MINIMA)
    if not src.minima:
        raise HydraInputError("the basin-radius analysis needs at least 1 minimum; the run holds none")
    data = basin_experiment(src.potential, src.minima, deltas, args.n_directions, src.params, args.seed,
                            args.processes, src.ids, _progress(args), src.label)
    _report(args, data, write_basin(data, args.out))
    return 0


# -------------------------------------------------------------------------------- saddles
def saddle_attempts(args, src, grid) -> tuple[list, str]:
    """Stored attempts when the run has them for enough minima, else fresh climbs from the source's minima."""
    from ..analysis.experiments import attempts_from_run
    from ..analysis.saddle_counts import MIN_MINIMA_SADDLES
    from ..analysis.sampling import climb_from_minima

    k_max = int(grid[-1])
    if src.run is not None:
        stored, n_with_any = attempts_from_run(src.run, k_max)
        if args.n_minima is not None:
            stored = stored[: args.n_minima]
        if len(stored) >= MIN_MINIMA_SADDLES:
            return stored, f"stored string attempts of {len(stored)} minima (no strings recomputed)"
        if args.stored_only:
            raise HydraInputError(
                f"the saddle-count analysis needs at least {MIN_MINIMA_SADDLES} minima with {k_max} stored string "
                f"attempts each; the run has {len(stored)} (of {n_with_any} minima with any attempts). "
                "Lower --grid, or drop --stored-only to climb fresh strings")
        print(f"analyze saddles: only {len(stored)} minima have {k_max} stored attempts; climbing {k_max} fresh "
              f"strings from {len(src.minima)} minima", file=sys.stderr)
    if len(src.minima) < MIN_MINIMA_SADDLES:
        raise HydraInputError(f"the saddle-count analysis needs at least {MIN_MINIMA_SADDLES} minima; "
                              f"{len(src.minima)} available")
    sample = climb_from_minima(src.potential, src.minima, k_max, src.params, args.seed, args.processes, src.ids,
                               progress=_progress(args))
    return sample.attempts, f"{k_max} fresh strings from each of {len(src.minima)} minima"


def cmd_saddles(args) -> int:
    from ..analysis.experiments import saddles_experiment
    from ..analysis.report import write_saddles

    grid = parse_grid(args.grid, "--grid", integer=True)
    src = Source(args, default_n_minima=4, need_attempts=True, db_sample=DB_SAMPLE_MINIMA)
    attempts, how = saddle_attempts(args, src, grid)
    data = saddles_experiment(attempts, grid, f"{src.label}; {how}")
    _report(args, data, write_saddles(data, args.out))
    return 0


# -------------------------------------------------------------------------------- tune
def cmd_tune(args) -> int:
    from ..analysis.tune import tune

    system = system_from_args(args)
    params = params_from_args(args, potential=system.potential)
    result = tune(system, params, out_dir=args.out, n_minima=args.n_minima or 4, grid=parse_grid(args.grid, "--grid", True),
                  deltas=parse_grid(args.deltas, "--deltas"), n_directions=args.n_directions, rounds=args.rounds,
                  seed=args.seed, processes=args.processes, progress=_progress(args))
    emit(args, {"suggested": result["suggested"], "params_file": result["params_file"], "log": result["log"]},
         [*result["log"], f"suggested parameters: {json.dumps(result['suggested'])}",
          f"wrote {result['params_file']} (use: hydra-db explore --params {result['params_file']})"])
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("analyze", help="the paper's parameter-selection experiments (Figs. 4-8)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="analysis", metavar="ANALYSIS")
    p.set_defaults(func=lambda a: group_usage(p))

    pw = sub.add_parser("pairwise", help="histogram of log10 pairwise distances of minima and saddles; suggests tol",
                        description="Fig. 4: stored minima and saddles (--db), or from scratch (--system) the distinct "
                                    "minima of a short run and the saddle of every converged string, copies included. "
                                    "`hydra-db tune` also adds copies of the minima (basin-radius descents).")
    _common(pw)
    pw.add_argument("--bin-width", type=float, default=0.1, help="histogram bin width in decades (default 0.1)")
    pw.add_argument("--noise-fraction", type=float, default=0.0,
                    help="fraction of distances allowed inside the gap (default 0: an empty gap)")
    pw.add_argument("--min-gap", type=float, default=0.5, help="narrowest gap in decades (default 0.5)")
    pw.add_argument("--max-points", type=at_least(2), default=2000, help="seeded sample of at most this many points per kind")
    pw.add_argument("--strings", type=at_least(1), default=None, help="from scratch: strings per minimum (default n_strings)")
    pw.set_defaults(func=cmd_pairwise)

    br = sub.add_parser("basin-radius", help="fraction of perturbed minima that descend back; suggests dist_ext")
    _common(br)
    br.add_argument("--deltas", default=DEFAULT_DELTAS, help=f"perturbation grid 'start:stop:count' or list (default {DEFAULT_DELTAS})")
    br.add_argument("--n-directions", type=at_least(1), default=20, help="random directions per minimum (default 20)")
    br.set_defaults(func=cmd_basin)

    sd = sub.add_parser("saddles", help="distinct saddles against strings sent; suggests n_strings")
    _common(sd)
    sd.add_argument("--grid", default=DEFAULT_GRID, help=f"numbers of strings K (default {DEFAULT_GRID})")
    sd.add_argument("--stored-only", action="store_true", help="never climb fresh strings; fail if the run lacks attempts")
    sd.set_defaults(func=cmd_saddles)

    t = subparsers.add_parser("tune", help="short run + the three experiments -> a parameter file for explore --params",
                              description="Iterative parameter choice (paper Sec. 4): a short conservative run, the "
                                          "pairwise, basin-radius and saddle-count experiments, and a parameter file.")
    add_system_args(t, default="paper24")
    add_hsm_args(t)
    t.add_argument("--out", default="tune", metavar="DIR", help="output directory (default tune)")
    t.add_argument("--seed", type=at_least(0), default=0, help="seed of every random draw (default 0)")
    t.add_argument("--processes", type=at_least(1), default=None, help="worker processes (default: all cores)")
    t.add_argument("--n-minima", type=at_least(2), default=4, help="minima found by the short run and analysed (default 4)")
    t.add_argument("--grid", default="10,20,30,40", help="numbers of strings K for the saddle counts (default 10,20,30,40)")
    t.add_argument("--deltas", default=DEFAULT_DELTAS, help=f"basin-radius grid (default {DEFAULT_DELTAS})")
    t.add_argument("--n-directions", type=at_least(1), default=16, help="basin-radius directions per minimum (default 16)")
    t.add_argument("--rounds", type=at_least(1), default=1, help="repeat with the suggested parameters this many times (default 1)")
    t.add_argument("--no-progress", action="store_true",
                   help="no progress bar on stderr (there is none anyway when stdout is not a terminal)")
    add_json_arg(t)
    t.set_defaults(func=cmd_tune)

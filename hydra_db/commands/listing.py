"""`hydra-db minima | saddles | path`: listings of a stored run, in the manner of `ase db`.

    hydra-db minima  [--db URL] [--run ID] [--where 'energy<0.4, depth<=2'] [--sort energy] [--limit N] [--format table|json|csv]
    hydra-db saddles [--db URL] [--run ID] [--where 'barrier<1'] [--sort=-barrier] ...
    hydra-db path SADDLE_ID [--db URL] [--format table|json|csv]

``--where`` is parsed (hydra_db.store.listing: comparisons < <= > >= = != of a listed column with a number,
joined by ',' or 'and'), never passed to SQL as text. Energies are in the system's energy unit ε.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys

from ..errors import HydraInputError
from ..store.listing import LISTED_COLUMNS, check_listing
from .common import add_db_arg, add_json_arg

FORMATS = ("table", "json", "csv")
DEFAULT_LIMIT = 20  # as `ase db`: the first 20 rows unless --limit says otherwise (0: all)


def _count(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0 (0: every row), got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0 (0: every row), got {text!r}")
    return value


def _object_id(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer id >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer id >= 1, got {text!r}")
    return value


def _add_output_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--format", choices=FORMATS, default=None,
                   help="table (default; aligned columns), json (one document) or csv (a header row, then one row per "
                        "line)")
    add_json_arg(p)


def register(subparsers) -> None:
    for kind, example in (("minima", "energy<0.4, depth<=2"), ("saddles", "barrier<1 and n_negative=1")):
        columns = ", ".join(LISTED_COLUMNS[kind])
        p = subparsers.add_parser(kind, help=f"list the run's {kind} (filter, sort, limit; like `ase db`)",
                                  description=f"List the stored {kind} of a run. Columns: {columns}. Energies in ε.")
        add_db_arg(p)
        p.add_argument("--run", type=_object_id, default=None, metavar="ID",
                       help="run id (default: the database's only run)")
        p.add_argument("--where", default=None, metavar="EXPR",
                       help=f"keep the rows where every comparison holds, e.g. '{example}': COLUMN OP NUMBER with OP "
                            f"one of < <= > >= = !=, joined by ',' or 'and'; columns: {columns}")
        p.add_argument("--sort", default=None, metavar="COLUMN",
                       help="sort by this column; descending with a leading '-' (write --sort=-energy) (default id); empty values last")
        p.add_argument("--limit", type=_count, default=DEFAULT_LIMIT, metavar="N",
                       help=f"show at most N rows (default {DEFAULT_LIMIT}; 0: every row)")
        p.add_argument("--coords", action="store_true", help="add the coordinates (n_particles x dim) to json and csv")
        _add_output_args(p)
        p.set_defaults(func=cmd_list, kind=kind)

    p = subparsers.add_parser("path", help="the minimum-energy path through one saddle: energy along the arclength",
                              description="The MEP through a saddle, minimum -> saddle -> minimum: per image the "
                                          "normalised arclength s and the energy (ε).")
    p.add_argument("saddle_id", type=_object_id, metavar="SADDLE_ID", help="id of the saddle (as in `hydra-db saddles`)")
    add_db_arg(p)
    p.add_argument("--run", type=_object_id, default=None, metavar="ID", help="check that the saddle belongs to this run")
    p.add_argument("--coords", action="store_true", help="add every image's coordinates to json and csv")
    _add_output_args(p)
    p.set_defaults(func=cmd_path)


def output_format(args) -> str:
    if args.json and args.format not in (None, "json"):
        raise HydraInputError(f"--json and --format {args.format} exclude each other (--json is --format json)")
    return "json" if args.json else (args.format or "table")


# -- minima, saddles -------------------------------------------------------------------------------
def cmd_list(args) -> int:
    from ..store import open_db
    from ..store.arrays import from_bytes
    from ..store.listing import list_states
    from ..store.read import node_id
    from ..store.runs import select_run
    from .store import no_run_yet

    fmt = output_format(args)
    limit = args.limit or None
    check_listing(args.kind, args.where, args.sort, limit)  # every value refused before the database is opened
    db = open_db(args.db, create=False, write=False)
    try:
        run = db.read(select_run, args.run)
        if run is None:
            raise no_run_yet()
        run_id = run.id
        rows, total = list_states(db, args.kind, run_id, args.where, args.sort, limit, with_coords=args.coords)
    finally:
        db.dispose()
    node_kind = "minimum" if args.kind == "minima" else "saddle"
    for row in rows:
        row["node"] = node_id(node_kind, row["id"])
        if args.coords:
            row["coords"] = from_bytes(row["coords"], (row.pop("n_particles"), row.pop("dim"))).tolist()
    columns = ["id", "node", *LISTED_COLUMNS[args.kind][1:]] + (["coords"] if args.coords else [])
    if fmt == "json":
        _print_json({"run_id": run_id, "kind": args.kind, "where": args.where, "sort": args.sort, "total": total,
                     "rows": rows})
    elif fmt == "csv":
        _print_csv(columns, rows)
    else:
        _print_table([c for c in columns if c != "coords"], rows)
        shown = f"{len(rows)} of {total} {args.kind}" + (" (--limit 0 for all)" if len(rows) < total else "")
        print(f"run {run_id}: {shown}; energies in ε", file=sys.stderr)
    return 0


# -- path --------------------------------------------------------------------------------------------
def cmd_path(args) -> int:
    from ..api import Network

    fmt = output_format(args)
    with Network(args.db) as net:
        mep = net.path(args.saddle_id, run=args.run)
    rows = [{"image": i, "s": float(s), "energy": float(e)} for i, (s, e) in enumerate(zip(mep.s, mep.energies))]
    if args.coords:
        for row, x in zip(rows, mep.images):
            row["coords"] = x.tolist()
    if fmt == "json":
        _print_json({"saddle_id": mep.saddle_id, "minimum_ids": mep.minimum_ids, "path_ids": mep.path_ids,
                     "saddle_index": mep.saddle_index, "barriers": mep.barriers, "images": rows})
    elif fmt == "csv":
        _print_csv(["image", "s", "energy"] + (["coords"] if args.coords else []), rows)
    else:
        for row in rows:
            row["at"] = "saddle" if row["image"] == mep.saddle_index else ""
        _print_table(["image", "s", "energy", "at"], rows)
        joined = " and ".join(f"m{m}" for m in mep.minimum_ids)
        barriers = ", ".join(f"{b:.6g}" for b in mep.barriers)
        print(f"saddle s{mep.saddle_id} joins {joined}; barriers {barriers} ε", file=sys.stderr)
    return 0


# -- output --------------------------------------------------------------------------------------------
def _print_json(data) -> None:
    json.dump(data, sys.stdout, indent=1)
    sys.stdout.write("\n")


def _cell(value) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, list):
        return json.dumps(value)
    return str(value)


def _print_csv(columns: list[str], rows: list[dict]) -> None:
    writer = csv.writer(sys.stdout, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow([_cell(row.get(c)) for c in columns])


def _print_table(columns: list[str], rows: list[dict]) -> None:
    def show(value) -> str:
        if value is None:
            return "-"
        return f"{value:.10g}" if isinstance(value, float) else str(value)

    cells = [[show(row.get(c)) for c in columns] for row in rows]
    widths = [max([len(c)] + [len(r[i]) for r in cells]) for i, c in enumerate(columns)]
    print("  ".join(c.rjust(w) for c, w in zip(columns, widths)).rstrip())
    for r in cells:
        print("  ".join(v.rjust(w) for v, w in zip(r, widths)).rstrip())

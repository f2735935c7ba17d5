"""`hydra-db plot disconnectivity | network | path ID`: figures of a stored run (PNG plus the JSON behind it)."""

from __future__ import annotations

import argparse
import os

from ..errors import HydraInputError
from .analyze import at_least
from .common import add_db_arg, add_json_arg, emit, group_usage


def _common(p: argparse.ArgumentParser, name: str) -> None:
    add_db_arg(p)
    p.add_argument("--run", type=int, default=None, help="run id (default: the database's only run)")
    p.add_argument("--out", default="analysis", metavar="DIR", help="output directory (default analysis)")
    p.add_argument("--name", default=name, help=f"file stem of the outputs (default {name})")
    add_json_arg(p)


def _write(fig, data: dict, args, summary: str) -> None:
    """Write the figure and the JSON behind it; report ``summary`` and the files (or, with --json, both as
    one document)."""
    from ..analysis.figures import save
    from ..analysis.report import write_json

    written = [save(fig, os.path.join(args.out, f"{args.name}.png")),
               write_json(data, os.path.join(args.out, f"{args.name}.json"))]
    emit(args, {"plot": args.plot, "summary": summary, "files": written}, [summary, *(f"wrote {p}" for p in written)])


def _graph(args):
    from ..analysis.dbread import load_run

    import networkx as nx

    run = load_run(args.db, args.run, states=False, attempts=False)
    if not run.minima:
        raise HydraInputError(f"run {run.run_id} holds no minima yet")
    # minima keyed by their bare id (what the JSON shows); saddles stay ("s", id)
    graph = run.graph()
    return run, nx.relabel_nodes(graph, {n: n[1] for n in graph if n[0] == "m"})


def cmd_disconnectivity(args) -> int:
    from ..analysis.disconnectivity import disconnectivity_tree, draw_disconnectivity
    from ..analysis.figures import new_figure

    run, graph = _graph(args)
    tree = disconnectivity_tree(graph, args.levels)
    fig, axes = new_figure(size=(7.0, 5.0))
    draw_disconnectivity(tree, axes[0, 0], label_minima=tree.n_minima <= 40)
    data = {"run": run.run_id, **tree.to_dict()}
    _write(fig, data, args, f"disconnectivity graph: {tree.n_minima} minima, {len(tree.levels)} levels")
    return 0


def cmd_network(args) -> int:
    from ..analysis.figures import draw_network, new_figure
    from ..analysis.network import network_layout

    run, graph = _graph(args)
    data = network_layout(graph, seed=args.seed)
    for e in data["edges"]:
        e["saddle"] = e["saddle"][1]
    fig, axes = new_figure(size=(6.5, 5.5))
    draw_network(data, axes[0, 0])
    _write(fig, {"run": run.run_id, **data}, args,
           f"network: {len(data['nodes'])} minima, {len(data['edges'])} minimum pairs joined by a saddle")
    return 0


def cmd_path(args) -> int:
    from ..analysis.dbread import load_mep
    from ..analysis.figures import draw_path_profile, new_figure
    from ..analysis.network import path_profile

    if args.saddle:
        potential, images, energies, info = load_mep(args.db, saddle_id=args.id, run_id=args.run)
    else:
        potential, images, energies, info = load_mep(args.db, path_id=args.id, run_id=args.run)
    title = f"MEP through saddle {info['saddle_id']} (minima {', '.join(map(str, info['minimum_ids']))})"
    data = {**path_profile(potential, images, energies, title), **info}
    fig, axes = new_figure(size=(6.0, 4.0))
    draw_path_profile(data, axes[0, 0])
    _write(fig, data, args,
           f"path: {len(data['s'])} images, barrier {max(data['energy']) - data['energy'][0]:.6g} from the first minimum")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("plot", help="disconnectivity graph, network or MEP profile of a stored run")
    sub = p.add_subparsers(dest="plot", metavar="PLOT")
    p.set_defaults(func=lambda a: group_usage(p))

    d = sub.add_parser("disconnectivity", help="disconnectivity graph of the run's minima and saddles")
    _common(d, "disconnectivity")
    d.add_argument("--levels", type=at_least(1), default=20, help="number of energy levels (default 20)")
    d.set_defaults(func=cmd_disconnectivity)

    n = sub.add_parser("network", help="minima joined by saddles (spring layout)")
    _common(n, "network")
    n.add_argument("--seed", type=at_least(0), default=0, help="seed of the layout (default 0)")
    n.set_defaults(func=cmd_network)

    pa = sub.add_parser("path", help="MEP energy against normalised arclength")
    pa.add_argument("id", type=int, help="path id (or saddle id with --saddle)")
    pa.add_argument("--saddle", action="store_true", help="ID is a saddle id")
    _common(pa, "path")
    pa.set_defaults(func=cmd_path)

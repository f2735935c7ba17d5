"""`hydra-db plot disconnectivity | network | path ID | path --dominant FILE`: figures of a stored run (PNG plus the JSON behind it)."""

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
    # minima keyed by their bare database id (what the figures' JSON shows); saddles keep the reader's "s<id>"
    graph = run.graph()
    return run, nx.relabel_nodes(graph, {n: d["db_id"] for n, d in graph.nodes(data=True) if d["kind"] == "minimum"})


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


def dominant_path_profile(db_url: str, run_id: int | None, minima: list[int], saddles: list[int]) -> dict:
    """The energy profile along a chain of minima and saddles (``hydra-db kinetics``' dominant path): the
    stored MEP through each saddle, oriented from minima[k] to minima[k + 1], joined end to end; arclength
    normalised over the whole chain."""
    import numpy as np

    from ..analysis.dbread import load_mep

    if len(minima) != len(saddles) + 1 or not saddles:
        raise HydraInputError(f"--dominant: a path needs n + 1 minima for n >= 1 saddles, got {len(minima)} minima "
                              f"and {len(saddles)} saddles")
    s_all, e_all, marks = [], [], []
    offset = 0.0
    for k, sid in enumerate(saddles):
        potential, images, energies, info = load_mep(db_url, saddle_id=sid, run_id=run_id)
        ends = info["minimum_ids"]
        if len(ends) != 2 or {ends[0], ends[-1]} != {minima[k], minima[k + 1]}:
            raise HydraInputError(f"--dominant: saddle {sid} does not join minima {minima[k]} and {minima[k + 1]} "
                                  f"in the stored paths (it joins {ends})")
        if ends[0] != minima[k]:
            images, energies = images[::-1], energies[::-1]
        steps = np.linalg.norm(potential.displacement(images[1:], images[:-1]), axis=1)
        s = offset + np.concatenate([[0.0], np.cumsum(steps)])
        start = 1 if k else 0  # the joint minimum once
        marks.append(len(s_all) - start + int(np.argmax(energies)))
        s_all += s[start:].tolist()
        e_all += np.asarray(energies)[start:].tolist()
        offset = s[-1]
    total = offset or 1.0
    return {"s": [v / total for v in s_all], "energy": e_all, "length": offset, "saddle_positions": marks,
            "saddle_index": marks[int(np.argmax([e_all[i] for i in marks]))], "minima": minima, "saddles": saddles,
            "title": f"dominant path {' - '.join(f'm{m}' for m in minima)}"}


def cmd_path(args) -> int:
    from ..analysis.dbread import load_mep
    from ..analysis.figures import draw_path_profile, new_figure
    from ..analysis.network import path_profile

    if args.dominant:
        import json

        try:
            with open(args.dominant) as fh:
                path = json.load(fh)["dominant_path"]
            minima, saddles = [int(m) for m in path["minima"]], [int(s) for s in path["saddles"]]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise HydraInputError(f"--dominant: {args.dominant!r} is not the output of `hydra-db kinetics --json` "
                                  f"({type(exc).__name__}: {exc})") from None
        data = dominant_path_profile(args.db, args.run, minima, saddles)
        fig, axes = new_figure(size=(7.0, 4.0))
        draw_path_profile(data, axes[0, 0])
        axes[0, 0].plot([data["s"][i] for i in data["saddle_positions"]], [data["energy"][i] for i in data["saddle_positions"]],
                        "r^", ms=6)
        axes[0, 0].set_xlabel("normalised arclength along the dominant path")
        _write(fig, data, args, f"dominant path: {len(minima)} minima, {len(saddles)} saddles, {len(data['s'])} images")
        return 0
    if args.id is None:
        raise HydraInputError("plot path: give a path id (or a saddle id with --saddle), or --dominant KINETICS.json")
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

    pa = sub.add_parser("path", help="MEP energy against normalised arclength (one saddle, or the dominant path)")
    pa.add_argument("id", type=int, nargs="?", default=None, help="path id (or saddle id with --saddle)")
    pa.add_argument("--saddle", action="store_true", help="ID is a saddle id")
    pa.add_argument("--dominant", default=None, metavar="KINETICS.json",
                    help="draw the dominant path of `hydra-db kinetics --json` output: the MEPs of its saddles end to end")
    _common(pa, "path")
    pa.set_defaults(func=cmd_path)

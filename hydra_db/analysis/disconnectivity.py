"""Disconnectivity graphs (Becker & Karplus, J. Chem. Phys. 106, 1495 (1997); Wales, Energy Landscapes, 2003).

Input is a networkx graph of the explored landscape: nodes carry ``kind`` ("minimum" or "saddle") and
``energy``; edges join a saddle to the minima its two descents reached. At an energy level E two minima are
in one superbasin when a path of saddles all below E joins them. The tree has one node per superbasin per
level; a minimum is a leaf at its own energy, hanging from the lowest level above it.

The data (:func:`disconnectivity_tree`) are kept apart from the drawing (:func:`draw_disconnectivity`) so the
web service can ship the data as JSON and draw it in the browser.
"""

from __future__ import annotations

from collections.abc import Hashable, Iterable
from dataclasses import dataclass, field

import networkx as nx
import numpy as np

from ..errors import HydraInputError


def _minima_and_transitions(graph: nx.Graph):
    minima: dict[Hashable, float] = {}
    for node, data in graph.nodes(data=True):
        if data.get("kind") == "minimum":
            if "energy" not in data:
                raise HydraInputError(f"minimum node {node!r} has no 'energy' attribute")
            minima[node] = float(data["energy"])
    transitions = []  # (saddle energy, minimum a, minimum b, saddle node)
    for node, data in graph.nodes(data=True):
        if data.get("kind") != "saddle":
            continue
        if "energy" not in data:
            raise HydraInputError(f"saddle node {node!r} has no 'energy' attribute")
        ends = sorted((m for m in graph.neighbors(node) if m in minima), key=repr)
        for i in range(len(ends)):
            for j in range(i + 1, len(ends)):
                transitions.append((float(data["energy"]), ends[i], ends[j], node))
    transitions.sort(key=lambda t: t[0])
    return minima, transitions


def merge_energies(graph: nx.Graph) -> dict[frozenset, float]:
    """For every pair of connected minima, the lowest energy at which they share a superbasin (the
    minimax saddle energy along paths joining them). Pairs never joined are absent."""
    minima, transitions = _minima_and_transitions(graph)
    uf = nx.utils.UnionFind(minima)  # (networkx's, as service/routing.py uses)
    members = {m: {m} for m in minima}
    out: dict[frozenset, float] = {}
    for e, a, b, _ in transitions:
        ra, rb = uf[a], uf[b]
        if ra == rb:
            continue
        for p in members[ra]:
            for q in members[rb]:
                out[frozenset((p, q))] = e
        uf.union(ra, rb)
        members[uf[ra]] = members.pop(ra) | members.pop(rb)
    return out


@dataclass
class DisconnectivityTree:
    """Nodes of a disconnectivity graph, ready to draw.

    ``nodes[i]`` is a dict: ``id`` (int), ``level`` (index into ``levels``, -1 for a leaf), ``energy``
    (y coordinate), ``x``, ``minima`` (members), ``parent`` (id or None), ``leaf`` (bool).
    """

    levels: np.ndarray
    nodes: list[dict] = field(default_factory=list)
    n_minima: int = 0

    def to_dict(self) -> dict:
        return {"levels": self.levels.tolist(), "n_minima": self.n_minima,
                "nodes": [{**n, "minima": [_jsonable(m) for m in n["minima"]]} for n in self.nodes]}

    def basins_at(self, level_index: int) -> list[frozenset]:
        """The superbasins (sets of minima) at one level."""
        return [frozenset(n["minima"]) for n in self.nodes if n["level"] == level_index]


def _jsonable(x):
    return x if isinstance(x, (int, float, str)) else repr(x)


def default_levels(graph: nx.Graph, n_levels: int = 20) -> np.ndarray:
    """``n_levels`` evenly spaced energies from just above the global minimum to just above the highest saddle
    joining two different minima (a saddle whose descents both reach one minimum merges nothing)."""
    if n_levels < 1:
        raise HydraInputError(f"n_levels must be >= 1, got {n_levels}")
    minima, transitions = _minima_and_transitions(graph)
    if not minima:
        raise HydraInputError("the graph holds no minima (nodes with kind='minimum')")
    lo = min(minima.values())
    hi = max([t[0] for t in transitions] + list(minima.values()))
    span = hi - lo if hi > lo else 1.0
    top = hi + 0.02 * span  # strictly above the highest saddle, so the top level merges every connected set
    return np.linspace(lo, top, n_levels + 1)[1:]


def disconnectivity_tree(graph: nx.Graph, levels: int | Iterable[float] = 20) -> DisconnectivityTree:
    """Superbasins at each energy level and their tree. ``levels``: a count, or increasing energies."""
    minima, transitions = _minima_and_transitions(graph)
    if not minima:
        raise HydraInputError("the graph holds no minima (nodes with kind='minimum')")
    if isinstance(levels, (int, np.integer)):
        lv = default_levels(graph, int(levels))
    else:
        lv = np.asarray(list(levels), dtype=np.float64)
        if lv.size == 0 or np.any(np.diff(lv) <= 0) or not np.all(np.isfinite(lv)):
            raise HydraInputError(f"levels must be a non-empty, strictly increasing list of energies, got {lv.tolist()}")

    # Sweep the levels upwards, adding minima and transitions below each level to a union-find.
    uf = nx.utils.UnionFind(minima)
    order = sorted(minima, key=lambda m: minima[m])
    present: set = set()
    t_next = m_next = 0
    basins_by_level: list[list[frozenset]] = []
    for level in lv:
        while m_next < len(order) and minima[order[m_next]] < level:
            present.add(order[m_next])
            m_next += 1
        while t_next < len(transitions) and transitions[t_next][0] < level:
            uf.union(transitions[t_next][1], transitions[t_next][2])
            t_next += 1
        groups: dict = {}
        for m in present:
            groups.setdefault(uf[m], set()).add(m)
        basins_by_level.append(sorted((frozenset(g) for g in groups.values()), key=lambda g: min(minima[m] for m in g)))

    # Node ids: leaves first, then basins level by level.
    nodes: list[dict] = []
    leaf_id = {}
    for m in order:
        leaf_id[m] = len(nodes)
        nodes.append({"id": len(nodes), "level": -1, "energy": minima[m], "x": 0.0, "minima": [m], "parent": None,
                      "leaf": True})
    basin_id: list[dict[frozenset, int]] = []
    for li, basins in enumerate(basins_by_level):
        ids = {}
        for b in basins:
            ids[b] = len(nodes)
            nodes.append({"id": len(nodes), "level": li, "energy": float(lv[li]), "x": 0.0,
                          "minima": sorted(b, key=lambda m: minima[m]), "parent": None, "leaf": False})
        basin_id.append(ids)
    # Parents: a basin's parent is the basin containing it one level up; a leaf hangs from its first level.
    member_of = [{m: nid for b, nid in ids.items() for m in b} for ids in basin_id]  # per level: minimum -> basin
    for li in range(len(lv) - 1):
        for b, nid in basin_id[li].items():
            nodes[nid]["parent"] = member_of[li + 1][next(iter(b))]
    for m, nid in leaf_id.items():
        for li in range(len(lv)):
            if m in member_of[li]:
                nodes[nid]["parent"] = member_of[li][m]
                break

    # x: leaves in depth-first order from the top (each node's lowest child in the middle of its children);
    # a basin sits at the mean x of its leaves, so a basin that does not change between levels is vertical.
    children: dict = {}
    for n in nodes:
        if n["parent"] is not None:
            children.setdefault(n["parent"], []).append(n["id"])
    roots = [n["id"] for n in nodes if n["parent"] is None]

    def lowest(nid: int) -> float:
        return min(minima[m] for m in nodes[nid]["minima"])

    leaf_x: dict = {}

    def centred(ids: list) -> list:
        # lowest child in the middle, the next ones alternating right and left (pele's "center_gmin")
        out: list = []
        for i, c in enumerate(sorted(ids, key=lowest)):
            if i % 2:
                out.append(c)
            else:
                out.insert(0, c)
        return out

    def visit(nid: int) -> None:
        if nodes[nid]["leaf"]:
            leaf_x[nodes[nid]["minima"][0]] = float(len(leaf_x))
            return
        for c in centred(children.get(nid, [])):
            visit(c)

    for r in sorted(roots, key=lowest):
        visit(r)
    for n in nodes:
        n["x"] = float(np.mean([leaf_x[m] for m in n["minima"]]))
    return DisconnectivityTree(levels=lv, nodes=nodes, n_minima=len(minima))


def draw_disconnectivity(tree: DisconnectivityTree | dict, ax, label_minima: bool = False, color: str = "k",
                         linewidth: float = 0.8) -> None:
    """Draw a tree from :func:`disconnectivity_tree` (or its ``to_dict()``) on a matplotlib Axes."""
    data = tree.to_dict() if isinstance(tree, DisconnectivityTree) else tree
    nodes = {n["id"]: n for n in data["nodes"]}
    segments = []
    for n in nodes.values():
        if n["parent"] is None:
            continue
        p = nodes[n["parent"]]
        segments.append(((n["x"], n["energy"]), (p["x"], p["energy"])))
    from matplotlib.collections import LineCollection

    ax.add_collection(LineCollection(segments, colors=color, linewidths=linewidth))
    xs = [n["x"] for n in nodes.values()]
    ys = [n["energy"] for n in nodes.values()]
    if xs:
        pad = max(1.0, 0.02 * (max(xs) - min(xs)))
        yspan = (max(ys) - min(ys)) or 1.0
        ax.set_xlim(min(xs) - pad, max(xs) + pad)
        ax.set_ylim(min(ys) - 0.03 * yspan, max(ys) + 0.03 * yspan)
    if label_minima:
        for n in nodes.values():
            if n["leaf"]:
                ax.annotate(str(n["minima"][0]), (n["x"], n["energy"]), textcoords="offset points", xytext=(0, -9),
                            ha="center", fontsize=6)
    ax.set_xticks([])
    ax.set_ylabel("energy")
    ax.set_title(f"disconnectivity graph ({data['n_minima']} minima, {len(data['levels'])} levels)")

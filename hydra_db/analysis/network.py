"""Data behind the network and MEP-profile plots (no drawing here; see figures.py)."""

from __future__ import annotations

import networkx as nx
import numpy as np

from ..errors import HydraInputError


def minima_graph(graph: nx.Graph) -> nx.Graph:
    """Minimum-minimum graph: one edge per pair of minima joined by a saddle, weighted by the lowest such saddle.

    ``graph`` is the minimum-saddle graph (nodes with ``kind`` and ``energy``, edges minimum-saddle).
    """
    g = nx.Graph()
    for node, data in graph.nodes(data=True):
        if data.get("kind") == "minimum":
            g.add_node(node, energy=float(data["energy"]))
    for node, data in graph.nodes(data=True):
        if data.get("kind") != "saddle":
            continue
        ends = [m for m in graph.neighbors(node) if m in g]
        for i in range(len(ends)):
            for j in range(i + 1, len(ends)):
                a, b = ends[i], ends[j]
                e = float(data["energy"])
                if not g.has_edge(a, b) or g[a][b]["energy"] > e:
                    g.add_edge(a, b, energy=e, saddle=node)
    return g


def network_layout(graph: nx.Graph, seed: int = 0) -> dict:
    """JSON-able nodes (id, energy, x, y) and edges (a, b, saddle, energy) with a seeded spring layout."""
    g = minima_graph(graph)
    if g.number_of_nodes() == 0:
        raise HydraInputError("the graph holds no minima (nodes with kind='minimum')")
    pos = nx.spring_layout(g, seed=seed) if g.number_of_nodes() > 1 else {n: np.zeros(2) for n in g}
    return {
        "nodes": [{"id": n, "energy": d["energy"], "x": float(pos[n][0]), "y": float(pos[n][1])}
                  for n, d in g.nodes(data=True)],
        "edges": [{"a": a, "b": b, "saddle": d["saddle"], "energy": d["energy"]} for a, b, d in g.edges(data=True)],
    }


def path_profile(potential, images: np.ndarray, energies: np.ndarray | None = None, title: str | None = None) -> dict:
    """Energy against arclength normalised to [0, 1] along an MEP (minimum-image differences)."""
    X = np.asarray(images, dtype=np.float64)
    if X.ndim != 2 or X.shape[0] < 2:
        raise HydraInputError(f"a path needs at least 2 images of shape (m, ndof), got {X.shape}")
    E = potential.energy_batch(X) if energies is None else np.asarray(energies, dtype=np.float64)
    if E.shape != (X.shape[0],):
        raise HydraInputError(f"energies must have one value per image ({X.shape[0]}), got {E.shape}")
    steps = np.linalg.norm(potential.displacement(X[1:], X[:-1]), axis=1)
    s = np.concatenate([[0.0], np.cumsum(steps)])
    length = s[-1]
    return {"s": (s / length if length > 0 else s).tolist(), "energy": E.tolist(), "length": float(length),
            "saddle_index": int(np.argmax(E)), "title": title or "minimum energy path"}

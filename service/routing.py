"""Minimax ("bottleneck") routes between two minima.

Among all chains minimum - saddle - minimum - ... joining ``source`` and ``target`` the minimax route is one
whose highest saddle is lowest: the path the two minima take through the disconnectivity graph, and the
lowest-barrier way over the landscape. Every path of a minimum spanning tree (edge weight = saddle energy) is
minimax (a cut argument), so Kruskal's algorithm is run only until the two minima join, and the route is the
tree path between them.
"""

from __future__ import annotations

from collections import defaultdict

import networkx as nx
from fastapi import HTTPException
from sqlalchemy import select

from hydra_db.store.models import Edge, Minimum, Saddle

from .schemas import RouteOut, RouteStep

PAGE = 5000


def load_links(db, run_id: int) -> list[tuple[float, int, int, int, float, float]]:
    """(saddle energy, saddle id, minimum a, minimum b, E_a, E_b) for every saddle joining two distinct
    minima; edges read in keyset pages, one short read transaction each."""
    ends: dict[int, list[tuple[int, float, float]]] = defaultdict(list)
    after = 0
    while True:
        stmt = (select(Edge.id, Edge.saddle_id, Edge.minimum_id, Edge.barrier, Saddle.energy)
                .join(Saddle, Saddle.id == Edge.saddle_id)
                .where(Edge.run_id == run_id, Edge.id > after).order_by(Edge.id).limit(PAGE))
        rows = db.read(lambda s: s.execute(stmt).all())
        for r in rows:
            ends[r.saddle_id].append((r.minimum_id, r.energy, r.energy - r.barrier))
        if len(rows) < PAGE:
            break
        after = rows[-1].id
    links = []
    for sid, e in ends.items():
        if len(e) >= 2 and e[0][0] != e[1][0]:
            links.append((e[0][1], sid, e[0][0], e[1][0], e[0][2], e[1][2]))
    links.sort()
    return links


def minimax_route(db, run_id: int, source: int, target: int) -> RouteOut:
    found = db.read(lambda s: dict(s.execute(select(Minimum.id, Minimum.energy)
                                             .where(Minimum.run_id == run_id, Minimum.id.in_((source, target)))).all()))
    for name, mid in (("source", source), ("target", target)):
        if mid not in found:
            raise HTTPException(status_code=404, detail=f"{name}: minimum {mid} not found in run {run_id}")
    if source == target:
        return RouteOut(source=source, target=target, minima=[source], steps=[], highest_saddle_energy=None, max_barrier=None)
    union = nx.utils.UnionFind()
    forest = nx.Graph()
    energy: dict[int, float] = {}
    for e_s, sid, a, b, e_a, e_b in load_links(db, run_id):
        energy[a], energy[b] = e_a, e_b
        if union[a] == union[b]:
            continue
        union.union(a, b)
        forest.add_edge(a, b, saddle=sid, energy=e_s)
        if union[source] == union[target]:
            break
    if source not in forest or target not in forest or union[source] != union[target]:
        raise HTTPException(status_code=404, detail=f"minima {source} and {target} are not connected by stored saddles (yet)")
    chain = nx.shortest_path(forest, source, target)
    steps = []
    for u, v in zip(chain, chain[1:]):
        link = forest.edges[u, v]
        steps.append(RouteStep(from_minimum=u, saddle_id=link["saddle"], to_minimum=v, saddle_energy=link["energy"],
                               barrier=link["energy"] - energy[u], barrier_back=link["energy"] - energy[v]))
    return RouteOut(source=source, target=target, minima=chain, steps=steps,
                    highest_saddle_energy=max(s.saddle_energy for s in steps), max_barrier=max(s.barrier for s in steps))

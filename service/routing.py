"""Minimax ("bottleneck") routes between two minima.

Among all chains minimum - saddle - minimum - ... joining ``source`` and ``target`` the minimax route is one
whose highest saddle is lowest: the path the two minima take through the disconnectivity graph, and the
lowest-barrier way over the landscape. Every path of a minimum spanning tree (edge weight = saddle energy) is
minimax (a cut argument), so Kruskal's algorithm is run, reading saddles lowest first, only until the two
minima join; the route is the tree path between them.
"""

from __future__ import annotations

from collections import defaultdict
from typing import Iterator

import networkx as nx
from fastapi import HTTPException
from sqlalchemy import select, tuple_

from hydra_db.store.models import Edge, Minimum, Saddle

from .schemas import RouteOut, RouteStep

PAGE = 2000  # saddles per read transaction
CHUNK = 500  # ids per IN (...) list


def links_by_energy(db, run_id: int) -> Iterator[tuple[float, int, int, int, float, float]]:
    """(saddle energy, saddle id, minimum a, minimum b, E_a, E_b) for saddles joining two distinct minima,
    lowest saddle first: saddles keyset-paged on (energy, id), one short read transaction per page, so a
    route between minima joined low on the landscape reads only the saddles below its barrier."""
    after = None
    while True:
        def page(session, after=after):
            stmt = select(Saddle.id, Saddle.energy).where(Saddle.run_id == run_id)
            if after is not None:
                stmt = stmt.where(tuple_(Saddle.energy, Saddle.id) > tuple_(*after))
            saddles = session.execute(stmt.order_by(Saddle.energy, Saddle.id).limit(PAGE)).all()
            ends: dict[int, list[tuple[int, float]]] = defaultdict(list)
            ids = [r.id for r in saddles]
            for i in range(0, len(ids), CHUNK):
                for sid, mid, barrier in session.execute(select(Edge.saddle_id, Edge.minimum_id, Edge.barrier)
                                                         .where(Edge.saddle_id.in_(ids[i:i + CHUNK])).order_by(Edge.id)):
                    ends[sid].append((mid, barrier))
            return saddles, ends

        saddles, ends = db.read(page)
        for sid, energy in saddles:
            e = ends.get(sid, [])
            if len(e) >= 2 and e[0][0] != e[1][0]:
                yield energy, sid, e[0][0], e[1][0], energy - e[0][1], energy - e[1][1]
        if len(saddles) < PAGE:
            return
        after = (saddles[-1].energy, saddles[-1].id)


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
    for e_s, sid, a, b, e_a, e_b in links_by_energy(db, run_id):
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

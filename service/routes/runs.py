"""Runs and what the dashboard shows about one: status, the drawn network, the disconnectivity tree, the surface."""

from __future__ import annotations

from typing import Annotated, Literal

import networkx as nx
import numpy as np
from fastapi import APIRouter, HTTPException, Query, Request, Response
from fastapi.concurrency import run_in_threadpool

from hydra_db.analysis.disconnectivity import disconnectivity_tree

from .. import queries
from ..deps import ReadDep, RunId, SettingsDep, load_run
from ..schemas import DisconnectivityOut, Error, NetworkOut, RunOut, StatusOut, SurfaceOut, TreeNode
from .common import READ_RESPONSES

router = APIRouter(tags=["runs"], responses=READ_RESPONSES)

MaxMinima = Annotated[int | None, Query(ge=1, le=100_000, description="draw at most this many minima; default: the service setting")]
SelectBy = Annotated[Literal["basin", "lowest"], Query(
    description="when the run holds more minima: basin = grown from the lowest minimum over the lowest saddles; lowest = lowest in energy")]


@router.get("/runs", response_model=list[RunOut])
def list_runs(read: ReadDep) -> list[RunOut]:
    """Every run in the database: system, HSM parameters, method, state."""
    return read(queries.list_runs)


@router.get("/runs/{run}", response_model=RunOut)
def get_run(read: ReadDep, run: RunId) -> RunOut:
    return read(lambda s: queries.run_out(load_run(s, run)))


@router.get("/runs/{run}/status", response_model=StatusOut)
async def run_status(request: Request, run: RunId) -> Response:
    """Counts of minima by state, saddles, edges, tasks; live workers; recent throughput; string outcomes.
    Served from a snapshot the service refreshes in the background (`age_s` says how old)."""
    cache = request.app.state.status
    # the common case is a dictionary lookup: answer on the event loop, no thread hop, no re-validation
    snapshot = cache.peek(run) or await run_in_threadpool(cache.get, run)
    return Response(content=snapshot.model_dump_json(), media_type="application/json")


@router.get("/runs/{run}/network", response_model=NetworkOut)
def run_network(read: ReadDep, run: RunId, settings: SettingsDep, max_minima: MaxMinima = None,
                select: SelectBy = "basin") -> NetworkOut:
    """Minima and the saddles joining them, as the dashboard draws them."""
    return _network(read, run, max_minima or settings.network_max_minima, select)


def _network(read, run: int, n: int, select: str) -> NetworkOut:
    return read.views.get_or_compute(("network", run, n, select),
                                     lambda: read(lambda s: queries.network(s, load_run(s, run), n, select)))


@router.get("/runs/{run}/disconnectivity", response_model=DisconnectivityOut)
def run_disconnectivity(read: ReadDep, run: RunId, settings: SettingsDep, max_minima: MaxMinima = None, select: SelectBy = "basin",
                        levels: Annotated[int, Query(ge=2, le=200, description="number of energy levels")] = 20,
                        component: Annotated[Literal["lowest", "all"], Query(description="lowest: only the minima joined to the lowest one; all: every drawn minimum")] = "lowest") -> DisconnectivityOut:
    """Disconnectivity tree (hydra_db.analysis.disconnectivity) of the lowest minima, laid out for drawing."""
    n = max_minima or settings.network_max_minima
    return read.views.get_or_compute(("disconnectivity", run, n, select, levels, component),
                                     lambda: _disconnectivity(read, run, n, select, levels, component))


def _disconnectivity(read, run: int, n: int, select: str, levels: int, component: str) -> DisconnectivityOut:
    net = _network(read, run, n, select)
    if not net.minima:
        return DisconnectivityOut(levels=[], n_minima=0, total_minima=net.total_minima, truncated=False, left_out=0, nodes=[])
    graph = nx.Graph()
    for m in net.minima:
        graph.add_node(("m", m.id), kind="minimum", energy=m.energy, minimum_id=m.id)
    for s in net.saddles:
        graph.add_node(("s", s.id), kind="saddle", energy=s.energy)
        graph.add_edges_from((("s", s.id), ("m", mid)) for mid in s.minima)
    if component == "lowest":  # as pele draws it: the minima joined to the lowest one by stored saddles
        lowest = min(net.minima, key=lambda m: m.energy)
        keep = nx.node_connected_component(graph, ("m", lowest.id))
        graph = graph.subgraph(keep).copy()
    left_out = len(net.minima) - sum(1 for _, d in graph.nodes(data=True) if d["kind"] == "minimum")
    tree = disconnectivity_tree(graph, levels=levels)
    nodes = [TreeNode(id=n["id"], parent=n["parent"], level=n["level"], energy=n["energy"], x=n["x"], bend=n["bend"],
                      minimum_id=n["minima"][0][1] if n["leaf"] else None, size=len(n["minima"]))
             for n in drop_pass_through(tree.nodes)]
    return DisconnectivityOut(levels=tree.levels.tolist(), n_minima=tree.n_minima, total_minima=net.total_minima,
                              truncated=net.truncated, left_out=left_out, nodes=nodes)


def drop_pass_through(nodes: list[dict]) -> list[dict]:
    """The tree without basins that have exactly one child (and a parent). Such a basin holds the same
    minima as its child, so it sits at the same x: the child's line runs straight up through it. Each kept
    node records in ``bend`` the energy of the highest basin dropped above it, where its vertical line turns
    towards its parent, so the picture is the one drawn from the full tree with ~2 nodes per minimum instead
    of one per minimum and level."""
    children: dict[int, int] = {}
    for n in nodes:
        if n["parent"] is not None:
            children[n["parent"]] = children.get(n["parent"], 0) + 1
    by_id = {n["id"]: n for n in nodes}
    skip = {n["id"] for n in nodes if not n["leaf"] and n["parent"] is not None and children.get(n["id"], 0) == 1}
    out = []
    for n in nodes:
        if n["id"] in skip:
            continue
        pid, bend = n["parent"], None
        while pid is not None and pid in skip:
            bend = by_id[pid]["energy"]
            pid = by_id[pid]["parent"]
        out.append({**n, "parent": pid, "bend": bend})
    return out


@router.get("/runs/{run}/surface", response_model=SurfaceOut,
            responses={404: {"model": Error, "description": "no such run, or its system is not a 2-D surface"}})
def run_surface(read: ReadDep, run: RunId, settings: SettingsDep,
                n: Annotated[int, Query(ge=8, le=200, description="grid points per axis")] = 60) -> SurfaceOut:
    """Energy on a grid around the found minima and saddles, for systems with two coordinates."""
    def fetch(s):
        row = load_run(s, run)
        if queries.run_ndof(row) != 2:
            raise HTTPException(status_code=404, detail=f"run {row.id} ({row.system_name}) is not a 2-D surface; it has no energy grid")
        return row

    row = read(fetch)
    net = _network(read, run, settings.network_max_minima, "basin")
    potential = read.potential(row)
    pts = np.array([m.xy for m in net.minima] + [s.xy for s in net.saddles if s.xy] or [[0.0, 0.0]], dtype=float)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    pad = 0.15 * np.maximum(hi - lo, 0.5) + 0.2
    side = float(np.max(hi - lo + 2 * pad))  # square cells, so the picture is not distorted
    centre = (lo + hi) / 2
    x = np.linspace(centre[0] - side / 2, centre[0] + side / 2, n)
    y = np.linspace(centre[1] - side / 2, centre[1] + side / 2, n)
    X, Y = np.meshgrid(x, y)
    energy = potential.energy_batch(np.column_stack([X.ravel(), Y.ravel()])).reshape(n, n)
    return SurfaceOut(x=x.tolist(), y=y.tolist(), energy=energy.tolist())

"""Read-only queries for the CLI and the HTTP service: runs, status counts, keyset pages, graph export.

Every function takes a :class:`~hydra_db.store.db.Database` and reads in short transactions on its reader
engine; :func:`iter_graph` pages by primary key (one short transaction per page) so an export of a large
database never holds one snapshot for long (a long SQLite read pins the WAL).
"""

from __future__ import annotations

import csv
import json
import os
from typing import Any, Iterator

import numpy as np
from sqlalchemy import and_, func, select
from sqlalchemy.orm import Session

from ..errors import HydraInputError
from .arrays import from_bytes
from .models import Edge, Minimum, Path, Run, Saddle, StringAttempt, Worker
from .queue import task_counts

EXPORT_FORMATS = ("json", "graphml", "gexf", "csv")


def run_summary(run: Run) -> dict[str, Any]:
    return {
        "id": run.id, "system_name": run.system_name, "method": run.method, "seed": run.seed,
        "code_version": run.code_version, "created_at": run.created_at.isoformat() if run.created_at else None,
        "state": run.state, "order": run.explore_order, "max_minima": run.max_minima, "max_energy": run.max_energy,
        "max_depth": run.max_depth, "n_opened": run.n_opened, "params": run.params, "system_spec": run.system_spec,
    }


def list_runs(db) -> list[dict[str, Any]]:
    return db.read(lambda s: [run_summary(r) for r in s.execute(select(Run).order_by(Run.id)).scalars()])


def _grouped(session: Session, column, where) -> dict[str, int]:
    return {str(k): int(n) for k, n in session.execute(select(column, func.count()).where(where).group_by(column)).all()}


def run_status(db, run_id: int) -> dict[str, Any]:
    """Counts for one run: minima by explore state, saddles, edges, tasks by state, strings by outcome."""

    def q(s: Session) -> dict[str, Any]:
        run = s.get(Run, run_id)
        if run is None:
            raise HydraInputError(f"--run: no run {run_id} in this database")
        minima = _grouped(s, Minimum.explore_state, Minimum.run_id == run_id)
        return {
            "run": run_summary(run),
            "minima": {"total": sum(minima.values()), **{k: minima.get(k, 0) for k in ("new", "exploring", "explored")}},
            "saddles": int(s.execute(select(func.count()).select_from(Saddle).where(Saddle.run_id == run_id)).scalar()),
            "edges": int(s.execute(select(func.count()).select_from(Edge).where(Edge.run_id == run_id)).scalar()),
            "tasks": task_counts(s, run_id),
            "strings": _grouped(s, StringAttempt.outcome, StringAttempt.run_id == run_id),
            "workers": _grouped(s, Worker.state, Worker.run_id == run_id),
            "lowest_energy": s.execute(select(func.min(Minimum.energy)).where(Minimum.run_id == run_id)).scalar(),
        }

    return db.read(q)


def _state_dict(row, kind: str, with_coords: bool) -> dict[str, Any]:
    d = {
        "id": row.id, "kind": kind, "energy": row.energy, "n_particles": row.n_particles, "dim": row.dim,
        "contact_hash": row.contact_hash, "n_rattlers": row.n_rattlers, "n_negative": row.n_negative,
        "n_zero": row.n_zero, "grad_max": row.grad_max, "ln_prod_eig": row.ln_prod_eig,
        "eigenvalues": None if row.eigenvalues is None else from_bytes(row.eigenvalues).tolist(),
    }
    if kind == "minimum":
        d.update(depth=row.depth, explore_state=row.explore_state, found_by_saddle_id=row.found_by_saddle_id)
    else:
        d.update(found_from_minimum_id=row.found_from_minimum_id, descent_state=row.descent_state,
                 descent_minimum_id=row.descent_minimum_id, unstable_eig=row.unstable_eig)
    if with_coords:
        d["coords"] = from_bytes(row.coords, (row.n_particles, row.dim)).tolist()
    return d


def _page(db, model, kind: str, run_id: int, after_id: int, limit: int, with_coords: bool) -> list[dict[str, Any]]:
    if limit < 1 or limit > 10_000:
        raise HydraInputError(f"limit must be between 1 and 10000, got {limit}")
    stmt = (select(model).where(model.run_id == run_id, model.id > after_id).order_by(model.id).limit(limit))
    return db.read(lambda s: [_state_dict(r, kind, with_coords) for r in s.execute(stmt).scalars()])


def page_minima(db, run_id: int, after_id: int = 0, limit: int = 100, with_coords: bool = False):
    """Minima of a run with id > after_id, ascending id (keyset paging)."""
    return _page(db, Minimum, "minimum", run_id, after_id, limit, with_coords)


def page_saddles(db, run_id: int, after_id: int = 0, limit: int = 100, with_coords: bool = False):
    return _page(db, Saddle, "saddle", run_id, after_id, limit, with_coords)


def page_edges(db, run_id: int, after_id: int = 0, limit: int = 100, with_paths: bool = False) -> list[dict[str, Any]]:
    """Edges (minimum -> saddle) with id > after_id; with_paths adds the MEP half, minimum first."""

    def q(s: Session):
        cols = [Edge.id, Edge.minimum_id, Edge.saddle_id, Edge.barrier]
        stmt = select(*cols, Path.half, Path.images, Path.energies, Path.n_images).outerjoin(
            Path, and_(Path.saddle_id == Edge.saddle_id, Path.minimum_id == Edge.minimum_id)
        ) if with_paths else select(*cols)
        stmt = stmt.where(Edge.run_id == run_id, Edge.id > after_id).order_by(Edge.id).limit(limit)
        out = []
        for row in s.execute(stmt).all():
            d = {"id": row.id, "minimum_id": row.minimum_id, "saddle_id": row.saddle_id, "barrier": row.barrier}
            if with_paths:
                if row.images is not None:
                    n = int(row.n_images)
                    d["half"] = row.half
                    d["path"] = from_bytes(row.images).reshape(n, -1).tolist()
                    d["path_energies"] = from_bytes(row.energies).tolist()
                else:
                    d["half"], d["path"], d["path_energies"] = None, [], []
            out.append(d)
        return out

    if limit < 1 or limit > 10_000:
        raise HydraInputError(f"limit must be between 1 and 10000, got {limit}")
    return db.read(q)


def node_id(kind: str, row_id: int) -> str:
    """Graph node id: ``m<id>`` for minima, ``s<id>`` for saddles."""
    return f"{'m' if kind == 'minimum' else 's'}{row_id}"


def iter_graph(db, run_id: int, page: int = 500) -> Iterator[tuple[str, dict[str, Any]]]:
    """Yield ``("node", attrs)`` for every minimum and saddle, then ``("edge", attrs)`` for every edge, each
    page in its own short read transaction. Node attrs: id, kind, energy, coords (N x d lists) and the
    verification fields; edge attrs: source (minimum), target (saddle), barrier, path (minimum -> saddle),
    path_energies."""
    for model, kind in ((Minimum, "minimum"), (Saddle, "saddle")):
        after = 0
        while True:
            rows = _page(db, model, kind, run_id, after, page, True)
            for d in rows:
                d["db_id"] = d["id"]
                d["id"] = node_id(kind, d["id"])
                yield "node", d
            if len(rows) < page:
                break
            after = rows[-1]["db_id"]
    after = 0
    while True:
        rows = page_edges(db, run_id, after, page, with_paths=True)
        for e in rows:
            yield "edge", {"source": node_id("minimum", e["minimum_id"]), "target": node_id("saddle", e["saddle_id"]),
                           "barrier": e["barrier"], "path": e["path"], "path_energies": e["path_energies"],
                           "half": e["half"], "db_id": e["id"]}
        if len(rows) < page:
            break
        after = rows[-1]["id"]


def _graph_header(db, run_id: int) -> dict[str, Any]:
    run = db.read(lambda s: s.get(Run, run_id))
    if run is None:
        raise HydraInputError(f"--run: no run {run_id} in this database")
    return {"run_id": run.id, "system": run.system_name, "method": run.method, "seed": run.seed,
            "edge_direction": "source is a minimum, target a saddle; path runs source -> target"}


def build_graph(db, run_id: int, *, flat: bool = False):
    """The run as a ``networkx.DiGraph`` (edges minimum -> saddle). ``flat`` JSON-encodes list attributes
    (coords, path, eigenvalues) as strings, for GraphML/GEXF which only hold scalars."""
    import networkx as nx

    g = nx.DiGraph(**_graph_header(db, run_id))
    for what, attrs in iter_graph(db, run_id):
        attrs = {k: (json.dumps(v) if flat and isinstance(v, (list, dict)) else v) for k, v in attrs.items()
                 if not (flat and v is None)}
        if what == "node":
            g.add_node(attrs.pop("id"), **attrs)
        else:
            g.add_edge(attrs.pop("source"), attrs.pop("target"), **attrs)
    return g


def _write_json(db, run_id: int, path: str) -> dict[str, int]:
    """Stream networkx node-link JSON (``edges="edges"``) without holding the graph in memory."""
    counts = {"nodes": 0, "edges": 0}
    header = {"directed": True, "multigraph": False, "graph": _graph_header(db, run_id)}
    with open(path, "w") as fh:
        fh.write(json.dumps(header)[:-1] + ', "nodes": [')
        section = "nodes"
        for what, attrs in iter_graph(db, run_id):
            if what == "edge" and section == "nodes":
                fh.write('], "edges": [')
                section = "edges"
            kind = "nodes" if what == "node" else "edges"
            fh.write(("," if counts[kind] else "") + json.dumps(attrs))
            counts[kind] += 1
        if section == "nodes":
            fh.write('], "edges": [')
        fh.write("]}\n")
    return counts


def _write_csv(db, run_id: int, path: str) -> tuple[list[str], dict[str, int]]:
    stem = path[:-4] if path.endswith(".csv") else path
    nodes_path, edges_path = f"{stem}_nodes.csv", f"{stem}_edges.csv"
    counts = {"nodes": 0, "edges": 0}
    node_cols = ["id", "kind", "energy", "n_negative", "n_zero", "grad_max", "depth", "n_rattlers", "coords",
                 "ln_prod_eig", "unstable_eig"]
    edge_cols = ["source", "target", "barrier", "half", "path_energies", "path"]
    with open(nodes_path, "w", newline="") as fn, open(edges_path, "w", newline="") as fe:
        wn, we = csv.writer(fn), csv.writer(fe)
        wn.writerow(node_cols)
        we.writerow(edge_cols)
        for what, a in iter_graph(db, run_id):
            if what == "node":
                wn.writerow([a.get("id"), a.get("kind"), repr(a.get("energy")), a.get("n_negative"), a.get("n_zero"),
                             a.get("grad_max"), a.get("depth", ""), a.get("n_rattlers"), json.dumps(a.get("coords")),
                             _csv_float(a.get("ln_prod_eig")), _csv_float(a.get("unstable_eig"))])
                counts["nodes"] += 1
            else:
                we.writerow([a["source"], a["target"], repr(a["barrier"]), a["half"], json.dumps(a["path_energies"]),
                             json.dumps(a["path"])])
                counts["edges"] += 1
    return [nodes_path, edges_path], counts


def _csv_float(value) -> str:
    """A float column of the CSV export: repr (exact round trip), empty when not computed."""
    return "" if value is None else repr(value)


def export_graph(db, run_id: int, fmt: str, path: str) -> dict[str, Any]:
    """Write the run's graph as json (networkx node-link, edges="edges"), graphml, gexf or csv (two files:
    ``<stem>_nodes.csv`` and ``<stem>_edges.csv``). Returns the files written and the counts."""
    if fmt not in EXPORT_FORMATS:
        raise HydraInputError(f"--format must be one of {', '.join(EXPORT_FORMATS)}; got {fmt!r}")
    directory = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(directory):
        raise HydraInputError(f"-o: directory {directory!r} does not exist")
    if fmt == "json":
        counts = _write_json(db, run_id, path)
        return {"files": [path], **counts}
    if fmt == "csv":
        files, counts = _write_csv(db, run_id, path)
        return {"files": files, **counts}
    import networkx as nx

    g = build_graph(db, run_id, flat=True)
    (nx.write_graphml if fmt == "graphml" else nx.write_gexf)(g, path)
    return {"files": [path], "nodes": g.number_of_nodes(), "edges": g.number_of_edges()}


def state_coords(db, kind: str, row_id: int) -> np.ndarray:
    """Flat coordinates of one stored minimum or saddle."""
    model = Minimum if kind == "minimum" else Saddle
    row = db.read(lambda s: s.get(model, row_id))
    if row is None:
        raise HydraInputError(f"no {kind} with id {row_id}")
    return from_bytes(row.coords)

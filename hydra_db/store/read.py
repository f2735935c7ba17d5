"""Read-only queries for the CLI, the HTTP service and the analyses: runs, keyset pages, and the one graph
reader (a run's status is store/status.py's).

Every function takes a :class:`~hydra_db.store.db.Database` and reads in short transactions on its reader
engine. :func:`iter_graph` is the graph reader every consumer goes through (the file export and the service's
stream, store/export.py; :func:`read_graph`; the analyses, analysis/dbread.py): it pages by primary key (one
short transaction per page), so reading a large database never holds one snapshot for long (a long SQLite read
pins the WAL). Node ids are :func:`node_id`'s ``"m<id>"`` / ``"s<id>"`` everywhere.
"""

from __future__ import annotations

import json
from typing import Any, Iterator

import numpy as np
from sqlalchemy import and_, select
from sqlalchemy.orm import Session

from ..errors import HydraInputError
from .arrays import from_bytes
from .models import Edge, Minimum, Path, Run, Saddle

def run_summary(run: Run) -> dict[str, Any]:
    return {
        "id": run.id, "system_name": run.system_name, "method": run.method, "seed": run.seed,
        "code_version": run.code_version, "created_at": run.created_at.isoformat() if run.created_at else None,
        "state": run.state, "order": run.explore_order, "max_minima": run.max_minima, "max_energy": run.max_energy,
        "max_depth": run.max_depth, "n_opened": run.n_opened, "params": run.params, "system_spec": run.system_spec,
    }


def list_runs(db) -> list[dict[str, Any]]:
    return db.read(lambda s: [run_summary(r) for r in s.execute(select(Run).order_by(Run.id)).scalars()])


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


def iter_graph(db, run_id: int, page: int = 500, *, coords: bool = True,
               paths: bool = True) -> Iterator[tuple[str, dict[str, Any]]]:
    """The one graph reader: yield ``("node", attrs)`` for every minimum and saddle (ascending id), then
    ``("edge", attrs)`` for every edge, each page in its own short read transaction.

    Node attrs: id (:func:`node_id`), db_id, kind, energy, the verification fields and, with ``coords``, coords
    (N x d lists); edge attrs: source (a minimum), target (a saddle), barrier, db_id and, with ``paths``, half,
    path (minimum -> saddle) and path_energies. (Leave out coords and paths to read the network only.)"""
    for model, kind in ((Minimum, "minimum"), (Saddle, "saddle")):
        after = 0
        while True:
            rows = _page(db, model, kind, run_id, after, page, coords)
            for d in rows:
                d["db_id"] = d["id"]
                d["id"] = node_id(kind, d["id"])
                yield "node", d
            if len(rows) < page:
                break
            after = rows[-1]["db_id"]
    after = 0
    while True:
        rows = page_edges(db, run_id, after, page, with_paths=paths)
        for e in rows:
            attrs = {"source": node_id("minimum", e["minimum_id"]), "target": node_id("saddle", e["saddle_id"]),
                     "barrier": e["barrier"]}
            if paths:
                attrs.update(path=e["path"], path_energies=e["path_energies"], half=e["half"])
            attrs["db_id"] = e["id"]
            yield "edge", attrs
        if len(rows) < page:
            break
        after = rows[-1]["id"]


def graph_header(db, run_id: int) -> dict[str, Any]:
    """The graph attributes of a run's graph (raises HydraInputError for an unknown run)."""
    run = db.read(lambda s: s.get(Run, run_id))
    if run is None:
        raise HydraInputError(f"--run: no run {run_id} in this database")
    return {"run_id": run.id, "system": run.system_name, "method": run.method, "seed": run.seed,
            "edge_direction": "source is a minimum, target a saddle; path runs source -> target"}


def graph_from_records(records, header: dict[str, Any] | None = None, *, flat: bool = False, directed: bool = True):
    """A networkx graph of :func:`iter_graph` records: a ``DiGraph`` (edges minimum -> saddle), or with
    ``directed=False`` a ``Graph`` (what neighbourhood-based analyses walk). ``flat`` JSON-encodes list
    attributes (coords, path, eigenvalues) and drops None, for GraphML/GEXF which only hold scalars."""
    import networkx as nx

    g = (nx.DiGraph if directed else nx.Graph)(**(header or {}))
    for what, attrs in records:
        attrs = {k: (json.dumps(v) if flat and isinstance(v, (list, dict)) else v) for k, v in attrs.items()
                 if not (flat and v is None)}
        if what == "node":
            g.add_node(attrs.pop("id"), **attrs)
        else:
            g.add_edge(attrs.pop("source"), attrs.pop("target"), **attrs)
    return g


def read_graph(db, run_id: int, *, coords: bool = True, paths: bool = True, flat: bool = False,
               directed: bool = True, page: int = 500):
    """The run as a networkx graph with the export's node ids and attributes (:func:`iter_graph`,
    :func:`graph_from_records`); it is held in memory, where the export streams."""
    header = graph_header(db, run_id)
    return graph_from_records(iter_graph(db, run_id, page, coords=coords, paths=paths), header, flat=flat,
                              directed=directed)


def state_coords(db, kind: str, row_id: int) -> np.ndarray:
    """Flat coordinates of one stored minimum or saddle."""
    model = Minimum if kind == "minimum" else Saddle
    row = db.read(lambda s: s.get(model, row_id))
    if row is None:
        raise HydraInputError(f"no {kind} with id {row_id}")
    return from_bytes(row.coords)

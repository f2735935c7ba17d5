"""Reading one run out of the store for the analyses: minima, saddles, edges, string attempts, paths.

The network comes through the store's one graph reader (``hydra_db.store.read.iter_graph``: short read
transactions paged by id, node ids ``"m<id>"`` / ``"s<id>"`` as in the export and the service); it is turned
into plain arrays and dicts, and the database is closed before any numerical work starts.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import networkx as nx
import numpy as np

from ..errors import HydraInputError, HydraRuntimeError
from ..params import HSMParams

PAGE = 2000


@dataclass
class StateRow:
    id: int
    energy: float
    coords: np.ndarray


@dataclass
class RunData:
    run_id: int
    system: object  # hydra_db.systems.System rebuilt from the run's system spec
    params: HSMParams
    minima: list[StateRow] = field(default_factory=list)
    saddles: list[StateRow] = field(default_factory=list)
    edges: list[tuple[int, int]] = field(default_factory=list)  # (minimum_id, saddle_id)
    attempts: dict[int, list[tuple[int, int | None, str]]] = field(default_factory=dict)  # minimum -> [(index, saddle, outcome)]

    @property
    def potential(self):
        return self.system.potential

    def graph(self) -> nx.Graph:
        """The minimum-saddle graph, undirected: the reader's node ids (``"m<id>"`` / ``"s<id>"``) with kind,
        energy and db_id; one edge per stored edge (minimum - saddle)."""
        from ..store.read import graph_from_records, node_id

        nodes = [("node", {"id": node_id(kind, r.id), "kind": kind, "energy": r.energy, "db_id": r.id})
                 for kind, rows in (("minimum", self.minima), ("saddle", self.saddles)) for r in rows]
        links = [("edge", {"source": node_id("minimum", m), "target": node_id("saddle", s)}) for m, s in self.edges]
        return graph_from_records(nodes + links, directed=False)


def _paged(session, model, run_id: int, columns):  # (string attempts: not part of the graph)
    from sqlalchemy import select

    last = 0
    while True:
        rows = session.execute(select(*columns).where(model.run_id == run_id, model.id > last)
                               .order_by(model.id).limit(PAGE)).all()
        if not rows:
            return
        yield from rows
        last = rows[-1][0]


def load_run(db_url: str, run_id: int | None = None, *, states: bool = True, attempts: bool = True) -> RunData:
    """Minima, saddles (with coordinates when ``states``), edges and string attempts of one run.

    Raises HydraInputError for an unknown run, or a database without runs.
    """
    from ..store.db import open_db
    from ..store.models import StringAttempt
    from ..store.read import iter_graph
    from ..store.runs import select_run
    from ..systems import system_from_spec

    db = open_db(db_url, write=False)
    try:
        def header(session):
            run = select_run(session, run_id)
            if run is None:
                raise HydraRuntimeError(f"--db: {db_url} holds no runs yet; start one with `hydra-db explore`")
            return run.id, dict(run.system_spec), dict(run.params)

        rid, spec, params = db.read(header)
        data = RunData(run_id=rid, system=system_from_spec(spec), params=HSMParams.from_dict(params))

        db_ids: dict[str, int] = {}
        for what, attrs in iter_graph(db, rid, PAGE, coords=states, paths=False):
            if what == "node":
                coords = np.asarray(attrs["coords"], dtype=np.float64).ravel() if states else np.empty(0)
                row = StateRow(attrs["db_id"], float(attrs["energy"]), coords)
                (data.minima if attrs["kind"] == "minimum" else data.saddles).append(row)
                db_ids[attrs["id"]] = attrs["db_id"]
            else:
                data.edges.append((db_ids[attrs["source"]], db_ids[attrs["target"]]))
        if attempts:
            rows = db.read(lambda s: list(_paged(s, StringAttempt, rid, [
                StringAttempt.id, StringAttempt.minimum_id, StringAttempt.string_index, StringAttempt.saddle_id,
                StringAttempt.outcome])))
            for _, mid, idx, sid, outcome in rows:
                data.attempts.setdefault(int(mid), []).append((int(idx), None if sid is None else int(sid), outcome))
            for lst in data.attempts.values():
                lst.sort()
        return data
    finally:
        db.dispose()


def load_mep(db_url: str, path_id: int | None = None, saddle_id: int | None = None, run_id: int | None = None):
    """The full MEP through one saddle: ``(potential, images, energies, info)``, minimum -> saddle -> minimum.

    Given a path row id, its saddle's MEP starts with that path's minimum. Paths are stored from minimum to
    saddle; the second half is reversed so the profile runs over the saddle once.
    """
    from sqlalchemy import select

    from ..store.arrays import from_bytes
    from ..store.db import open_db
    from ..store.models import Path, Run
    from ..systems import system_from_spec

    if (path_id is None) == (saddle_id is None):
        raise HydraInputError("give a path id, or --saddle with a saddle id")
    db = open_db(db_url, write=False)
    try:
        def read(session):
            if path_id is not None:
                first = session.get(Path, int(path_id))
                if first is None:
                    raise HydraInputError(f"no path {path_id} in this database")
                sid = first.saddle_id
            else:
                first, sid = None, int(saddle_id)
            halves = session.execute(select(Path).where(Path.saddle_id == sid).order_by(Path.id)).scalars().all()
            if not halves:
                raise HydraInputError(f"no stored path through saddle {sid}")
            if run_id is not None and halves[0].run_id != int(run_id):
                raise HydraInputError(f"saddle {sid} belongs to run {halves[0].run_id}, not run {run_id}")
            if first is not None:
                halves = [first] + [h for h in halves if h.id != first.id]
            run = session.get(Run, halves[0].run_id)
            return dict(run.system_spec), [(h.id, h.minimum_id, from_bytes(h.images).reshape(h.n_images, -1),
                                            from_bytes(h.energies)) for h in halves[:2]], sid

        spec, halves, sid = db.read(read)
    finally:
        db.dispose()
    potential = system_from_spec(spec).potential
    images, energies = halves[0][2], halves[0][3]
    if len(halves) == 2:
        images = np.vstack([images, halves[1][2][::-1][1:]])
        energies = np.concatenate([energies, halves[1][3][::-1][1:]])
    info = {"saddle_id": sid, "path_ids": [h[0] for h in halves], "minimum_ids": [h[1] for h in halves]}
    return potential, images, energies, info

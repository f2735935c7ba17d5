"""Reading one run out of the store for the analyses: minima, saddles, edges, string attempts, paths.

Everything is read in short read transactions (paged by id), turned into plain arrays and dicts, and the
session is closed before any numerical work starts.
"""

from __future__ import annotations

from collections.abc import Sequence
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
        return landscape_graph(self.minima, self.saddles, self.edges)


def landscape_graph(minima: Sequence[StateRow], saddles: Sequence[StateRow], edges: Sequence[tuple[int, int]]) -> nx.Graph:
    """The minimum-saddle graph: nodes ``("m", id)`` / ``("s", id)`` with kind, energy and id; edges from ``edges``."""
    g = nx.Graph()
    for m in minima:
        g.add_node(("m", m.id), kind="minimum", energy=m.energy, id=m.id)
    for s in saddles:
        g.add_node(("s", s.id), kind="saddle", energy=s.energy, id=s.id)
    for mid, sid in edges:
        if ("m", mid) in g and ("s", sid) in g:
            g.add_edge(("m", mid), ("s", sid))
    return g


def _paged(session, model, run_id: int, columns):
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
    from ..store.arrays import from_bytes
    from ..store.db import open_db
    from ..store.models import Edge, Minimum, Saddle, StringAttempt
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

        def read_states(session, model):
            cols = [model.id, model.energy] + ([model.coords] if states else [])
            return [StateRow(int(r[0]), float(r[1]), from_bytes(r[2]) if states else np.empty(0))
                    for r in _paged(session, model, rid, cols)]

        data.minima = db.read(read_states, Minimum)
        data.saddles = db.read(read_states, Saddle)
        data.edges = db.read(lambda s: [(int(r[1]), int(r[2])) for r in
                                        _paged(s, Edge, rid, [Edge.id, Edge.minimum_id, Edge.saddle_id])])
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

"""Harmonic data in the store: the kinetics records of a run, its network version, and the backfill.

* :func:`read_network` feeds ``hydra_db.kinetics`` (which never imports the store): the minima, saddles with
  the minima of their edges, read page by page in short read transactions.
* :func:`network_version` is what a cached kinetics answer is keyed by: the run's state and edge counts and
  how many states carry harmonic data, so a grown network (or a backfill) is never served stale.
* :func:`fill_harmonic` (``hydra-db db harmonic``) recomputes ``ln_prod_eig`` / ``unstable_eig`` / ``n_zero``
  from the stored coordinates of states stored without them, with the run's own system, by the same
  verification the workers run (hydra_db.engine.verify); one short write transaction per page.
"""

from __future__ import annotations

from typing import Iterator

from sqlalchemy import bindparam, func, select, update

from ..kinetics.network import MinimumData, SaddleData
from .arrays import from_bytes
from .models import Edge, Minimum, Run, Saddle

PAGE = 2000


def _pages(db, columns, model, run_id: int, where=None) -> Iterator[list]:
    """Pages of rows of ``columns`` (the first is the model's id) for one run, ascending id, one short read
    transaction per page (so a caller may write between pages)."""
    last = 0
    while True:  # ends at the last page: ids increase strictly
        def page(session, last=last):
            stmt = select(*columns).where(model.run_id == run_id, columns[0] > last)
            if where is not None:
                stmt = stmt.where(where)
            return session.execute(stmt.order_by(columns[0]).limit(PAGE)).all()

        rows = db.read(page)
        if rows:
            yield rows
        if len(rows) < PAGE:
            return
        last = rows[-1][0]


def _paged(db, columns, model, run_id: int, where=None) -> Iterator[tuple]:
    for rows in _pages(db, columns, model, run_id, where):
        yield from rows


def read_network(db, run_id: int) -> tuple[list[MinimumData], list[SaddleData]]:
    minima = [MinimumData(int(i), float(e), lnp, nz) for i, e, lnp, nz in
              _paged(db, [Minimum.id, Minimum.energy, Minimum.ln_prod_eig, Minimum.n_zero], Minimum, run_id)]
    ends: dict[int, list[int]] = {}
    for _, mid, sid in _paged(db, [Edge.id, Edge.minimum_id, Edge.saddle_id], Edge, run_id):
        ends.setdefault(int(sid), []).append(int(mid))
    saddles = [SaddleData(int(i), float(e), lnp, ue, nz, tuple(sorted(ends.get(int(i), ())))) for i, e, lnp, ue, nz in
               _paged(db, [Saddle.id, Saddle.energy, Saddle.ln_prod_eig, Saddle.unstable_eig, Saddle.n_zero], Saddle, run_id)]
    return minima, saddles


def network_version(session, run_id: int) -> tuple[int, ...]:
    """(minima, saddles, edges, minima with ln_prod_eig, saddles with ln_prod_eig) of the run."""
    def count(model, *where):
        return int(session.execute(select(func.count()).select_from(model).where(model.run_id == run_id, *where)).scalar())

    return (count(Minimum), count(Saddle), count(Edge), count(Minimum, Minimum.ln_prod_eig.is_not(None)),
            count(Saddle, Saddle.ln_prod_eig.is_not(None), Saddle.unstable_eig.is_not(None)))


def fill_harmonic(db, run_id: int) -> dict:
    """Compute the harmonic data of every state of ``run_id`` stored without them (module docstring).
    Returns counts: filled minima/saddles, and the ids whose verification did not give them (their zero modes
    or index are not the expected ones), which stay NULL."""
    from ..engine import verify
    from ..systems import system_from_spec

    run = db.read(lambda s: s.get(Run, run_id))
    potential = system_from_spec(run.system_spec).potential
    report = {"run": run_id, "minima_filled": 0, "saddles_filled": 0, "minima_failed": [], "saddles_failed": []}
    for model, index, kind in ((Minimum, 0, "minima"), (Saddle, 1, "saddles")):
        missing = model.ln_prod_eig.is_(None) if model is Minimum else (
            model.ln_prod_eig.is_(None) | model.unstable_eig.is_(None))
        for page in _pages(db, [model.id, model.coords], model, run_id, missing):
            values = []
            for sid, coords in page:  # numerical work outside any transaction
                ver = verify(potential, from_bytes(coords), index)
                if not ver.ok or ver.ln_prod_eig is None or (index == 1 and ver.unstable_eig is None):
                    report[f"{kind}_failed"].append(int(sid))
                    continue
                v = {"b_id": int(sid), "b_ln_prod_eig": float(ver.ln_prod_eig), "b_n_zero": int(ver.n_zero)}
                if index == 1:
                    v["b_unstable_eig"] = float(ver.unstable_eig)
                values.append(v)
            if values:
                table = model.__table__
                cols = {name: bindparam(f"b_{name}") for name in ("ln_prod_eig", "n_zero", "unstable_eig")
                        if f"b_{name}" in values[0]}
                stmt = update(table).where(table.c.id == bindparam("b_id")).values(**cols)
                db.write(lambda s, stmt=stmt, values=values: s.connection().execute(stmt, values))
                report[f"{kind}_filled"] += len(values)
    return report



def export_pathsample(db, run_id: int, directory: str) -> dict:
    """Write the run as PATHSAMPLE's min.data, ts.data, points.min and points.ts into ``directory``
    (hydra_db.kinetics.pathsample for the layout). Minima lowest energy first; the saddles that join two
    distinct stored minima, in id order. Coordinates are copied page by page into their records, so memory
    stays bounded. Refused, before anything is written, when a state lacks harmonic data."""
    import os

    import numpy as np

    from ..errors import HydraInputError
    from ..kinetics import pathsample
    from ..kinetics.network import joining_saddles, missing_harmonic_error

    if not os.path.isdir(directory):
        raise HydraInputError(f"-o: {directory!r} is not a directory (create it first)")
    minima, saddles = read_network(db, run_id)
    if not minima:
        raise HydraInputError(f"run {run_id} holds no minima yet")
    ts = joining_saddles(saddles, {m.id for m in minima})
    missing_m = [m.id for m in minima if m.ln_prod_eig is None]
    missing_s = [s.id for s in ts if s.ln_prod_eig is None]
    if missing_m or missing_s:
        raise missing_harmonic_error(missing_m, missing_s, run_id)
    order = sorted(minima, key=lambda m: (m.energy, m.id))
    line = {m.id: k + 1 for k, m in enumerate(order)}
    ndof = db.read(lambda s: s.execute(select(Minimum.n_particles * Minimum.dim).where(Minimum.run_id == run_id)
                                       .limit(1)).scalar())
    path = {name: os.path.join(directory, name) for name in pathsample.FILES + pathsample.ID_FILES}
    with open(path["min.data"], "w") as fm, open(path["hydra_ids.min"], "w") as im:
        for m in order:
            fm.write(pathsample.min_line(m.energy, m.ln_prod_eig))
            im.write(f"{m.id}\n")
    with open(path["ts.data"], "w") as ft, open(path["hydra_ids.ts"], "w") as it:
        for s in ts:
            a, b = s.minima
            ft.write(pathsample.ts_line(s.energy, s.ln_prod_eig, line[a], line[b]))
            it.write(f"{s.id}\n")
    ts_record = {s.id: k for k, s in enumerate(ts)}
    for model, name, record in ((Minimum, "points.min", {i: k - 1 for i, k in line.items()}),
                                (Saddle, "points.ts", ts_record)):
        with open(path[name], "wb") as fh:
            fh.truncate(len(record) * ndof * 8)
            for page in _pages(db, [model.id, model.coords], model, run_id):
                for sid, coords in page:
                    k = record.get(int(sid))
                    if k is None:
                        continue
                    x = from_bytes(coords).astype("=d", copy=False)
                    fh.seek(k * ndof * 8)
                    fh.write(np.ascontiguousarray(x).tobytes())
    return {"files": [path[n] for n in pathsample.FILES], "minima": len(order), "transition_states": len(ts),
            "ndof": int(ndof)}

"""Read queries of the service. Each function takes a Session inside one short read transaction.

Every query is bounded: counts run on covering indexes, lists are keyset-paged (``WHERE (energy, id) >
(:e, :i) ORDER BY energy, id LIMIT n``), recent-activity figures look at the newest rows by primary key
only. Nothing scans a table in Python, and nothing holds a snapshot longer than one request.
"""

from __future__ import annotations

import heapq
from collections import defaultdict
from typing import Iterable, Sequence

import numpy as np
from sqlalchemy import bindparam, func, select, tuple_
from sqlalchemy.orm import Session

from hydra_db.store.arrays import from_bytes
from hydra_db.store.models import Edge, Minimum, Path, Run, Saddle
from hydra_db.store.status import utc

from . import schemas
from .routes.common import encode_cursor

ID_CHUNK = 500  # ids per IN (...) list


def chunks(ids: Sequence[int], size: int = ID_CHUNK) -> Iterable[Sequence[int]]:
    for i in range(0, len(ids), size):
        yield ids[i:i + size]


def run_ndof(run: Run) -> int | None:
    positions = run.system_spec.get("positions")
    return int(np.size(positions)) if positions is not None else None


def run_out(run: Run) -> schemas.RunOut:
    spec = {k: v for k, v in run.system_spec.items() if k != "positions"}  # the start is not needed to draw
    return schemas.RunOut(
        id=run.id, system=run.system_name, system_spec=spec, ndof=run_ndof(run), parameters=run.params,
        method=run.method, seed=run.seed, state=run.state, explore_order=run.explore_order,
        max_minima=run.max_minima, max_energy=run.max_energy, max_depth=run.max_depth, created_at=utc(run.created_at),
    )


def list_runs(session: Session) -> list[schemas.RunOut]:
    return [run_out(r) for r in session.execute(select(Run).order_by(Run.id)).scalars()]


# -- minima ------------------------------------------------------------------------------------------
def _keyset(query, model, sort: str, cursor, limit: int):
    if sort == "energy":
        if cursor is not None:
            query = query.where(tuple_(model.energy, model.id) > tuple_(cursor[0], cursor[1]))
        return query.order_by(model.energy, model.id).limit(limit + 1)
    if cursor is not None:
        query = query.where(model.id > cursor[1])
    return query.order_by(model.id).limit(limit + 1)


def _next_after(rows, limit: int) -> str | None:
    if len(rows) <= limit:
        return None
    last = rows[limit - 1]
    return encode_cursor(last.energy, last.id)


def minimum_summary(m: Minimum) -> schemas.MinimumSummary:
    return schemas.MinimumSummary(id=m.id, energy=m.energy, state=m.explore_state, depth=m.depth, n_rattlers=m.n_rattlers,
                                  contact_hash=m.contact_hash, created_at=utc(m.created_at))


def minima_page(session: Session, run_id: int, *, limit: int, sort: str, cursor, emin: float | None, emax: float | None,
                state: str | None) -> schemas.MinimaPage:
    q = select(Minimum).where(Minimum.run_id == run_id)
    if state is not None:
        q = q.where(Minimum.explore_state == state)
    if emin is not None:
        q = q.where(Minimum.energy >= emin)
    if emax is not None:
        q = q.where(Minimum.energy <= emax)
    rows = session.execute(_keyset(q, Minimum, sort, cursor, limit)).scalars().all()
    return schemas.MinimaPage(limit=limit, next_after=_next_after(rows, limit),
                              items=[minimum_summary(m) for m in rows[:limit]])


def _structure(potential, coords: np.ndarray) -> tuple[list[tuple[int, int]], list[int]]:
    pairs = potential.contact_pairs(coords)
    rattlers = np.flatnonzero(potential.rattler_mask(coords))
    return [(int(i), int(j)) for i, j in np.asarray(pairs).reshape(-1, 2)], [int(i) for i in rattlers]


def _eigen(blob: bytes | None) -> list[float]:
    values = from_bytes(blob)
    return [] if values is None else values.tolist()


def minimum_detail(session: Session, m: Minimum, potential) -> schemas.MinimumDetail:
    coords = from_bytes(m.coords)
    contacts, rattlers = _structure(potential, coords)
    mine = session.execute(select(Edge.saddle_id, Edge.barrier, Saddle.energy, Saddle.descent_minimum_id,
                                  Saddle.found_from_minimum_id)
                           .join(Saddle, Saddle.id == Edge.saddle_id)
                           .where(Edge.minimum_id == m.id).order_by(Saddle.energy, Edge.saddle_id)).all()
    saddle_ids = [r.saddle_id for r in mine]
    other: dict[int, tuple[int, float]] = {}
    for part in chunks(saddle_ids):
        for sid, mid, barrier in session.execute(select(Edge.saddle_id, Edge.minimum_id, Edge.barrier)
                                                 .where(Edge.saddle_id.in_(part), Edge.minimum_id != m.id)):
            other[sid] = (mid, barrier)
    paths = dict(session.execute(select(Path.saddle_id, Path.id).where(Path.minimum_id == m.id)).all())
    neighbours = []
    for r in mine:
        if r.saddle_id in other:
            nb_id, back = other[r.saddle_id]
        elif r.descent_minimum_id == m.id and r.found_from_minimum_id == m.id:
            nb_id, back = m.id, r.barrier  # both descents fell back into this minimum
        else:
            nb_id, back = None, None
        neighbours.append(schemas.Neighbour(saddle_id=r.saddle_id, saddle_energy=r.energy, barrier=r.barrier,
                                            minimum_id=nb_id, barrier_back=back, path_id=paths.get(r.saddle_id)))
    return schemas.MinimumDetail(
        **minimum_summary(m).model_dump(), coords=coords.tolist(), n_particles=m.n_particles, dim=m.dim,
        contacts=contacts, rattlers=rattlers, eigenvalues=_eigen(m.eigenvalues), n_negative=m.n_negative,
        n_zero=m.n_zero, grad_max=m.grad_max, found_by_saddle_id=m.found_by_saddle_id, neighbours=neighbours,
    )


# -- saddles -----------------------------------------------------------------------------------------
def _saddle_minima(session: Session, saddle_ids: Sequence[int]) -> dict[int, list[tuple[int, float]]]:
    """saddle id -> [(minimum id, barrier)], origin first."""
    out: dict[int, list[tuple[int, float]]] = defaultdict(list)
    for part in chunks(list(saddle_ids)):
        for sid, mid, barrier in session.execute(select(Edge.saddle_id, Edge.minimum_id, Edge.barrier)
                                                 .where(Edge.saddle_id.in_(part)).order_by(Edge.saddle_id, Edge.id)):
            out[sid].append((mid, barrier))
    return out


def saddle_summary(s: Saddle, ends: list[tuple[int, float]]) -> schemas.SaddleSummary:
    ends = sorted(ends, key=lambda e: e[0] != s.found_from_minimum_id)
    return schemas.SaddleSummary(id=s.id, energy=s.energy, minima=[e[0] for e in ends], descent_state=s.descent_state,
                                 n_negative=s.n_negative, created_at=utc(s.created_at))


def saddles_page(session: Session, run_id: int, *, limit: int, sort: str, cursor, emin: float | None,
                 emax: float | None) -> schemas.SaddlesPage:
    q = select(Saddle).where(Saddle.run_id == run_id)
    if emin is not None:
        q = q.where(Saddle.energy >= emin)
    if emax is not None:
        q = q.where(Saddle.energy <= emax)
    rows = session.execute(_keyset(q, Saddle, sort, cursor, limit)).scalars().all()
    ends = _saddle_minima(session, [s.id for s in rows[:limit]])
    return schemas.SaddlesPage(limit=limit, next_after=_next_after(rows, limit),
                               items=[saddle_summary(s, ends.get(s.id, [])) for s in rows[:limit]])


def saddle_detail(session: Session, s: Saddle, potential) -> schemas.SaddleDetail:
    coords = from_bytes(s.coords)
    contacts, rattlers = _structure(potential, coords)
    ends = sorted(_saddle_minima(session, [s.id]).get(s.id, []), key=lambda e: e[0] != s.found_from_minimum_id)
    paths = session.execute(select(Path.id, Path.minimum_id).where(Path.saddle_id == s.id).order_by(Path.id)).all()
    origin_path = next((pid for pid, mid in paths if mid == s.found_from_minimum_id), paths[0][0] if paths else None)
    summary = saddle_summary(s, ends)
    return schemas.SaddleDetail(
        **summary.model_dump(), coords=coords.tolist(), n_particles=s.n_particles, dim=s.dim, contacts=contacts,
        rattlers=rattlers, eigenvalues=_eigen(s.eigenvalues), n_zero=s.n_zero, grad_max=s.grad_max,
        found_from_minimum_id=s.found_from_minimum_id, barriers=[e[1] for e in ends], path_id=origin_path,
        path_ids=[pid for pid, _ in paths],
    )


# -- paths -------------------------------------------------------------------------------------------
def mep(session: Session, path: Path, potential) -> schemas.PathOut:
    """The whole MEP through ``path``'s saddle: this half (minimum -> saddle), then the other stored half
    reversed (saddle -> other minimum). The reaction coordinate is the arclength by minimum image."""
    first = from_bytes(path.images).reshape(path.n_images, -1)
    ndof = first.shape[1]
    energies = from_bytes(path.energies)
    other = session.execute(select(Path).where(Path.saddle_id == path.saddle_id, Path.id != path.id)
                            .order_by(Path.id).limit(1)).scalar()
    minima, halves = [path.minimum_id], [path.id]
    images, energy = first, energies
    saddle_index = path.n_images - 1
    if other is not None:
        second = from_bytes(other.images).reshape(other.n_images, ndof)[::-1]
        second_e = from_bytes(other.energies)[::-1]
        # both halves end on the saddle image; keep it once
        images = np.vstack([first, second[1:]])
        energy = np.concatenate([energies, second_e[1:]])
        minima.append(other.minimum_id)
        halves.append(other.id)
    steps = np.array([np.linalg.norm(potential.displacement(images[i], images[i + 1])) for i in range(len(images) - 1)])
    s = np.concatenate([[0.0], np.cumsum(steps)])
    total = float(s[-1])
    s = s / total if total > 0 else s
    return schemas.PathOut(id=path.id, saddle_id=path.saddle_id, minima=minima, half_ids=halves, n_images=len(images),
                           saddle_index=saddle_index, s=s.tolist(), arclength=total, energies=energy.tolist(),
                           images=images.tolist())


# -- the network the dashboard draws ---------------------------------------------------------------
def _xy(blob: bytes, two_d: bool):
    if not two_d:
        return None
    c = from_bytes(blob)
    return (float(c[0]), float(c[1]))


def lowest_basin_ids(session: Session, run_id: int, lowest_id: int, n: int) -> list[int]:
    """Up to ``n`` minima grown from ``lowest_id`` over the lowest saddles first (Prim's order): the
    minima the disconnectivity graph joins to the global minimum at the lowest energies. One indexed
    query per added minimum."""
    e1, e2 = Edge.__table__.alias("e1"), Edge.__table__.alias("e2")
    step = (select(e2.c.minimum_id, Saddle.energy, Saddle.id)
            .select_from(e1.join(Saddle, Saddle.id == e1.c.saddle_id).join(e2, e2.c.saddle_id == e1.c.saddle_id))
            .where(e1.c.minimum_id == bindparam("m"), e2.c.minimum_id != bindparam("m")))
    chosen, order, heap = {lowest_id}, [lowest_id], []

    def expand(mid: int) -> None:
        for other, energy, sid in session.execute(step, {"m": mid}):
            if other not in chosen:
                heapq.heappush(heap, (energy, sid, other))

    expand(lowest_id)
    while heap and len(order) < n:
        _, _, mid = heapq.heappop(heap)
        if mid in chosen:
            continue
        chosen.add(mid)
        order.append(mid)
        expand(mid)
    return order


def network(session: Session, run: Run, max_minima: int, select_by: str = "basin") -> schemas.NetworkOut:
    """At most ``max_minima`` minima and the saddles among them (both ends inside). When the run holds more:
    ``basin`` takes the minima joined to the lowest one over the lowest saddles (then the lowest of the
    rest, if that basin is smaller), ``lowest`` the lowest in energy."""
    rid = run.id
    two_d = run_ndof(run) == 2
    total = session.execute(select(func.count()).select_from(Minimum).where(Minimum.run_id == rid)).scalar_one()
    n_saddles = session.execute(select(func.count()).select_from(Saddle).where(Saddle.run_id == rid)).scalar_one()
    cols = [Minimum.id, Minimum.energy, Minimum.explore_state] + ([Minimum.coords] if two_d else [])
    by_energy = select(*cols).where(Minimum.run_id == rid).order_by(Minimum.energy, Minimum.id)
    if total > max_minima and select_by == "basin":
        lowest = session.execute(by_energy.limit(1)).first()
        ids = lowest_basin_ids(session, rid, lowest.id, max_minima)
        rows = [r for part in chunks(ids) for r in session.execute(select(*cols).where(Minimum.id.in_(part)))]
        if len(rows) < max_minima:
            taken = set(ids)
            extra = session.execute(by_energy.limit(max_minima + len(ids))).all()
            rows += [r for r in extra if r.id not in taken][:max_minima - len(rows)]
        rows.sort(key=lambda r: (r.energy, r.id))
    else:
        rows = session.execute(by_energy.limit(max_minima)).all()
    minima = [schemas.NetworkMinimum(id=r.id, energy=r.energy, state=r.explore_state,
                                     xy=_xy(r.coords, two_d) if two_d else None) for r in rows]
    included = {m.id for m in minima}
    ends: dict[int, list[int]] = defaultdict(list)
    for part in chunks(sorted(included)):
        for sid, mid in session.execute(select(Edge.saddle_id, Edge.minimum_id).where(Edge.minimum_id.in_(part))):
            ends[sid].append(mid)
    saddle_ids = sorted(ends)
    # a saddle is drawn only when all its minima are drawn: fetch the edges of the candidates once more
    full = _saddle_minima(session, saddle_ids)
    saddles = []
    for part in chunks(saddle_ids):
        cols = [Saddle.id, Saddle.energy, Saddle.found_from_minimum_id] + ([Saddle.coords] if two_d else [])
        for r in session.execute(select(*cols).where(Saddle.id.in_(part))):
            mids = sorted((mid for mid, _ in full.get(r.id, [])), key=lambda mid: mid != r.found_from_minimum_id)
            if mids and all(mid in included for mid in mids):
                saddles.append(schemas.NetworkSaddle(id=r.id, energy=r.energy, minima=mids,
                                                     xy=_xy(r.coords, two_d) if two_d else None))
    saddles.sort(key=lambda s: s.id)
    return schemas.NetworkOut(total_minima=total, total_saddles=n_saddles, truncated=total > len(minima),
                              minima=minima, saddles=saddles)


__all__ = ["list_runs", "run_out", "minima_page", "minimum_detail", "saddles_page", "saddle_detail", "mep",
           "network"]

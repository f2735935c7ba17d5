"""What the paper asks of a run, for the dashboard: the saturation of the saddle count against the strings
launched, and the distribution of barriers. Both read their rows in keyset pages (one short transaction each)."""

from __future__ import annotations

from typing import Annotated

import numpy as np
from fastapi import APIRouter, Query
from sqlalchemy import select

from hydra_db.analysis.saddle_counts import unique_counts
from hydra_db.store.models import Edge, Minimum, StringAttempt

from ..deps import ReadDep, RunId, SettingsDep, load_run
from ..schemas import BarriersOut, Curve, MinimumCurve, SaturationOut
from .common import READ_RESPONSES

router = APIRouter(tags=["runs"], responses=READ_RESPONSES)

PAGE = 5000
CurveMinima = Annotated[int, Query(ge=1, le=1000, description="per-minimum curves returned (the minima with the most strings)")]
Points = Annotated[int, Query(ge=2, le=10_000, description="points of the run's curve at most")]
Bins = Annotated[int, Query(ge=1, le=500, description="histogram bins")]


def _paged(read, run_id: int, model, columns) -> list[tuple]:
    """Every row of ``columns`` (the first is ``model.id``) of one run, ascending id, in keyset pages."""
    rows: list[tuple] = []
    after = 0
    while True:
        stmt = select(*columns).where(model.run_id == run_id, model.id > after).order_by(model.id).limit(PAGE)
        page = read(lambda s: [tuple(r) for r in s.execute(stmt).all()])
        rows += page
        if len(page) < PAGE:
            return rows
        after = page[-1][0]


def thin(n: int, points: int) -> np.ndarray:
    """Indices 0..n-1 thinned to at most ``points``, evenly spaced, the first and the last kept."""
    if n <= points:
        return np.arange(n)
    return np.unique(np.round(np.linspace(0, n - 1, points)).astype(int))


def saturation(read, run_id: int, max_minima: int, points: int) -> SaturationOut:
    attempts = _paged(read, run_id, StringAttempt,
                      [StringAttempt.id, StringAttempt.minimum_id, StringAttempt.string_index, StringAttempt.saddle_id])
    run_counts = unique_counts([sid for _, _, _, sid in attempts])
    keep = thin(len(attempts), points)
    run_curve = Curve(strings=(keep + 1).tolist(), saddles=run_counts[keep].astype(float).tolist())

    per_minimum: dict[int, list[tuple[int, int | None]]] = {}
    for _, mid, index, sid in attempts:
        per_minimum.setdefault(mid, []).append((index, sid))
    curves = {mid: unique_counts([sid for _, sid in sorted(rows)]) for mid, rows in per_minimum.items()}
    k_max = max((len(c) for c in curves.values()), default=0)
    sums, counts = np.zeros(k_max), np.zeros(k_max, dtype=np.int64)
    for c in curves.values():
        sums[: len(c)] += c
        counts[: len(c)] += 1
    mean = Curve(strings=list(range(1, k_max + 1)), saddles=(sums / np.maximum(counts, 1)).tolist())

    shown = sorted(curves, key=lambda mid: (-len(curves[mid]), mid))[:max_minima]
    energies = dict(read(lambda s: s.execute(select(Minimum.id, Minimum.energy).where(Minimum.id.in_(shown))).all())) if shown else {}
    minima = [MinimumCurve(minimum_id=mid, energy=energies[mid], strings=list(range(1, len(curves[mid]) + 1)),
                           saddles=curves[mid].astype(float).tolist()) for mid in shown]
    return SaturationOut(strings=len(attempts), distinct_saddles=int(run_counts[-1]) if len(attempts) else 0,
                         run=run_curve, mean=mean, mean_minima=counts.tolist(), minima=minima,
                         total_minima=len(curves))


@router.get("/runs/{run}/saturation", response_model=SaturationOut)
def run_saturation(read: ReadDep, run: RunId, settings: SettingsDep, max_minima: CurveMinima = 20,
                   points: Points = 500) -> SaturationOut:
    """Distinct saddles against strings launched: over the whole run, per minimum (its strings in index
    order), and the per-minimum mean. When a minimum's curve flattens, more strings find no new saddle."""
    run_id = read(lambda s: load_run(s, run).id)
    return read.views.get_or_compute(("saturation", run_id, max_minima, points),
                                     lambda: saturation(read, run_id, max_minima, points))


def barrier_histogram(barriers: np.ndarray, bins: int) -> BarriersOut:
    finite = barriers[np.isfinite(barriers)]
    if finite.size == 0:
        return BarriersOut(n=0, bin_edges=[], counts=[])
    counts, edges = np.histogram(finite, bins=bins)
    return BarriersOut(n=int(finite.size), bin_edges=edges.tolist(), counts=counts.tolist(), min=float(finite.min()),
                       median=float(np.median(finite)), max=float(finite.max()))


@router.get("/runs/{run}/barriers", response_model=BarriersOut)
def run_barriers(read: ReadDep, run: RunId, bins: Bins = 30) -> BarriersOut:
    """Histogram of E_saddle - E_minimum over every stored minimum-saddle edge (ε)."""
    run_id = read(lambda s: load_run(s, run).id)

    def compute() -> BarriersOut:
        rows = _paged(read, run_id, Edge, [Edge.id, Edge.barrier])
        return barrier_histogram(np.array([b for _, b in rows], dtype=np.float64), bins)

    return read.views.get_or_compute(("barriers", run_id, bins), compute)

"""Saddles: keyset-paged list, one saddle with its minima, barriers and paths."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from hydra_db.store.models import Saddle

from .. import queries
from ..deps import ReadDep, RunId, load_row, load_run
from ..schemas import SaddleDetail, SaddlesPage
from .common import READ_RESPONSES, After, EnergyBound, Limit, ObjectId, SortKey, decode_cursor, empty_energy_range

router = APIRouter(tags=["saddles"], responses=READ_RESPONSES)


@router.get("/runs/{run}/saddles", response_model=SaddlesPage)
def list_saddles(read: ReadDep, run: RunId, limit: Limit = 100, after: After = None,
                 sort: Annotated[SortKey, Query(description="energy (then id) or id")] = "energy",
                 emin: EnergyBound = None, emax: EnergyBound = None) -> SaddlesPage:
    """Saddles in pages: pass `next_after` back as `after` for the next page."""
    if empty_energy_range(emin, emax):
        return SaddlesPage(limit=limit, next_after=None, items=[])
    return read(lambda s: queries.saddles_page(s, load_run(s, run).id, limit=limit, sort=sort, cursor=decode_cursor(after),
                                                 emin=emin, emax=emax))


@router.get("/runs/{run}/saddles/{saddle}", response_model=SaddleDetail)
def get_saddle(read: ReadDep, run: RunId, saddle: ObjectId) -> SaddleDetail:
    """Coordinates, energy, its minima with the barriers, Hessian eigenvalues, the stored half-paths."""
    def fetch(s):
        row = load_run(s, run)
        return queries.saddle_detail(s, load_row(s, Saddle, saddle, row, "saddle"), read.potential(row))

    return read(fetch)

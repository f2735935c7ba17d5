"""Minima: keyset-paged list, one minimum with its structure and neighbours."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from hydra_db.store.models import Minimum

from .. import queries
from ..deps import ReadDep, RunId, load_row, load_run
from ..schemas import MinimaPage, MinimumDetail, MinimumState
from .common import READ_RESPONSES, After, EnergyBound, Limit, ObjectId, SortKey, decode_cursor, empty_energy_range

router = APIRouter(tags=["minima"], responses=READ_RESPONSES)


@router.get("/runs/{run}/minima", response_model=MinimaPage)
def list_minima(read: ReadDep, run: RunId, limit: Limit = 100, after: After = None,
                sort: Annotated[SortKey, Query(description="energy (then id) or id")] = "energy",
                emin: EnergyBound = None, emax: EnergyBound = None,
                state: Annotated[MinimumState | None, Query(description="explore state")] = None) -> MinimaPage:
    """Minima in pages: pass `next_after` back as `after` for the next page (keyset paging, no OFFSET)."""
    if empty_energy_range(emin, emax):
        return MinimaPage(limit=limit, next_after=None, items=[])
    return read(lambda s: queries.minima_page(s, load_run(s, run).id, limit=limit, sort=sort, cursor=decode_cursor(after),
                                                emin=emin, emax=emax, state=state))


@router.get("/runs/{run}/minima/{minimum}", response_model=MinimumDetail)
def get_minimum(read: ReadDep, run: RunId, minimum: ObjectId) -> MinimumDetail:
    """Coordinates, energy, contacts, rattlers, lowest Hessian eigenvalues, neighbours with barriers."""
    def fetch(s):
        row = load_run(s, run)
        return queries.minimum_detail(s, load_row(s, Minimum, minimum, row, "minimum"), read.potential(row))

    return read(fetch)

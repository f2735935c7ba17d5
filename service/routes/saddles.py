"""Saddles: keyset-paged list, one saddle with its minima, barriers and paths."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Request

from hydra_db.store.models import Saddle

from .. import queries
from ..deps import RunDep, SessionDep, potential_for
from ..schemas import SaddleDetail, SaddlesPage
from .common import READ_RESPONSES, After, EnergyBound, Limit, ObjectId, SortKey, decode_cursor, empty_energy_range, not_found

router = APIRouter(tags=["saddles"], responses=READ_RESPONSES)


@router.get("/runs/{run}/saddles", response_model=SaddlesPage)
def list_saddles(run: RunDep, session: SessionDep, limit: Limit = 100, after: After = None,
                 sort: Annotated[SortKey, Query(description="energy (then id) or id")] = "energy",
                 emin: EnergyBound = None, emax: EnergyBound = None) -> SaddlesPage:
    """Saddles in pages: pass `next_after` back as `after` for the next page."""
    if empty_energy_range(emin, emax):
        return SaddlesPage(limit=limit, next_after=None, items=[])
    return queries.saddles_page(session, run.id, limit=limit, sort=sort, cursor=decode_cursor(after),
                                emin=emin, emax=emax)


@router.get("/runs/{run}/saddles/{saddle}", response_model=SaddleDetail)
def get_saddle(request: Request, run: RunDep, saddle: ObjectId, session: SessionDep) -> SaddleDetail:
    row = session.get(Saddle, saddle)
    if row is None or row.run_id != run.id:
        raise not_found("saddle", saddle, run.id)
    return queries.saddle_detail(session, row, potential_for(request, run))

"""Minima: keyset-paged list, one minimum with its structure and neighbours."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Query, Request

from hydra_db.store.models import Minimum

from .. import queries
from ..deps import RunDep, SessionDep, potential_for
from ..schemas import MinimaPage, MinimumDetail
from .common import READ_RESPONSES, After, EnergyBound, Limit, ObjectId, SortKey, decode_cursor, empty_energy_range, not_found

router = APIRouter(tags=["minima"], responses=READ_RESPONSES)


@router.get("/runs/{run}/minima", response_model=MinimaPage)
def list_minima(run: RunDep, session: SessionDep, limit: Limit = 100, after: After = None,
                sort: Annotated[SortKey, Query(description="energy (then id) or id")] = "energy",
                emin: EnergyBound = None, emax: EnergyBound = None,
                state: Annotated[Literal["new", "exploring", "explored"] | None, Query(description="explore state")] = None) -> MinimaPage:
    """Minima in pages: pass `next_after` back as `after` for the next page (keyset paging, no OFFSET)."""
    if empty_energy_range(emin, emax):
        return MinimaPage(limit=limit, next_after=None, items=[])
    return queries.minima_page(session, run.id, limit=limit, sort=sort, cursor=decode_cursor(after),
                               emin=emin, emax=emax, state=state)


@router.get("/runs/{run}/minima/{minimum}", response_model=MinimumDetail)
def get_minimum(request: Request, run: RunDep, minimum: ObjectId, session: SessionDep) -> MinimumDetail:
    """Coordinates, energy, contacts, rattlers, lowest Hessian eigenvalues, neighbours with barriers."""
    row = session.get(Minimum, minimum)
    if row is None or row.run_id != run.id:
        raise not_found("minimum", minimum, run.id)
    return queries.minimum_detail(session, row, potential_for(request, run))

"""Minimum-energy paths: the whole MEP through a saddle, against the normalised arclength."""

from __future__ import annotations

from fastapi import APIRouter, Request

from hydra_db.store.models import Path

from .. import queries
from ..deps import RunDep, SessionDep, potential_for
from ..schemas import PathOut
from .common import READ_RESPONSES, ObjectId, not_found

router = APIRouter(tags=["paths"], responses=READ_RESPONSES)


@router.get("/runs/{run}/paths/{path}", response_model=PathOut)
def get_path(request: Request, run: RunDep, path: ObjectId, session: SessionDep) -> PathOut:
    """Images and energies from this half's minimum over the saddle to the other minimum (when that half
    is stored); `s` is the arclength by minimum image, normalised to [0, 1] (the paper's Fig. 1c)."""
    row = session.get(Path, path)
    if row is None or row.run_id != run.id:
        raise not_found("path", path, run.id)
    return queries.mep(session, row, potential_for(request, run))

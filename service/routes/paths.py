"""Minimum-energy paths: the whole MEP through a saddle, against the normalised arclength."""

from __future__ import annotations

from fastapi import APIRouter

from hydra_db.store.models import Path

from .. import queries
from ..deps import ReadDep, RunId, load_row, load_run
from ..schemas import PathOut
from .common import READ_RESPONSES, ObjectId

router = APIRouter(tags=["paths"], responses=READ_RESPONSES)


@router.get("/runs/{run}/paths/{path}", response_model=PathOut)
def get_path(read: ReadDep, run: RunId, path: ObjectId) -> PathOut:
    """Images and energies from this half's minimum over the saddle to the other minimum (when that half
    is stored); `s` is the arclength by minimum image, normalised to [0, 1] (the paper's Fig. 1c)."""
    def fetch(s):
        row = load_run(s, run)
        return queries.mep(s, load_row(s, Path, path, row, "path"), read.potential(row))

    return read(fetch)

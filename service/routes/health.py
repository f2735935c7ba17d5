"""GET /health: the service answers, and whether the database does."""

from __future__ import annotations

from fastapi import APIRouter, Request
from sqlalchemy import text
from sqlalchemy.exc import DBAPIError

from hydra_db import __version__

from ..schemas import Health

router = APIRouter(tags=["health"])


@router.get("/health", response_model=Health)
def health(request: Request) -> Health:
    try:
        with request.app.state.db.reader.connect() as conn:
            conn.execute(text("SELECT 1"))
        database = "ok"
    except DBAPIError:
        database = "unavailable"
    return Health(status="ok", database=database, writable=request.app.state.settings.writable, version=__version__)

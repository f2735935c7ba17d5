"""Helpers shared by the routers: documented error responses, 404/422 helpers, keyset cursors, UTC times."""

from __future__ import annotations

import datetime as dt
import math
from typing import Annotated, Literal

from fastapi import HTTPException, Path, Query

from ..schemas import Error

# Documented on every router so the OpenAPI spec names every status the service can answer with.
READ_RESPONSES = {
    404: {"model": Error, "description": "no such run, minimum, saddle or path"},
    503: {"model": Error, "description": "the database is busy or unreachable; retry"},
}

ObjectId = Annotated[int, Path(ge=1, le=2**62, description="id")]
Limit = Annotated[int, Query(ge=1, le=1000, description="rows per page (1-1000)")]
After = Annotated[str | None, Query(max_length=80, description="cursor: `next_after` of the previous page")]
EnergyBound = Annotated[float | None, Query(allow_inf_nan=False, description="energy bound (finite)")]
SortKey = Literal["energy", "id"]


def not_found(what: str, ident: int, run_id: int) -> HTTPException:
    return HTTPException(status_code=404, detail=f"{what} {ident} not found in run {run_id}")


def bad_param(where: str, name: str, message: str) -> HTTPException:
    """A 422 in FastAPI's own validation-error shape, so clients parse one format."""
    return HTTPException(status_code=422, detail=[{"loc": [where, name], "msg": message, "type": "value_error"}])


def check_energy_range(emin: float | None, emax: float | None) -> None:
    if emin is not None and emax is not None and emin > emax:
        raise bad_param("query", "emin", f"emin ({emin}) must not exceed emax ({emax})")


def encode_cursor(sort: SortKey, energy: float, ident: int) -> str:
    # repr of a float round-trips exactly, so the next page starts precisely after this row
    return f"{ident}" if sort == "id" else f"{energy!r}:{ident}"


def decode_cursor(sort: SortKey, after: str | None) -> tuple[float | None, int] | None:
    """``after`` as (energy, id); 422 naming ``after`` when it is not a cursor of this sort order."""
    if after is None:
        return None
    try:
        if sort == "id":
            ident, energy = int(after), None
        else:
            head, _, tail = after.rpartition(":")
            energy, ident = float(head), int(tail)
            if not math.isfinite(energy):
                raise ValueError
    except ValueError:
        form = "<id>" if sort == "id" else "<energy>:<id>"
        raise bad_param("query", "after", f"after must be a cursor {form} as returned in next_after (sort={sort}), got {after!r}") from None
    if not 0 <= ident <= 2**62:
        raise bad_param("query", "after", f"after: id out of range, got {ident}")
    return energy, ident


def utc(value: dt.datetime | float | None) -> dt.datetime | None:
    """Stored times as aware UTC datetimes: SQLite hands back naive UTC, leases are epoch seconds."""
    if value is None:
        return None
    if isinstance(value, (int, float)):
        return dt.datetime.fromtimestamp(float(value), tz=dt.timezone.utc)
    return value.replace(tzinfo=dt.timezone.utc) if value.tzinfo is None else value.astimezone(dt.timezone.utc)

"""Helpers shared by the routers: documented error responses, 404/422 helpers, keyset cursors."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import HTTPException, Path, Query

from ..schemas import Error

# Documented on every router so the OpenAPI spec names every status the service can answer with.
READ_RESPONSES = {
    404: {"model": Error, "description": "no such run, minimum, saddle or path"},
    409: {"model": Error, "description": "the run's stored system cannot be rebuilt by this version"},
    503: {"model": Error, "description": "the database is busy or unreachable; retry"},
}

ObjectId = Annotated[int, Path(ge=1, le=2**62, description="id")]
Limit = Annotated[int, Query(ge=1, le=1000, description="rows per page (1-1000)")]
# A cursor is "<energy>:<id>" (energy as Python's float repr); sort=id reads only the id. The pattern is exact,
# so a request the schema admits is one the service accepts.
CURSOR_PATTERN = r"^-?(inf|(0|[1-9][0-9]{0,17})(\.[0-9]{1,20})?([eE][-+]?[0-9]{1,3})?):[0-9]{1,18}$"
After = Annotated[str | None, Query(pattern=CURSOR_PATTERN, description="cursor: `next_after` of the previous page")]
EnergyBound = Annotated[float | None, Query(allow_inf_nan=False, description="energy bound (finite)")]
SortKey = Literal["energy", "id"]


def bad_param(where: str, name: str, message: str) -> HTTPException:
    """A 422 in FastAPI's own validation-error shape, so clients parse one format."""
    return HTTPException(status_code=422, detail=[{"loc": [where, name], "msg": message, "type": "value_error"}])


def empty_energy_range(emin: float | None, emax: float | None) -> bool:
    """emin > emax selects nothing (an empty range, not an error)."""
    return emin is not None and emax is not None and emin > emax


def encode_cursor(energy: float, ident: int) -> str:
    # repr of a float round-trips exactly, so the next page starts precisely after this row
    return f"{energy!r}:{ident}"


def decode_cursor(after: str | None) -> tuple[float, int] | None:
    """``after`` as (energy, id). The query pattern admits only well-formed cursors; the check here is the
    same rule for callers that bypass the route."""
    if after is None:
        return None
    head, sep, tail = after.rpartition(":")
    try:
        if not sep:
            raise ValueError
        energy, ident = float(head), int(tail)
    except ValueError:
        raise bad_param("query", "after", f"after must be a cursor <energy>:<id> as returned in next_after, got {after!r}") from None
    return energy, ident

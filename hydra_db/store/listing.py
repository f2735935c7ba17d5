"""Listings of minima and saddles with a filter, a sort and a limit (``hydra-db minima|saddles`` and
``hydra_db.open(url).minima(...)``), in the manner of ``ase db``.

The filter is a tiny grammar, parsed here and turned into SQLAlchemy expressions with bound parameters; its
text never reaches SQL::

    where   := clause (("," | "and") clause)*
    clause  := column op number
    op      := "<" | "<=" | ">" | ">=" | "=" | "!="

``column`` must be one of the kind's listed columns (:data:`LISTED_COLUMNS`); a saddle's ``barrier`` is its
lowest barrier over the minima it joins (NULL until it is linked to one).
"""

from __future__ import annotations

import math
import operator
import re
from dataclasses import dataclass
from typing import Any, Callable

from sqlalchemy import func, select

from ..errors import HydraInputError
from .models import Edge, Minimum, Saddle

KINDS = ("minima", "saddles")
OPERATORS: dict[str, Callable[[Any, Any], Any]] = {
    "<=": operator.le, ">=": operator.ge, "!=": operator.ne, "<": operator.lt, ">": operator.gt, "=": operator.eq,
}
# Each kind's columns that a filter or a sort may name: column name -> SQL expression. Order = table order.
_MINIMUM_COLUMNS = ("id", "energy", "depth", "n_negative", "n_zero", "n_rattlers", "grad_max", "found_by_saddle_id")
_SADDLE_COLUMNS = ("id", "energy", "barrier", "n_negative", "n_zero", "n_rattlers", "grad_max", "found_from_minimum_id")
LISTED_COLUMNS: dict[str, tuple[str, ...]] = {"minima": _MINIMUM_COLUMNS, "saddles": _SADDLE_COLUMNS}

_CLAUSE = re.compile(r"^\s*([A-Za-z_][A-Za-z_0-9]*)\s*(<=|>=|!=|=|<|>)\s*(\S+)\s*$")
_SEPARATOR = re.compile(r"\s*,\s*|\s+and\s+", re.IGNORECASE)


@dataclass(frozen=True)
class Condition:
    """One parsed clause ``column op value``."""

    column: str
    op: str
    value: float


def check_kind(kind: str) -> None:
    if kind not in KINDS:
        raise HydraInputError(f"kind must be one of {', '.join(KINDS)}; got {kind!r}")


def _check_column(kind: str, column: str, what: str) -> None:
    if column not in LISTED_COLUMNS[kind]:
        raise HydraInputError(f"{what}: unknown column {column!r} for {kind}; allowed: {', '.join(LISTED_COLUMNS[kind])}")


def parse_where(text: str | None, kind: str) -> list[Condition]:
    """The conditions of a ``--where`` expression such as ``"energy<0.4, depth<=2"`` (None or blank: none)."""
    check_kind(kind)
    if text is not None and not isinstance(text, str):
        raise HydraInputError(f"--where must be a string such as 'energy<0.4', got {text!r}")
    if text is None or not text.strip():
        return []
    conditions = []
    for clause in _SEPARATOR.split(text.strip()):
        match = _CLAUSE.match(clause)
        if not match:
            raise HydraInputError(
                f"--where: cannot read {clause!r} in {text!r}; write COLUMN OP NUMBER clauses joined by ',' or 'and', "
                f"OP one of {' '.join(sorted(OPERATORS, key=len))}, e.g. 'energy<0.4, depth<=2'")
        column, op, raw = match.groups()
        _check_column(kind, column, "--where")
        try:
            value = float(raw)
        except ValueError:
            raise HydraInputError(f"--where: {clause!r} compares {column} with {raw!r}, which is not a number") from None
        if not math.isfinite(value):
            raise HydraInputError(f"--where: {clause!r} compares {column} with {raw!r}; the number must be finite")
        conditions.append(Condition(column, op, value))
    return conditions


def parse_sort(text: str | None, kind: str) -> tuple[str, bool]:
    """``(column, descending)`` from ``"energy"`` or ``"-energy"`` (descending, as in ``ase db``); None: id."""
    check_kind(kind)
    if text is None:
        return "id", False
    if not isinstance(text, str) or not text.strip():
        raise HydraInputError(f"--sort must name a column, optionally with a leading '-', got {text!r}")
    text = text.strip()
    descending = text.startswith("-")
    column = text[1:] if descending else text
    _check_column(kind, column, "--sort")
    return column, descending


def check_limit(limit: int | None) -> None:
    """``limit``: an integer >= 1, or None for every row."""
    if limit is not None and (isinstance(limit, bool) or not isinstance(limit, int) or limit < 1):
        raise HydraInputError(f"limit must be an integer >= 1 or None (every row), got {limit!r}")


def check_listing(kind: str, where: str | None, sort: str | None, limit: int | None) -> tuple[list[Condition], tuple[str, bool]]:
    """Every listing argument checked (before any database is opened): the parsed filter and sort."""
    conditions, order = parse_where(where, kind), parse_sort(sort, kind)
    check_limit(limit)
    return conditions, order


def _columns(kind: str) -> dict[str, Any]:
    if kind == "minima":
        return {name: getattr(Minimum, name) for name in _MINIMUM_COLUMNS}
    lowest_barrier = (select(func.min(Edge.barrier)).where(Edge.saddle_id == Saddle.id)
                      .correlate(Saddle).scalar_subquery().label("barrier"))
    return {name: (lowest_barrier if name == "barrier" else getattr(Saddle, name)) for name in _SADDLE_COLUMNS}


def listing_statement(kind: str, run_id: int, where: list[Condition], sort: tuple[str, bool], limit: int | None,
                      with_coords: bool):
    """SELECT of the listed columns (plus ``coords``, ``n_particles``, ``dim`` when ``with_coords``) of one
    run's minima or saddles; ties in the sort column are broken by id, NULLs sort last."""
    model = Minimum if kind == "minima" else Saddle
    cols = _columns(kind)
    extra = [model.coords, model.n_particles, model.dim] if with_coords else []
    stmt = select(*cols.values(), *extra).where(model.run_id == run_id)
    for cond in where:
        stmt = stmt.where(OPERATORS[cond.op](cols[cond.column], cond.value))
    column, descending = sort
    key = cols[column]
    stmt = stmt.order_by(key.is_(None), key.desc() if descending else key.asc(), model.id)
    return stmt.limit(limit) if limit is not None else stmt


def count_statement(kind: str, run_id: int, where: list[Condition]):
    """How many rows :func:`listing_statement` would return without its limit."""
    inner = listing_statement(kind, run_id, where, ("id", False), None, False).order_by(None).subquery()
    return select(func.count()).select_from(inner)


def list_states(db, kind: str, run_id: int, where: str | None = None, sort: str | None = None,
                limit: int | None = None, with_coords: bool = False) -> tuple[list[dict[str, Any]], int]:
    """``(rows, total)``: the listed columns of one run's minima or saddles matching ``where``, sorted and
    limited, in one short read transaction; ``total`` counts every matching row. ``coords`` (when asked) are
    raw float64 bytes with ``n_particles`` and ``dim``."""
    conditions, order = check_listing(kind, where, sort, limit)

    def read(session):
        rows = [dict(r._mapping) for r in session.execute(listing_statement(kind, run_id, conditions, order, limit,
                                                                            with_coords))]
        total = int(session.execute(count_statement(kind, run_id, conditions)).scalar())
        return rows, total

    return db.read(read)

"""Runs: creation (with the first minimum), selection, the same-system/same-params check, stop rules."""

from __future__ import annotations

import json
from typing import Any

from sqlalchemy import select, text
from sqlalchemy.orm import Session

from .. import __version__
from ..errors import HydraInputError
from .dedup import StateRecord, insert_unique_minimum
from ..vocabulary import ExploreOrder, RunState
from .models import Run

KEEP = object()  # "leave this stop rule as stored" (resume without the flag)


def _normal(value: Any) -> Any:
    """JSON round trip, so stored and fresh dicts compare equal (tuples -> lists, numpy -> float)."""
    return json.loads(json.dumps(value, default=float))


def select_run(session: Session, run_id: int | None = None) -> Run | None:
    """The run ``run_id``; without an id the database's only run (None if it has none)."""
    if run_id is not None:
        run = session.get(Run, int(run_id))
        if run is None:
            ids = session.execute(select(Run.id).order_by(Run.id).limit(20)).scalars().all()
            raise HydraInputError(f"--run: no run {run_id} in this database (runs: {ids or 'none'})")
        return run
    ids = session.execute(select(Run.id).order_by(Run.id).limit(21)).scalars().all()
    if not ids:
        return None
    if len(ids) > 1:
        shown = ", ".join(map(str, ids[:20])) + (", ..." if len(ids) > 20 else "")
        raise HydraInputError(f"--run: the database holds several runs ({shown}); choose one with --run ID")
    return session.get(Run, ids[0])


def check_compatible(run: Run, system, params, seed: int | None = None) -> None:
    """Refuse to continue ``run`` with another system, other HSM parameters or another seed."""
    spec = _normal(system.spec())
    if spec != run.system_spec:
        keys = sorted(k for k in set(spec) | set(run.system_spec) if spec.get(k) != run.system_spec.get(k))
        raise HydraInputError(
            f"--system: run {run.id} explores system {run.system_name!r}; the given system differs in {keys}. "
            "Nothing was written. Use the same system, or a new --db / a new run"
        )
    given = _normal(params.to_dict())
    # a run stored before a parameter existed ran with its default: compare with the stored values read back
    stored = _normal(type(params).from_dict(run.params).to_dict())
    if given != stored:
        diff = {k: (stored.get(k), given.get(k)) for k in sorted(set(given) | set(stored))
                if given.get(k) != stored.get(k)}
        shown = ", ".join(f"{k}: stored {a!r}, given {b!r}" for k, (a, b) in diff.items())
        raise HydraInputError(f"HSM parameters differ from run {run.id} ({shown}). Nothing was written")
    if seed is not None and int(seed) != run.seed:
        raise HydraInputError(f"--seed: run {run.id} was started with seed {run.seed}, got {seed}. Nothing was written")


def validate_stop_rules(order: Any = KEEP, max_minima: Any = KEEP, max_energy: Any = KEEP, max_depth: Any = KEEP) -> None:
    if order is not KEEP and order not in tuple(ExploreOrder):
        raise HydraInputError(f"--order must be one of {', '.join(ExploreOrder)}; got {order!r}")
    for name, value in (("max_minima", max_minima), ("max_depth", max_depth)):
        if value is not KEEP and value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 0):
            raise HydraInputError(f"--{name.replace('_', '-')} must be an integer >= 0, got {value!r}")
    if max_energy is not KEEP and max_energy is not None:
        try:
            ok = float(max_energy) == float(max_energy) and abs(float(max_energy)) != float("inf")
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise HydraInputError(f"--max-energy must be a finite number, got {max_energy!r}")


def create_run(session: Session, *, system, params, seed: int, first: StateRecord, energy_window_min: float,
               energy_window_sad: float, order: str = ExploreOrder.BFS, max_minima: int | None = None,
               max_energy: float | None = None, max_depth: int | None = None, max_attempts: int = 3) -> int:
    """Insert a run and its first minimum (depth 0); returns the run id. Call inside ``Database.write``."""
    validate_stop_rules(order, max_minima, max_energy, max_depth)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise HydraInputError(f"--seed must be an integer >= 0, got {seed!r}")
    if isinstance(max_attempts, bool) or not isinstance(max_attempts, int) or max_attempts < 1:
        raise HydraInputError(f"max_attempts must be an integer >= 1, got {max_attempts!r}")
    run = Run(system_name=system.name, system_spec=_normal(system.spec()), params=_normal(params.to_dict()),
              method=params.method, seed=seed, code_version=__version__, state=RunState.RUNNING, explore_order=order,
              max_minima=max_minima, max_energy=None if max_energy is None else float(max_energy), max_depth=max_depth,
              energy_window_min=float(energy_window_min), energy_window_sad=float(energy_window_sad), n_opened=0,
              max_attempts=max_attempts)
    session.add(run)
    session.flush()
    insert_unique_minimum(session, run, system.potential, first, depth=0, tol=params.tol_min)
    return run.id


def lock_run_creation(session: Session) -> None:
    """PostgreSQL: serialize run creation across processes (SQLite: BEGIN IMMEDIATE already does)."""
    if session.get_bind().dialect.name == "postgresql":
        session.execute(text("SELECT pg_advisory_xact_lock(7263002)"))


def update_stop_rules(session: Session, run_id: int, *, order: Any = KEEP, max_minima: Any = KEEP,
                      max_energy: Any = KEEP, max_depth: Any = KEEP, state: str | None = None) -> Run:
    """Change stop rules of a run (on resume); KEEP leaves a rule as stored, None removes the limit."""
    validate_stop_rules(order, max_minima, max_energy, max_depth)
    run = session.get(Run, run_id)
    for name, value in (("explore_order", order), ("max_minima", max_minima), ("max_energy", max_energy),
                        ("max_depth", max_depth)):
        if value is not KEEP and getattr(run, name) != value:
            setattr(run, name, value)
    if state is not None and run.state != state:
        run.state = state
    return run

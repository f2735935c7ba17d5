"""State-changing endpoints. Mounted only when the service has a token; every one needs the bearer token.

Each action is one short write transaction through the store (``Database.write``: BEGIN IMMEDIATE on
SQLite, retried on lock/serialization errors), the same path the CLI and the workers take.
"""

from __future__ import annotations

from fastapi import APIRouter, Depends, HTTPException, Request

from hydra_db.params import HSMParams
from hydra_db.store import queue as store_queue
from hydra_db.store import runs as store_runs
from hydra_db.store.dedup import energy_window
from hydra_db.store.models import Minimum, Run

from .. import queries
from ..deps import RunId, require_token
from ..schemas import ActionResult, Error, RunCreate, RunOut
from .common import ObjectId

router = APIRouter(
    tags=["actions"], dependencies=[Depends(require_token)],
    responses={401: {"model": Error, "description": "no bearer token"}, 403: {"model": Error, "description": "wrong token"},
               404: {"model": Error, "description": "no such run or minimum"},
               409: {"model": Error, "description": "the run is done / the minimum is already explored"},
               422: {"description": "invalid system, options or HSM parameters (the message names them)"},
               503: {"model": Error, "description": "the database is busy; retry"}},
)


@router.post("/runs", response_model=RunOut, status_code=201)
def create_run(request: Request, body: RunCreate) -> RunOut:
    """Create a run: descend the system's start to its first minimum and queue that minimum's strings.
    Workers (`hydra-db worker --db URL --run ID`, or `hydra-db explore`) then do the work."""
    from hydra_db.explore import first_minimum
    from hydra_db.systems import get_system

    system = get_system(body.system, **body.system_options)
    params = HSMParams.from_dict(body.parameters)
    first = first_minimum(system, params)  # numerical work before any transaction
    w_min = energy_window(system.potential, first.coords, first.energy, params.tol_min)
    w_sad = energy_window(system.potential, first.coords, first.energy, params.tol_sad)

    def create(session):
        store_runs.lock_run_creation(session)
        run_id = store_runs.create_run(session, system=system, params=params, seed=body.seed, first=first,
                                       energy_window_min=w_min, energy_window_sad=w_sad, order=body.order,
                                       max_minima=body.max_minima, max_energy=body.max_energy, max_depth=body.max_depth)
        store_queue.open_next_minimum(session, run_id)
        return queries.run_out(session.get(Run, run_id))

    return request.app.state.db.write(create)


def _load_run(session, run_id: int) -> Run:
    run = session.get(Run, run_id)
    if run is None:
        raise HTTPException(status_code=404, detail=f"run {run_id} not found")
    return run


def _set_state(request: Request, run_id: int, state: str, allowed_from: tuple[str, ...]) -> ActionResult:
    def change(session):
        run = _load_run(session, run_id)
        if run.state == state:
            return ActionResult(run_id=run.id, state=run.state, detail=f"run {run.id} was already {state}")
        if run.state not in allowed_from:
            raise HTTPException(status_code=409, detail=f"run {run.id} is {run.state}; cannot set it {state}")
        store_runs.update_stop_rules(session, run.id, state=state)
        return ActionResult(run_id=run.id, state=state, detail=f"run {run.id} is now {state}")

    result = request.app.state.db.write(change)
    request.app.state.status.invalidate(run_id)
    return result


@router.post("/runs/{run}/pause", response_model=ActionResult)
def pause_run(request: Request, run: RunId) -> ActionResult:
    """Workers stop claiming new tasks of this run (tasks already running finish)."""
    return _set_state(request, run, "paused", ("running",))


@router.post("/runs/{run}/resume", response_model=ActionResult)
def resume_run(request: Request, run: RunId) -> ActionResult:
    return _set_state(request, run, "running", ("paused",))


@router.post("/runs/{run}/minima/{minimum}/enqueue", response_model=ActionResult)
def enqueue_minimum(request: Request, run: RunId, minimum: ObjectId) -> ActionResult:
    """Explore this minimum next: enqueue its climb tasks now, whatever the run's order (stop rules aside)."""

    def enqueue(session):
        _load_run(session, run)
        # the run's lock first, as a worker opening a minimum takes it: a worker that opened this minimum
        # meanwhile has committed, and the minimum is read after it (else both open it: n_opened counted twice)
        r = store_queue.lock_run(session, run)
        m = session.get(Minimum, minimum, populate_existing=True)
        if m is None or m.run_id != r.id:
            raise HTTPException(status_code=404, detail=f"minimum {minimum} not found in run {r.id}")
        if r.state == "done":
            raise HTTPException(status_code=409, detail=f"run {r.id} is done; resume it first")
        if m.explore_state != "new":
            raise HTTPException(status_code=409, detail=f"minimum {m.id} is already {m.explore_state}")
        # what queue.open_next_minimum does, for a chosen minimum instead of the next one
        n_strings = store_queue.open_minimum(session, r, m.id, m.content_key)
        return ActionResult(run_id=r.id, state=r.state, detail=f"minimum {m.id}: {n_strings} climb tasks enqueued")

    result = request.app.state.db.write(enqueue)
    request.app.state.status.invalidate(run)
    return result

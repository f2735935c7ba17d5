"""Writing a finished task's results: engine-independent records, applied inside the completion transaction.

The worker converts engine results into :class:`ClimbRecord` / :class:`DescentRecord` and prepares the new
state's columns (``dedup.prepare_state``: wrapping, rattlers, contact hash) *before* it opens the transaction;
:func:`complete_climb` / :func:`complete_descend` then fence the task (exactly one row, else ``LeaseLost``
rolls everything back), dedup-insert the new state, insert the edge and its path with ``ON CONFLICT DO
NOTHING``, enqueue follow-up work and record the string attempt, all in one transaction.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from sqlalchemy.orm import Session

from .arrays import to_bytes
from .dedup import PreparedState, StateRecord, insert_unique_minimum, insert_unique_saddle
from .models import Minimum, Run, Saddle
from .queue import ClaimedTask, enqueue_descend, fence_done, mark_minimum_climb_finished
from .statements import stmts


@dataclass(frozen=True)
class RunInfo:
    """The constant part of a run that completions need (read once per worker, not per task)."""

    id: int
    seed: int
    energy_window_min: float
    energy_window_sad: float
    max_attempts: int

    @classmethod
    def of(cls, run: Run) -> "RunInfo":
        return cls(run.id, run.seed, run.energy_window_min, run.energy_window_sad, run.max_attempts)


@dataclass
class ClimbRecord:
    """One string's result. ``saddle`` is set only for a converged, index-1 verified, linked saddle;
    ``known_saddle_id`` when the climb stopped early, heading into that stored saddle (a duplicate);
    otherwise ``outcome`` says why not (one of models.ATTEMPT_OUTCOMES)."""

    outcome: str
    status: str = ""
    message: str = ""
    saddle: StateRecord | PreparedState | None = None
    path_images: np.ndarray | None = None  # (m, ndof), from the minimum to the saddle
    path_energies: np.ndarray | None = None
    n_cuts: int = 0
    steps: int = 0
    grad_calls: int = 0
    wall_s: float = 0.0
    known_saddle_id: int | None = None


@dataclass
class DescentRecord:
    """A descent from a saddle away from its origin minimum. ``minimum`` is None when it failed."""

    status: str = ""
    message: str = ""
    minimum: StateRecord | PreparedState | None = None
    path_images: np.ndarray | None = None  # (m, ndof), from the saddle down to the minimum
    path_energies: np.ndarray | None = None


def path_columns(potential, images: np.ndarray | None, energies: np.ndarray | None, reverse: bool = False):
    """(images bytes, energies bytes, n_images) with wrapped images, optionally reversed; None if no path."""
    if images is None:
        return None
    imgs = np.asarray(images, dtype=np.float64)
    e = np.asarray(energies, dtype=np.float64)
    if reverse:
        imgs, e = imgs[::-1], e[::-1]
    if imgs.size:
        imgs = np.array([potential.wrap(x) for x in imgs])
    return to_bytes(imgs), to_bytes(e), int(imgs.shape[0])


def _link(session: Session, run_id: int, minimum_id: int, saddle_id: int, barrier: float, half: str, path) -> bool:
    """Edge minimum--saddle plus its path (minimum first); both ignored if the edge exists."""
    sql, conn = stmts(session), session.connection()
    key = {"run_id": run_id, "minimum_id": minimum_id, "saddle_id": saddle_id}
    inserted = conn.execute(sql.insert_edge, {**key, "barrier": float(barrier)}).first() is not None
    if inserted and path is not None:
        images, energies, n = path
        conn.execute(sql.insert_path, {**key, "half": half, "images": images, "energies": energies, "n_images": n})
    return inserted


def _run_info(session: Session, run_id: int, run: RunInfo | None) -> RunInfo:
    return run if run is not None else RunInfo.of(session.get(Run, run_id))


def _energy(session: Session, model, row_id: int) -> float:
    sql = stmts(session)
    stmt = sql.minimum_energy if model is Minimum else sql.saddle_energy
    return float(session.connection().execute(stmt, {"id": row_id}).scalar_one())


def complete_climb(session: Session, potential, task: ClaimedTask, rec: ClimbRecord, *, worker_id: str | None,
                   tol_sad: float, run: RunInfo | None = None, minimum_energy: float | None = None,
                   path=None) -> tuple[str, int | None]:
    """Commit one climb task's result: returns ``(outcome, saddle_id)``. ``run``, ``minimum_energy`` and
    ``path`` (from :func:`path_columns`) may be given to save work inside the transaction."""
    fence_done(session, task)
    run = _run_info(session, task.run_id, run)
    if minimum_energy is None:
        minimum_energy = _energy(session, Minimum, task.minimum_id)
    outcome, saddle_id = rec.outcome, None
    if rec.saddle is not None:
        saddle = rec.saddle
        saddle_id, is_new = insert_unique_saddle(session, run, potential, saddle,
                                                 found_from_minimum_id=task.minimum_id, tol=tol_sad)
        outcome = "new_saddle" if is_new else "duplicate"
        saddle_energy = saddle.energy if is_new else _energy(session, Saddle, saddle_id)
        if path is None:
            path = path_columns(potential, rec.path_images, rec.path_energies)
        _link(session, run.id, task.minimum_id, saddle_id, saddle_energy - minimum_energy, "climb", path)
        if is_new:
            enqueue_descend(session, run, saddle_id, task.minimum_id)
    elif rec.known_saddle_id is not None:  # its edge to this minimum is stored already
        outcome, saddle_id = "duplicate", int(rec.known_saddle_id)
    session.connection().execute(stmts(session).insert_attempt, dict(
        run_id=run.id, minimum_id=task.minimum_id, string_index=task.string_index, seed=task.seed, outcome=outcome,
        saddle_id=saddle_id, status=str(rec.status)[:64], message=str(rec.message)[:2000], n_cuts=int(rec.n_cuts),
        steps=int(rec.steps), grad_calls=int(rec.grad_calls), wall_s=float(rec.wall_s), worker_id=worker_id))
    mark_minimum_climb_finished(session, task.minimum_id)
    return outcome, saddle_id


def complete_descend(session: Session, potential, task: ClaimedTask, rec: DescentRecord, *, tol_min: float,
                     run: RunInfo | None = None, path=None) -> tuple[int | None, bool]:
    """Commit one descent: returns ``(minimum_id, is_new)`` (``(None, False)`` when the descent failed)."""
    fence_done(session, task)
    run = _run_info(session, task.run_id, run)
    sql, conn = stmts(session), session.connection()
    if rec.minimum is None:
        conn.execute(sql.saddle_descended, {"b_id": task.saddle_id, "b_state": "failed", "b_minimum_id": None})
        return None, False
    origin_depth = conn.execute(sql.minimum_depth, {"id": task.minimum_id}).scalar_one()
    saddle_energy = _energy(session, Saddle, task.saddle_id)
    mid, is_new = insert_unique_minimum(session, run, potential, rec.minimum, depth=origin_depth + 1,
                                        found_by_saddle_id=task.saddle_id, tol=tol_min)
    minimum_energy = rec.minimum.energy if is_new else _energy(session, Minimum, mid)
    if path is None:
        path = path_columns(potential, rec.path_images, rec.path_energies, reverse=True)
    _link(session, run.id, mid, task.saddle_id, saddle_energy - minimum_energy, "descent", path)
    conn.execute(sql.saddle_descended, {"b_id": task.saddle_id, "b_state": "done", "b_minimum_id": mid})
    return mid, is_new

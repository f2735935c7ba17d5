"""Writing a finished task's results: engine-independent records, applied inside the completion transaction.

The worker converts engine results into :class:`ClimbRecord` / :class:`DescentRecord` *before* it opens the
transaction; :func:`complete_climb` / :func:`complete_descend` then fence the task (exactly one row, else
``LeaseLost`` rolls everything back), dedup-insert the new state, insert the edge and its path with
``ON CONFLICT DO NOTHING``, enqueue follow-up work and record the string attempt, all in one transaction.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from sqlalchemy.orm import Session

from .arrays import to_bytes
from .dedup import StateRecord, insert_unique_minimum, insert_unique_saddle
from .models import Edge, Minimum, Path, Run, Saddle, StringAttempt
from .queue import ClaimedTask, enqueue_descend, fence_done, insert_ignore, mark_minimum_climb_finished


@dataclass
class ClimbRecord:
    """One string's result. ``saddle`` is set only for a converged, index-1 verified, linked saddle;
    otherwise ``outcome`` says why not (one of models.ATTEMPT_OUTCOMES)."""

    outcome: str
    status: str = ""
    message: str = ""
    saddle: StateRecord | None = None
    path_images: np.ndarray | None = None  # (m, ndof), from the minimum to the saddle
    path_energies: np.ndarray | None = None
    n_cuts: int = 0
    steps: int = 0
    grad_calls: int = 0
    wall_s: float = 0.0


@dataclass
class DescentRecord:
    """A descent from a saddle away from its origin minimum. ``minimum`` is None when it failed."""

    status: str = ""
    message: str = ""
    minimum: StateRecord | None = None
    path_images: np.ndarray | None = None  # (m, ndof), from the saddle down to the minimum
    path_energies: np.ndarray | None = None


def _link(session: Session, run_id: int, potential, minimum_id: int, saddle_id: int, barrier: float, half: str,
          images: np.ndarray | None, energies: np.ndarray | None) -> bool:
    """Edge minimum--saddle plus its path (minimum first); both ignored if the edge exists."""
    inserted = insert_ignore(session, Edge, dict(run_id=run_id, minimum_id=minimum_id, saddle_id=saddle_id,
                                                 barrier=float(barrier)), ["saddle_id", "minimum_id"])
    if inserted and images is not None:
        imgs = np.asarray(images, dtype=np.float64)
        imgs = np.array([potential.wrap(x) for x in imgs]) if imgs.size else imgs
        insert_ignore(session, Path, dict(run_id=run_id, minimum_id=minimum_id, saddle_id=saddle_id, half=half,
                                          images=to_bytes(imgs), energies=to_bytes(energies),
                                          n_images=int(imgs.shape[0])), ["saddle_id", "minimum_id"])
    return inserted


def complete_climb(session: Session, potential, task: ClaimedTask, rec: ClimbRecord, *, worker_id: str | None,
                   tol_sad: float) -> tuple[str, int | None]:
    """Commit one climb task's result: returns ``(outcome, saddle_id)``."""
    fence_done(session, task)
    run = session.get(Run, task.run_id)
    minimum = session.get(Minimum, task.minimum_id)
    outcome, saddle_id = rec.outcome, None
    if rec.saddle is not None:
        saddle_id, is_new = insert_unique_saddle(session, run, potential, rec.saddle,
                                                 found_from_minimum_id=minimum.id, tol=tol_sad)
        outcome = "new_saddle" if is_new else "duplicate"
        saddle_energy = rec.saddle.energy if is_new else session.get(Saddle, saddle_id).energy
        _link(session, run.id, potential, minimum.id, saddle_id, saddle_energy - minimum.energy, "climb",
              rec.path_images, rec.path_energies)
        if is_new:
            enqueue_descend(session, run, saddle_id, minimum.id)
    session.add(StringAttempt(run_id=run.id, minimum_id=minimum.id, string_index=task.string_index, seed=task.seed,
                              outcome=outcome, saddle_id=saddle_id, status=str(rec.status)[:64],
                              message=str(rec.message)[:2000], n_cuts=int(rec.n_cuts), steps=int(rec.steps),
                              grad_calls=int(rec.grad_calls), wall_s=float(rec.wall_s), worker_id=worker_id))
    session.flush()
    mark_minimum_climb_finished(session, minimum.id)
    return outcome, saddle_id


def complete_descend(session: Session, potential, task: ClaimedTask, rec: DescentRecord, *,
                     tol_min: float) -> tuple[int | None, bool]:
    """Commit one descent: returns ``(minimum_id, is_new)`` (``(None, False)`` when the descent failed)."""
    fence_done(session, task)
    run = session.get(Run, task.run_id)
    saddle = session.get(Saddle, task.saddle_id)
    origin = session.get(Minimum, task.minimum_id)
    if rec.minimum is None:
        saddle.descent_state = "failed"
        return None, False
    mid, is_new = insert_unique_minimum(session, run, potential, rec.minimum, depth=origin.depth + 1,
                                        found_by_saddle_id=saddle.id, tol=tol_min)
    minimum_energy = rec.minimum.energy if is_new else session.get(Minimum, mid).energy
    images = None if rec.path_images is None else np.asarray(rec.path_images)[::-1]
    energies = None if rec.path_energies is None else np.asarray(rec.path_energies)[::-1]
    _link(session, run.id, potential, mid, saddle.id, saddle.energy - minimum_energy, "descent", images, energies)
    saddle.descent_state = "done"
    saddle.descent_minimum_id = mid
    return mid, is_new

"""Writing a finished task's results: engine-independent records, applied inside the completion transaction.

The worker converts engine results into :class:`ClimbRecord` / :class:`DescentRecord` and prepares the new
state's columns (``dedup.prepare_state``: wrapping, rattlers, contact hash) *before* it opens the transaction;
:func:`complete_tasks` then commits a batch of them in one transaction: it fences each task (a task whose
lease was lost writes nothing), dedup-inserts the new states, inserts edges and paths with ``ON CONFLICT DO
NOTHING``, enqueues follow-up work and records the string attempts. :func:`complete_climb` and
:func:`complete_descend` commit a single task and raise ``LeaseLost`` when its fence fails.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from sqlalchemy.orm import Session

from .arrays import to_bytes
from .dedup import PreparedState, StateRecord, minimum_values, prepare_state, saddle_values, store_unique
from .models import Minimum, Run, Saddle
from .queue import (ClaimedTask, LeaseLost, descend_task_row, done_by_claim, fence_done_many, mark_climbs_finished,
                    release_tasks)
from .statements import one_round_trip, stmts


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


@dataclass
class Finished:
    """A computed task waiting for its commit. ``path`` (from :func:`path_columns`, minimum first for a climb,
    saddle first for a descent) and the record's state (``dedup.prepare_state``) are best prepared before the
    transaction opens. ``minimum_energy`` (climb: its start minimum) and ``saddle_energy`` (descent: its
    saddle) are read at claim time; None reads them in the transaction. ``same_as``: this climb stopped
    early into the saddle found by item ``same_as`` of the same batch (not stored yet when it stopped).
    ``origin_depth`` (descent: depth of the minimum it started from) is read at claim time too; a depth lowered
    meanwhile (a shorter path found) is not seen, as depths are not propagated to descendants anyway."""

    task: ClaimedTask
    record: ClimbRecord | DescentRecord
    path: tuple | None = None
    minimum_energy: float | None = None
    saddle_energy: float | None = None
    same_as: int | None = None
    origin_depth: int | None = None


@dataclass
class Completed:
    """What committing one task did. ``committed`` is False when its lease was lost (nothing was written).
    Climb: ``outcome`` (models.ATTEMPT_OUTCOMES) and ``state_id`` the saddle; descent: ``state_id`` the
    minimum (None when the descent failed). ``is_new``: that state was stored by this task. ``released``: not
    committed but put back to the queue (a climb whose ``same_as`` item lost its lease). ``already_done``:
    committed by an earlier attempt whose acknowledgement was lost (nothing written again; ``outcome`` and
    ``state_id`` unknown)."""

    task: ClaimedTask
    committed: bool
    released: bool = False
    already_done: bool = False
    outcome: str | None = None
    state_id: int | None = None
    is_new: bool = False


def _column_by_id(session: Session, stmt, ids) -> dict[int, float]:
    """``{id: value}`` from a prebuilt (id, value) statement over ``ids``; no query when there are none."""
    ids = sorted(set(ids))
    return dict(session.connection().execute(stmt, {"ids": ids}).all()) if ids else {}


def complete_tasks(session: Session, potential, items: list[Finished], *, worker_id: str | None, run: RunInfo,
                   tol_min: float | None = None, tol_sad: float | None = None) -> list[Completed]:
    """Commit a batch of finished tasks in the caller's (one) write transaction, in order.

    Each task is fenced (its lease token must still hold, else nothing of it is written). Then the batch's new
    states are dedup-inserted, each kind in one pass (``dedup.store_unique``: one candidate query per state,
    one insert for all new ones; on PostgreSQL under the bin locks of all the batch's states, taken first in
    one ascending pass), and the rows that follow from them -- edges, paths,
    descent tasks, string attempts, climb counters, saddle descent states -- are collected and
    written at the end, one multi-row statement per table. ``tol_sad`` is needed for climbs, ``tol_min`` for
    descents."""
    from .dedup import energy_bin_keys, lock_keys

    sql, conn = stmts(session), session.connection()
    fenced = fence_done_many(session, [it.task for it in items if it.same_as is None])
    # a climb that stopped into the saddle of an earlier item is written only if that item is; otherwise it goes
    # back to the queue (its lease still holds), to be recomputed
    dependent = [it for it in items if it.same_as is not None]
    if dependent:
        fenced |= fence_done_many(session, [it.task for it in dependent if items[it.same_as].task.id in fenced])
    # a task the fence missed may have been committed by an earlier attempt of this very completion (its
    # acknowledgement lost in an outage): done under our token, it is written no second time
    missed = [it.task for it in items if it.task.id not in fenced]
    already = done_by_claim(session, missed) if missed else set()
    released = release_tasks(session, [it.task for it in dependent if it.task.id not in fenced]) if dependent else set()
    live = [it.task.id in fenced for it in items]
    out = [Completed(task=it.task, committed=ok or it.task.id in already, released=it.task.id in released,
                     already_done=it.task.id in already) for it, ok in zip(items, live)]
    todo = [(i, it) for i, it in enumerate(items) if live[i]]
    climbs = [(i, it) for i, it in todo if it.task.kind == "climb"]
    descents = [(i, it) for i, it in todo if it.task.kind == "descend"]
    if climbs and tol_sad is None or descents and tol_min is None:
        raise ValueError("complete_tasks: tol_sad is needed for climbs and tol_min for descents")
    # the batch's new states (prepared already when the worker computed them), each kind in batch order
    with_saddle = [(i, it) for i, it in climbs if it.record.saddle is not None]
    with_minimum = [(i, it) for i, it in descents if it.record.minimum is not None]
    for _, it in with_saddle:
        it.record.saddle = prepare_state(potential, it.record.saddle)
    for _, it in with_minimum:
        it.record.minimum = prepare_state(potential, it.record.minimum)
    lock_keys(session, [key for _, it in with_saddle
                        for key in energy_bin_keys(run.id, "saddle", it.record.saddle.energy, run.energy_window_sad)]
              + [key for _, it in with_minimum
                 for key in energy_bin_keys(run.id, "minimum", it.record.minimum.energy, run.energy_window_min)])
    minimum_energy = _column_by_id(session, sql.minimum_energies,
                                   [it.task.minimum_id for _, it in climbs if it.minimum_energy is None])
    saddle_energy = _column_by_id(session, sql.saddle_energies,
                                  [it.task.saddle_id for _, it in descents if it.saddle_energy is None])
    depths = _column_by_id(session, sql.minimum_depths,
                           [it.task.minimum_id for _, it in with_minimum if it.origin_depth is None])
    edges, paths, new_tasks, attempts, descended, lowered = [], [], [], [], [], []
    finished_climbs: dict[int, int] = {}
    saddles = dict(zip([i for i, _ in with_saddle], store_unique(
        session, Saddle, run.id, potential, [it.record.saddle for _, it in with_saddle], tol=tol_sad,
        window=run.energy_window_sad, values=[saddle_values(run.id, it.task.minimum_id) for _, it in with_saddle])))
    depth = {i: 1 + int(it.origin_depth if it.origin_depth is not None else depths[it.task.minimum_id])
             for i, it in with_minimum}
    minima = dict(zip([i for i, _ in with_minimum], store_unique(
        session, Minimum, run.id, potential, [it.record.minimum for _, it in with_minimum], tol=tol_min,
        window=run.energy_window_min,
        values=[minimum_values(run.id, depth[i], it.task.saddle_id) for i, it in with_minimum])))

    def link(minimum_id, saddle_id, barrier, half, path):
        key = {"run_id": run.id, "minimum_id": minimum_id, "saddle_id": saddle_id}
        edges.append({**key, "barrier": float(barrier)})
        if path is not None:
            images, energies, n = path
            paths.append({**key, "half": half, "images": images, "energies": energies, "n_images": n})

    for i, it in todo:
        task, rec, c = it.task, it.record, out[i]
        if task.kind == "climb":
            e_min = it.minimum_energy if it.minimum_energy is not None else minimum_energy[task.minimum_id]
            outcome, saddle_id = rec.outcome, None
            if i in saddles:
                saddle_id, c.is_new, e_sad = saddles[i]
                outcome = "new_saddle" if c.is_new else "duplicate"
                path = it.path if it.path is not None else path_columns(potential, rec.path_images, rec.path_energies)
                link(task.minimum_id, saddle_id, e_sad - e_min, "climb", path)
                if c.is_new:
                    new_tasks.append(descend_task_row(run, saddle_id, task.minimum_id))
            elif it.same_as is not None:  # its edge is written by the earlier item
                outcome, saddle_id = "duplicate", out[it.same_as].state_id
            elif rec.known_saddle_id is not None:  # its edge to this minimum is stored already
                outcome, saddle_id = "duplicate", int(rec.known_saddle_id)
            c.outcome, c.state_id = outcome, saddle_id
            attempts.append(dict(
                run_id=run.id, minimum_id=task.minimum_id, string_index=task.string_index, seed=task.seed,
                outcome=outcome, saddle_id=saddle_id, status=str(rec.status)[:64], message=str(rec.message)[:2000],
                n_cuts=int(rec.n_cuts), steps=int(rec.steps), grad_calls=int(rec.grad_calls), wall_s=float(rec.wall_s),
                worker_id=worker_id))
            finished_climbs[task.minimum_id] = finished_climbs.get(task.minimum_id, 0) + 1
        elif i not in minima:
            descended.append({"b_id": task.saddle_id, "b_state": "failed", "b_minimum_id": None})
        else:
            e_sad = it.saddle_energy if it.saddle_energy is not None else saddle_energy[task.saddle_id]
            mid, c.is_new, e_min = minima[i]
            if not c.is_new:  # reached along a shorter path: its depth is lowered
                lowered.append({"b_id": mid, "b_depth": depth[i]})
            path = it.path if it.path is not None else path_columns(potential, rec.path_images, rec.path_energies,
                                                                    reverse=True)
            link(mid, task.saddle_id, e_sad - e_min, "descent", path)
            descended.append({"b_id": task.saddle_id, "b_state": "done", "b_minimum_id": mid})
            c.state_id = mid
    with one_round_trip(conn):  # independent writes: one round trip on PostgreSQL
        for stmt, rows in ((sql.insert_edge, edges), (sql.insert_path, paths), (sql.insert_task, new_tasks),
                           (sql.insert_attempt, attempts), (sql.saddle_descended, descended),
                           (sql.lower_depth, lowered)):
            if rows:
                conn.execute(stmt, rows)
        mark_climbs_finished(session, finished_climbs)
    return out


def complete_climb(session: Session, potential, task: ClaimedTask, rec: ClimbRecord, *, worker_id: str | None,
                   tol_sad: float, run: RunInfo | None = None, minimum_energy: float | None = None,
                   path=None) -> tuple[str, int | None]:
    """Commit one climb task's result (:func:`complete_tasks`): returns ``(outcome, saddle_id)``; raises
    :class:`LeaseLost` when the lease no longer holds."""
    c = _complete_one(session, potential, Finished(task, rec, path, minimum_energy=minimum_energy),
                      worker_id=worker_id, run=run, tol_sad=tol_sad)
    return c.outcome, c.state_id


def complete_descend(session: Session, potential, task: ClaimedTask, rec: DescentRecord, *, tol_min: float,
                     run: RunInfo | None = None, path=None) -> tuple[int | None, bool]:
    """Commit one descent: returns ``(minimum_id, is_new)`` (``(None, False)`` when the descent failed)."""
    c = _complete_one(session, potential, Finished(task, rec, path), worker_id=None, run=run, tol_min=tol_min)
    return c.state_id, c.is_new


def _complete_one(session: Session, potential, item: Finished, *, run: RunInfo | None, **kwargs) -> Completed:
    run = run if run is not None else RunInfo.of(session.get(Run, item.task.run_id))
    c = complete_tasks(session, potential, [item], run=run, **kwargs)[0]
    if not c.committed:
        raise LeaseLost(f"task {item.task.id}: lease token {item.task.lease_token} no longer holds; result abandoned")
    return c

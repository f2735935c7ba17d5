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
from ..identity import strict_identity
from .dedup import (PreparedState, StateRecord, candidates_of, minimum_values, prepare_state, run_is_strict,
                    saddle_values, store_unique)
from .models import Minimum, Run, Saddle
from .queue import (ClaimedTask, LeaseLost, descend_task_row, done_by_claim, fenced_ids, mark_climbs_finished,
                    send_fence_done, unfence)
from .statements import one_round_trip, send, stmts, write_many


@dataclass(frozen=True)
class RunInfo:
    """The constant part of a run that completions need (read once per worker, not per task)."""

    id: int
    seed: int
    energy_window_min: float
    energy_window_sad: float
    max_attempts: int
    method: str | None = None  # which identity rule (identity.strict_identity); None: read from runs when needed

    @classmethod
    def of(cls, run: Run) -> "RunInfo":
        return cls(run.id, run.seed, run.energy_window_min, run.energy_window_sad, run.max_attempts, run.method)


@dataclass
class ClimbRecord:
    """One string's result. ``saddle`` is set only for a converged, index-1 verified, linked saddle;
    ``known_saddle_id`` when the climb stopped early, heading into that stored saddle (a duplicate);
    otherwise ``outcome`` says why not (one of vocabulary.AttemptOutcome)."""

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
    Climb: ``outcome`` (vocabulary.AttemptOutcome) and ``state_id`` the saddle; descent: ``state_id`` the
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

    Three steps, two round trips on PostgreSQL. :func:`_fence`: each task is fenced (its lease token must
    still hold, else nothing of it is written) while, in the same pipeline, the bin locks of all the batch's
    states are taken (one ascending pass), their dedup candidates read (one statement per kind) and ids for
    them taken. :func:`_dedup`: the fenced tasks' new states are dedup-inserted (``dedup.store_unique``, one
    insert per kind). :func:`_rows`: the rows that follow from them -- edges, paths, descent tasks, string
    attempts, climb counters, saddle descent states -- one multi-row statement per table, sent with the
    inserts in one pipeline. ``tol_sad`` is needed for climbs, ``tol_min`` for descents."""
    kinds = {it.task.kind for it in items}
    if "climb" in kinds and tol_sad is None or "descend" in kinds and tol_min is None:
        raise ValueError("complete_tasks: tol_sad is needed for climbs and tol_min for descents")
    # the batch's new states (prepared already when the worker computed them), each kind in batch order
    for it in items:
        if it.task.kind == "climb" and it.record.saddle is not None:
            it.record.saddle = prepare_state(potential, it.record.saddle)
        elif it.task.kind == "descend" and it.record.minimum is not None:
            it.record.minimum = prepare_state(potential, it.record.minimum)
    out, candidates = _fence(session, potential, items, run, tol_min, tol_sad)
    live = [(i, it) for i, it in enumerate(items) if out[i].committed and not out[i].already_done]
    # what the inserts and rows need from the database, read before their pipeline (usually nothing: the
    # worker read it at claim time; RunInfo carries the run's method)
    strict = strict_identity(run.method) if run.method is not None else run_is_strict(session, run.id)
    known = _known_columns(session, live)
    with one_round_trip(session.connection()):
        saddles, minima, depth = _dedup(session, potential, live, run, tol_min, tol_sad, candidates, strict, known)
        _rows(session, potential, live, out, saddles, minima, depth, known, worker_id, run)
    return out


def _new_state(item: Finished) -> PreparedState | None:
    """The state a finished task stores: a climb's saddle, a descent's minimum (None: it found none)."""
    return item.record.saddle if item.task.kind == "climb" else item.record.minimum


def _fence(session: Session, potential, items: list[Finished], run: RunInfo, tol_min, tol_sad):
    """Fence the batch: ``(Completed per item, {kind: (candidates, ids)})``, the candidates and ids (None
    on SQLite) for the states of that kind's live items. Sent in one pipeline (PostgreSQL): BEGIN, the
    fence of every task, the bin locks of every state, each kind's candidate lookup (which therefore runs
    under the locks) and its ids. A task the fence missed writes nothing; a climb that stopped into the
    saddle of an earlier item (``same_as``) is written only if that item is, otherwise it goes back to the
    queue (its lease still holds), to be recomputed; a task the fence missed that an earlier attempt of
    this very completion committed (its acknowledgement lost in an outage) is done under our token, and is
    written no second time."""
    from . import dedup  # (module attribute lookups: the race test disables the locks by patching them)

    conn = session.connection()
    kinds = (("saddle", "climb", Saddle, run.energy_window_sad, tol_sad),
             ("minimum", "descend", Minimum, run.energy_window_min, tol_min))
    states = {kind: [(i, _new_state(it)) for i, it in enumerate(items)
                     if it.task.kind == task_kind and _new_state(it) is not None]
              for kind, task_kind, *_ in kinds}
    allocate = conn.dialect.name == "postgresql"
    lookups, allocated = {}, {}
    with one_round_trip(conn):
        fence = send_fence_done(session, [it.task for it in items])
        locks = dedup.lock_keys(session, [key for kind, _, _, window, _ in kinds for _, st in states[kind]
                                          for key in dedup.energy_bin_keys(run.id, kind, st.energy, window)])
        for kind, _, model, window, tol in kinds:
            group = [(st.coords, st.energy, st.rattlers) for _, st in states[kind]]
            lookups[kind] = dedup.read_candidates(session, model, run.id, potential, group, window, tol)
            if allocate and group:
                allocated[kind] = send(conn, f"allocate_{model.__tablename__}", {"n": len(group)})
    fenced = fenced_ids(fence)
    locks.rows()
    orphans = [it.task for it in items if it.same_as is not None and it.task.id in fenced
               and items[it.same_as].task.id not in fenced]
    released = unfence(session, orphans) if orphans else set()
    fenced -= {t.id for t in orphans}
    missed = [it.task for it in items if it.task.id not in fenced and it.task.id not in released]
    already = done_by_claim(session, missed) if missed else set()
    out = [Completed(task=it.task, committed=it.task.id in fenced or it.task.id in already,
                     released=it.task.id in released, already_done=it.task.id in already) for it in items]
    live = {i for i, it in enumerate(items) if it.task.id in fenced}
    candidates = {}
    for kind, group in states.items():
        keep = [k for k, (i, _) in enumerate(group) if i in live]
        ids = sorted(int(r[0]) for r in allocated[kind].rows()) if kind in allocated else None
        candidates[kind] = (candidates_of(lookups[kind], keep), ids)
    return out, candidates


def _known_columns(session: Session, live: list[tuple[int, Finished]]) -> dict:
    """What the claim did not read already (``Finished.minimum_energy`` etc. None): ``{"depth": ...,
    "minimum_energy": ..., "saddle_energy": ...}``, each ``{id: value}``."""
    sql = stmts(session)
    descents = [it for _, it in live if it.task.kind == "descend" and it.record.minimum is not None]
    return {"depth": _column_by_id(session, sql.minimum_depths,
                                   [it.task.minimum_id for it in descents if it.origin_depth is None]),
            "minimum_energy": _column_by_id(session, sql.minimum_energies,
                                            [it.task.minimum_id for _, it in live
                                             if it.task.kind == "climb" and it.minimum_energy is None]),
            "saddle_energy": _column_by_id(session, sql.saddle_energies,
                                           [it.task.saddle_id for it in descents if it.saddle_energy is None])}


def _dedup(session: Session, potential, live: list[tuple[int, Finished]], run: RunInfo, tol_min, tol_sad,
           candidates: dict, strict: bool, known: dict) -> tuple[dict, dict, dict]:
    """Dedup-insert the live items' new states: ``(saddles, minima, depth)``, the first two ``{item index: (id,
    is_new, energy)}`` (dedup.store_unique), ``depth`` the new minima's depth by item index."""
    with_saddle = [(i, it) for i, it in live if it.task.kind == "climb" and it.record.saddle is not None]
    with_minimum = [(i, it) for i, it in live if it.task.kind == "descend" and it.record.minimum is not None]
    (saddle_candidates, saddle_ids), (minimum_candidates, minimum_ids) = candidates["saddle"], candidates["minimum"]
    saddles = dict(zip([i for i, _ in with_saddle], store_unique(
        session, Saddle, run.id, potential, [it.record.saddle for _, it in with_saddle], tol=tol_sad,
        window=run.energy_window_sad, values=[saddle_values(run.id, it.task.minimum_id) for _, it in with_saddle],
        strict=strict, candidates=saddle_candidates, ids=saddle_ids)))
    depth = {i: 1 + int(it.origin_depth if it.origin_depth is not None else known["depth"][it.task.minimum_id])
             for i, it in with_minimum}
    minima = dict(zip([i for i, _ in with_minimum], store_unique(
        session, Minimum, run.id, potential, [it.record.minimum for _, it in with_minimum], tol=tol_min,
        window=run.energy_window_min, values=[minimum_values(run.id, depth[i], it.task.saddle_id)
                                              for i, it in with_minimum],
        strict=strict, candidates=minimum_candidates, ids=minimum_ids)))
    return saddles, minima, depth


def _rows(session: Session, potential, live: list[tuple[int, Finished]], out: list[Completed], saddles: dict,
          minima: dict, depth: dict, known: dict, worker_id: str | None, run: RunInfo) -> None:
    """Write the rows that follow from the live items and their stored states, one multi-row statement per
    table (none reads anything back, so all may ride one pipeline); fills in ``out``'s outcomes and state
    ids."""
    sql, conn = stmts(session), session.connection()
    minimum_energy, saddle_energy = known["minimum_energy"], known["saddle_energy"]
    edges, paths, new_tasks, attempts, descended, lowered = [], [], [], [], [], []
    finished_climbs: dict[int, int] = {}

    def link(minimum_id, saddle_id, barrier, half, path):
        key = {"run_id": run.id, "minimum_id": minimum_id, "saddle_id": saddle_id}
        edges.append({**key, "barrier": float(barrier)})
        if path is not None:
            images, energies, n = path
            paths.append({**key, "half": half, "images": images, "energies": energies, "n_images": n})

    for i, it in live:
        task, rec, c = it.task, it.record, out[i]
        if task.kind == "climb":
            outcome, saddle_id = rec.outcome, None
            if i in saddles:
                e_min = it.minimum_energy if it.minimum_energy is not None else minimum_energy[task.minimum_id]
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
    for name, rows in (("insert_edge", edges), ("insert_path", paths), ("insert_task", new_tasks),
                       ("insert_attempt", attempts), ("saddle_descended", descended)):
        write_many(conn, name, rows)
    if lowered:  # (rare; a minimum may appear twice, each row lowers its depth further)
        conn.execute(sql.lower_depth, lowered)
    mark_climbs_finished(session, finished_climbs)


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

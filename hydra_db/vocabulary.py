"""Every closed vocabulary hydra-db computes with or stores, as string Enums, in one place.

The engine's result statuses (:class:`Status`, re-exported by ``hydra_db.engine``) and the values of the
database columns that hold a closed vocabulary. The schema (``store/models.py``) builds a CHECK constraint from
each stored Enum (:data:`STORED_VOCABULARIES`), so the database refuses any other value; changing a stored
Enum is therefore a schema change and ships as a migration (tests/integration/test_vocabulary.py holds the
Enums, the models' CHECK lists and a migrated database together).

The members are :class:`enum.StrEnum`: each equals its string (``TaskState.TODO == "todo"``) and formats as
it, so they bind as plain strings in SQL and JSON. This module imports nothing but :mod:`enum`: the store and
the CLI import it without paying for the engine's numerical imports.
"""

from __future__ import annotations

from enum import StrEnum


class Status(StrEnum):
    """Status of an engine result (``hydra_db.engine.results``); ``Status.ALL`` lists them all."""

    CONVERGED = "converged"  # the stopping rule was met and every check passed
    NOT_CONVERGED = "not_converged"  # n_step_max reached (or refinement did not reach refine_tol)
    INDEX_NOT_ONE = "index_not_one"  # the stopping point's free-DOF Hessian does not have exactly one negative mode
    NOT_MINIMUM = "not_minimum"  # a descent ended at a point with a negative Hessian mode
    RUNAWAY = "runaway"  # NaN/inf coordinates or energy, or the energy passed E_min + energy_cap
    LEFT_BASIN = "left_basin"  # the refined saddle is not near the string's climbing image
    COLLAPSED = "collapsed"  # the string shrank to (almost) zero length
    NOT_LINKED = "not_linked"  # descending from the saddle towards the origin does not return to x_min
    UNJAMMED = "unjammed"  # zero energy with zero modes: a flat region, no isolated minimum
    # the climb was stopped early: it was heading into a saddle the caller already knows (``known_saddles``)
    KNOWN_SADDLE = "known_saddle"
    # paper: the string stopped moving where |grad V| is still far above the method's accuracy (tol_diff too loose)
    NOT_STATIONARY = "not_stationary"
    # the Hessian has more (near-)zero modes than the removed rattler DOF and rigid translations explain: the
    # point is not an isolated critical point (a flat direction), so its index is not defined
    ZERO_MODES = "zero_modes"


# Every status, in declaration order (an Enum cannot hold a tuple of its own members as a member).
Status.ALL = tuple(Status)


# -- stored vocabularies: one CHECK constraint each (store/models.py) --------------------------------------
class RunState(StrEnum):
    """``runs.state``: ``paused`` hands out no tasks (``hydra-db serve``'s pause endpoint)."""

    RUNNING = "running"
    PAUSED = "paused"
    DONE = "done"


class ExploreOrder(StrEnum):
    """``runs.explore_order``: which minimum is opened next, the shallowest (bfs) or the lowest (energy)."""

    BFS = "bfs"
    ENERGY = "energy"


class MinimumState(StrEnum):
    """``minima.explore_state``: ``new`` when found, ``exploring`` once its climb tasks are enqueued,
    ``explored`` when all of them are done or failed."""

    NEW = "new"
    EXPLORING = "exploring"
    EXPLORED = "explored"


class DescentState(StrEnum):
    """``saddles.descent_state``: whether the descent away from the saddle's origin minimum has run."""

    PENDING = "pending"
    DONE = "done"
    FAILED = "failed"


class TaskKind(StrEnum):
    """``tasks.kind``."""

    CLIMB = "climb"
    DESCEND = "descend"


class TaskState(StrEnum):
    """``tasks.state``: ``failed`` after ``max_attempts`` attempts that raised or lost their lease."""

    TODO = "todo"
    RUNNING = "running"
    DONE = "done"
    FAILED = "failed"


class PathHalf(StrEnum):
    """``paths.half``: which task stored the MEP half (every half runs from the minimum to the saddle)."""

    CLIMB = "climb"
    DESCENT = "descent"


class WorkerState(StrEnum):
    """``workers.state``: ``dead`` when ``explore`` found the worker's process gone (its leases expired at
    once, store.queue.expire_dead_local_workers)."""

    RUNNING = "running"
    STOPPED = "stopped"
    DEAD = "dead"


class AttemptOutcome(StrEnum):
    """``string_attempts.outcome``: what one launched string gave. A climb that did not converge keeps the
    engine's status as its outcome (:data:`CLIMB_OUTCOMES`); a converged one is a new saddle or a duplicate
    once the store has checked uniqueness."""

    NEW_SADDLE = "new_saddle"
    DUPLICATE = "duplicate"
    NOT_CONVERGED = Status.NOT_CONVERGED.value
    INDEX_NOT_ONE = Status.INDEX_NOT_ONE.value
    RUNAWAY = Status.RUNAWAY.value
    NOT_LINKED = Status.NOT_LINKED.value
    LEFT_BASIN = Status.LEFT_BASIN.value
    COLLAPSED = Status.COLLAPSED.value
    UNJAMMED = Status.UNJAMMED.value  # the start is an unjammed packing: no basin to climb out of
    NOT_STATIONARY = Status.NOT_STATIONARY.value  # paper: the string stopped short of a stationary point
    ZERO_MODES = Status.ZERO_MODES.value  # the stopping point has unexplained zero modes
    TASK_FAILED = "task_failed"  # the task raised max_attempts times (the error is in tasks.last_error)


# Engine status of a climb -> its stored outcome, for every status but converged (which becomes new_saddle or
# duplicate once the store has checked uniqueness).
CLIMB_OUTCOMES: dict[Status, AttemptOutcome] = {
    **{s: AttemptOutcome(s) for s in Status if s in {o.value for o in AttemptOutcome}},  # stored as themselves
    Status.NOT_MINIMUM: AttemptOutcome.INDEX_NOT_ONE,  # (a descent's status; a stopping point of index 0)
    Status.KNOWN_SADDLE: AttemptOutcome.DUPLICATE,  # stopped early into a stored saddle (ClimbRecord.known_saddle_id)
}

# (table, column) -> the Enum of the values the column may hold; the schema checks each of them.
STORED_VOCABULARIES: dict[tuple[str, str], type[StrEnum]] = {
    ("runs", "state"): RunState,
    ("runs", "explore_order"): ExploreOrder,
    ("minima", "explore_state"): MinimumState,
    ("saddles", "descent_state"): DescentState,
    ("paths", "half"): PathHalf,
    ("string_attempts", "outcome"): AttemptOutcome,
    ("tasks", "kind"): TaskKind,
    ("tasks", "state"): TaskState,
    ("workers", "state"): WorkerState,
}

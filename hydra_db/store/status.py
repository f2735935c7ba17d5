"""The status of a run: one schema (:class:`StatusOut`) and one function (:func:`status`), served by the
service's ``/runs/{run}/status`` and printed by ``hydra-db status --json`` alike.

Every query is bounded: counts run on covering indexes, recent-activity figures look at the newest rows by
primary key only (at most ``RECENT_ROWS_CAP`` per table), and everything is read in the caller's one short
read transaction.
"""

from __future__ import annotations

import datetime as dt
import math
from collections import defaultdict
from typing import Annotated, Any, Optional

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from ..errors import HydraInputError
from ..vocabulary import AttemptOutcome
from .db import db_now
from .models import Edge, Minimum, Run, Saddle, StringAttempt, Task, Worker

# Recent-activity figures read at most this many newest rows per table; above it the rates are lower bounds.
RECENT_ROWS_CAP = 5_000
SADDLE_OUTCOMES = (AttemptOutcome.NEW_SADDLE, AttemptOutcome.DUPLICATE)
WINDOW_MIN = 15  # minutes of throughput history (the service's status_window_min default)
WORKER_STALE_S = 120.0  # a running worker silent for longer is not alive (the workers' default lease)


def _finite_or_none(value: Any) -> Any:
    if isinstance(value, (int, float)) and not isinstance(value, bool) and not math.isfinite(value):
        return None
    return value


# A float that is null when the stored value is not finite (JSON has neither NaN nor inf).
Finite = Annotated[Optional[float], BeforeValidator(_finite_or_none)]


class Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class MinimaCounts(Model):
    total: int
    unexplored: int = Field(description="found, climbs not yet enqueued (state new)")
    in_progress: int = Field(description="climbs enqueued, not all finished (state exploring)")
    explored: int


class WorkerOut(Model):
    id: str
    name: str = Field(description="host:pid")
    state: str
    alive: bool = Field(description="running and its last heartbeat is within the lease window")
    last_heartbeat: dt.datetime
    tasks_done: int


class ThroughputBin(Model):
    minute: dt.datetime = Field(description="start of the minute (UTC)")
    minima: int
    saddles: int
    strings: int


class Throughput(Model):
    window_min: int
    minutes: list[ThroughputBin]
    minima_per_min: float
    saddles_per_min: float
    strings_per_min: float
    capped: bool = Field(description="true when more rows arrived in the window than the service counts; rates are lower bounds")


class StringStats(Model):
    total: int
    outcomes: dict[str, int]
    saddle_rate: float = Field(description="share of strings that reached a verified saddle (new or duplicate)")
    new_saddle_rate: float
    mean_wall_s: Finite
    mean_grad_calls: Finite


class StatusOut(Model):
    run_id: int
    state: str
    minima: MinimaCounts
    saddles: int
    edges: int = Field(description="minimum-saddle links")
    connections: int = Field(description="saddles whose two descents reached two distinct minima")
    tasks: dict[str, int] = Field(description="tasks by state (todo, running, done, failed)")
    tasks_by_kind: dict[str, dict[str, int]]
    workers: list[WorkerOut]
    workers_alive: int
    throughput: Throughput
    strings: StringStats
    lowest_energy: Finite = Field(description="energy of the lowest stored minimum (null before the first)")
    generated_at: dt.datetime = Field(description="database clock when the counts were read")
    age_s: float = Field(0.0, description="seconds since the counts were read (the service refreshes them in the background)")
    compute_ms: float = Field(0.0, description="how long reading the counts took")


def utc(value: dt.datetime | float | None) -> dt.datetime | None:
    """Stored times as aware UTC datetimes: SQLite hands back naive UTC, leases are epoch seconds."""
    if value is None:
        return None
    if isinstance(value, (int, float)):
        return dt.datetime.fromtimestamp(float(value), tz=dt.timezone.utc)
    return value.replace(tzinfo=dt.timezone.utc) if value.tzinfo is None else value.astimezone(dt.timezone.utc)


def _minute_expr(session: Session, column):
    """created_at truncated to the minute as 'YYYY-MM-DD HH:MM' (UTC) on either backend."""
    if session.get_bind().dialect.name == "sqlite":
        return func.substr(column, 1, 16)  # SQLite stores CURRENT_TIMESTAMP as 'YYYY-MM-DD HH:MM:SS'
    return func.to_char(func.date_trunc("minute", func.timezone("UTC", column)), "YYYY-MM-DD HH24:MI")


def _per_minute(session: Session, model, run_id: int, since_utc: dt.datetime) -> tuple[dict[str, int], bool]:
    """Rows of ``model`` created per minute since ``since_utc``, counted in SQL over the newest
    RECENT_ROWS_CAP rows by id (an index walk, not a table scan); the flag says the cap was reached."""
    recent = (select(model.created_at.label("t")).where(model.run_id == run_id).order_by(model.id.desc())
              .limit(RECENT_ROWS_CAP).subquery())
    since = since_utc.replace(tzinfo=None) if session.get_bind().dialect.name == "sqlite" else since_utc
    minute = _minute_expr(session, recent.c.t)
    rows = session.execute(select(minute, func.count()).where(recent.c.t >= since).group_by(minute)).all()
    counts = {str(m): int(n) for m, n in rows}
    return counts, sum(counts.values()) >= RECENT_ROWS_CAP


def status(session: Session, run: Run, *, window_min: int, worker_stale_s: float) -> StatusOut:
    """Counts of one run: minima by explore state, saddles, edges and connections, tasks by state and kind,
    workers (alive: running and heard from within ``worker_stale_s``), strings by outcome with rates and recent
    cost, the lowest energy, and the throughput of the last ``window_min`` minutes."""
    rid = run.id
    now = db_now(session)
    now_utc = utc(now)

    by_state = dict(session.execute(select(Minimum.explore_state, func.count()).where(Minimum.run_id == rid)
                                    .group_by(Minimum.explore_state)).all())
    minima = MinimaCounts(total=sum(by_state.values()), unexplored=by_state.get("new", 0),
                                  in_progress=by_state.get("exploring", 0), explored=by_state.get("explored", 0))
    n_saddles = session.execute(select(func.count()).select_from(Saddle).where(Saddle.run_id == rid)).scalar_one()
    n_edges = session.execute(select(func.count()).select_from(Edge).where(Edge.run_id == rid)).scalar_one()
    # A saddle links two distinct minima once its second edge exists; every saddle stores the edge to the
    # minimum it was found from, so the second edges are the edges beyond one per saddle that has any.
    n_with_edge = session.execute(select(func.count(func.distinct(Edge.saddle_id))).where(Edge.run_id == rid)).scalar_one()

    tasks = {s: 0 for s in ("todo", "running", "done", "failed")}
    tasks.update(dict(session.execute(select(Task.state, func.count()).where(Task.run_id == rid).group_by(Task.state)).all()))
    by_kind: dict[str, dict[str, int]] = defaultdict(dict)
    for kind, state, n in session.execute(select(Task.kind, Task.state, func.count())
                                          .where(Task.run_id == rid, Task.state.in_(("todo", "running")))
                                          .group_by(Task.kind, Task.state)):
        by_kind[kind][state] = n

    workers = []
    for w in session.execute(select(Worker).where(Worker.run_id == rid).order_by(Worker.last_heartbeat.desc()).limit(200)).scalars():
        alive = w.state == "running" and now - w.last_heartbeat <= worker_stale_s
        workers.append(WorkerOut(id=w.id, name=f"{w.host}:{w.pid}", state=w.state, alive=alive,
                                         last_heartbeat=utc(w.last_heartbeat), tasks_done=w.tasks_done))

    outcomes = dict(session.execute(select(StringAttempt.outcome, func.count()).where(StringAttempt.run_id == rid)
                                    .group_by(StringAttempt.outcome)).all())
    n_strings = sum(outcomes.values())
    recent_cost = session.execute(
        select(func.avg(StringAttempt.wall_s), func.avg(StringAttempt.grad_calls)).where(
            StringAttempt.id.in_(select(StringAttempt.id).where(StringAttempt.run_id == rid)
                                 .order_by(StringAttempt.id.desc()).limit(1000)))).one()
    strings = StringStats(
        total=n_strings, outcomes=outcomes,
        saddle_rate=sum(outcomes.get(o, 0) for o in SADDLE_OUTCOMES) / n_strings if n_strings else 0.0,
        new_saddle_rate=outcomes.get("new_saddle", 0) / n_strings if n_strings else 0.0,
        mean_wall_s=recent_cost[0], mean_grad_calls=recent_cost[1],
    )

    return StatusOut(
        run_id=rid, state=run.state, minima=minima, saddles=n_saddles, edges=n_edges,
        connections=max(0, n_edges - n_with_edge), tasks=tasks, tasks_by_kind=dict(by_kind), workers=workers,
        workers_alive=sum(w.alive for w in workers), throughput=throughput(session, rid, now_utc, window_min),
        strings=strings, generated_at=now_utc,
        lowest_energy=session.execute(select(func.min(Minimum.energy)).where(Minimum.run_id == rid)).scalar(),
    )


def throughput(session: Session, run_id: int, now_utc: dt.datetime, window_min: int) -> Throughput:
    start = (now_utc - dt.timedelta(minutes=window_min - 1)).replace(second=0, microsecond=0)
    minutes = [start + dt.timedelta(minutes=k) for k in range(window_min)]
    keys = [m.strftime("%Y-%m-%d %H:%M") for m in minutes]
    series, capped = {}, False
    for name, model in (("minima", Minimum), ("saddles", Saddle), ("strings", StringAttempt)):
        counts, hit_cap = _per_minute(session, model, run_id, start)
        capped |= hit_cap
        series[name] = [counts.get(k, 0) for k in keys]
    bins = [ThroughputBin(minute=m, minima=series["minima"][k], saddles=series["saddles"][k],
                                  strings=series["strings"][k]) for k, m in enumerate(minutes)]
    # rates over the completed minutes plus the running one, weighted by the time actually covered
    covered = max(1e-9, (now_utc - start).total_seconds() / 60)
    return Throughput(window_min=window_min, minutes=bins, capped=capped,
                              minima_per_min=sum(series["minima"]) / covered,
                              saddles_per_min=sum(series["saddles"]) / covered,
                              strings_per_min=sum(series["strings"]) / covered)


def run_status(db, run_id: int, *, window_min: int = WINDOW_MIN, worker_stale_s: float = WORKER_STALE_S) -> StatusOut:
    """:func:`status` of run ``run_id`` in one read transaction of ``db`` (raises HydraInputError for an
    unknown run)."""

    def read(session: Session) -> StatusOut:
        run = session.get(Run, run_id)
        if run is None:
            raise HydraInputError(f"--run: no run {run_id} in this database")
        return status(session, run, window_min=window_min, worker_stale_s=worker_stale_s)

    return db.read(read)

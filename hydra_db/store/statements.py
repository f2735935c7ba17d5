"""Prebuilt SQL for the hot path (claim, heartbeat, completion, dedup lookup), one set per dialect.

Building a SQLAlchemy statement costs 100-200 us of Python, executing a prebuilt one with bound parameters
about 30 us; a task's claim and completion run about a dozen statements, so building them once keeps the
database share of a worker's time small (benchmarks/bench_store.py). The statements are immutable values,
memoized per dialect name; they hold no connection or configuration.
"""

from __future__ import annotations

import functools
from types import SimpleNamespace

from sqlalchemy import Float, bindparam, case, insert, literal_column, select, update
from sqlalchemy.dialects import postgresql as pg_dialect
from sqlalchemy.dialects import sqlite as sqlite_dialect
from sqlalchemy.orm import Session

from .models import Edge, Minimum, Path, Run, Saddle, StringAttempt, Task, Worker

T, M, S = Task.__table__, Minimum.__table__, Saddle.__table__
E, P, A, W = Edge.__table__, Path.__table__, StringAttempt.__table__, Worker.__table__


def db_now_column(dialect: str):
    """The database clock as a SQL expression (float epoch seconds)."""
    if dialect == "sqlite":
        return literal_column("((julianday('now') - 2440587.5) * 86400.0)", Float)
    return literal_column("extract(epoch from clock_timestamp())::float8", Float)


def _insert_ignore(dialect: str, table, conflict: list[str]):
    ins = (pg_dialect.insert if dialect == "postgresql" else sqlite_dialect.insert)(table)
    # RETURNING rather than rowcount: with implicit RETURNING the driver's rowcount is not reliable
    return ins.on_conflict_do_nothing(index_elements=conflict).returning(table.c.id)


@functools.lru_cache(maxsize=4)
def build(dialect: str) -> SimpleNamespace:
    now = db_now_column(dialect)
    fenced = (T.c.id == bindparam("task_id"), T.c.state == "running", T.c.lease_token == bindparam("token"))
    # (bind parameters of UPDATE statements may not share a column's name, hence the b_ prefixes)
    todo = (select(T.c.id).where(T.c.run_id == bindparam("b_run_id"), T.c.state == "todo")
            .order_by(T.c.priority, T.c.id).limit(1))
    if dialect == "postgresql":
        todo = todo.with_for_update(skip_locked=True)
    ns = SimpleNamespace()
    ns.now = now
    ns.claim = (
        update(T).where(T.c.id == todo.scalar_subquery())
        .values(state="running", attempts=T.c.attempts + 1, lease_token=T.c.lease_token + 1,
                lease_expires_at=now + bindparam("lease_s", type_=Float), worker_id=bindparam("worker_id"))
        .returning(T.c.id, T.c.run_id, T.c.kind, T.c.lease_token, T.c.minimum_id, T.c.saddle_id, T.c.string_index,
                   T.c.seed, T.c.attempts)
    )
    ns.expired = select(T.c.id).where(T.c.run_id == bindparam("run_id"), T.c.state == "running",
                                      T.c.lease_expires_at < now)
    ns.heartbeat = update(T).where(*fenced).values(lease_expires_at=now + bindparam("lease_s", type_=Float))
    ns.fence_done = update(T).where(*fenced).values(state="done", finished_at=now, lease_expires_at=None)
    ns.worker_beat = (update(W).where(W.c.id == bindparam("worker_id"))
                      .values(last_heartbeat=now, tasks_done=W.c.tasks_done + bindparam("done_delta")))
    ns.climb_finished = (update(M).where(M.c.id == bindparam("minimum_id"))
                         .values(climbs_left=M.c.climbs_left - 1,
                                 explore_state=case((M.c.climbs_left <= 1, "explored"), else_=M.c.explore_state)))
    ns.run_state = select(Run.__table__.c.state).where(Run.__table__.c.id == bindparam("id"))
    ns.minimum_input = select(M.c.coords, M.c.energy).where(M.c.id == bindparam("id"))
    ns.saddle_input = select(S.c.coords, S.c.unstable_mode).where(S.c.id == bindparam("id"))
    # the saddles already linked to a minimum (either half of their MEP ends there): a climb from it that heads
    # into one of them stops early (engine.climb's known_saddles); ix_edges_minimum serves it
    ns.known_saddles = (select(S.c.id, S.c.coords, S.c.energy, S.c.rattlers, S.c.n_particles)
                        .join(E, E.c.saddle_id == S.c.id)
                        .where(E.c.minimum_id == bindparam("id")).order_by(S.c.id))
    ns.minimum_energy = select(M.c.energy).where(M.c.id == bindparam("id"))
    ns.minimum_depth = select(M.c.depth).where(M.c.id == bindparam("id"))
    ns.saddle_energy = select(S.c.energy).where(S.c.id == bindparam("id"))
    ns.lower_depth = (update(M).where(M.c.id == bindparam("b_id"), M.c.depth > bindparam("b_depth"))
                      .values(depth=bindparam("b_depth")))
    ns.saddle_descended = update(S).where(S.c.id == bindparam("b_id")).values(
        descent_state=bindparam("b_state"), descent_minimum_id=bindparam("b_minimum_id"))
    ns.candidates = {}
    ns.insert_state = {}
    for table in (M, S):
        ns.candidates[table.name] = select(table.c.id, table.c.coords, table.c.rattlers).where(
            table.c.run_id == bindparam("run_id"), table.c.energy >= bindparam("lo"), table.c.energy <= bindparam("hi"))
        ns.insert_state[table.name] = insert(table).returning(table.c.id)
    # the same candidate queries compiled to DB-API SQL (text, parameter order) for SQLite: read through the raw
    # cursor a row costs half of what a SQLAlchemy result row does (thousands of rows per lookup at 10^5 states)
    ns.candidates_sqlite = {}
    if dialect == "sqlite":
        for name, stmt in ns.candidates.items():
            compiled = stmt.compile(dialect=sqlite_dialect.dialect())
            ns.candidates_sqlite[name] = (compiled.string, tuple(compiled.positiontup))
    ns.insert_edge = _insert_ignore(dialect, E, ["saddle_id", "minimum_id"])
    ns.insert_path = _insert_ignore(dialect, P, ["saddle_id", "minimum_id"])
    ns.insert_task = _insert_ignore(dialect, T, ["run_id", "task_key"])
    ns.insert_attempt = insert(A)
    return ns


def stmts(session: Session) -> SimpleNamespace:
    return build(session.get_bind().dialect.name)

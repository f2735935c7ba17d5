"""Prebuilt SQL for the hot path (claim, heartbeat, completion, dedup lookup), one set per dialect.

Building a SQLAlchemy statement costs 100-200 us of Python, executing a prebuilt one with bound parameters
about 30 us; a task's claim and completion run about a dozen statements, so building them once keeps the
database share of a worker's time small (benchmarks/bench_store.py). The statements are immutable values,
memoized per dialect name; they hold no connection or configuration.
"""

from __future__ import annotations

import contextlib
import functools
from types import SimpleNamespace

from sqlalchemy import Float, Integer, any_, bindparam, case, cast, exists, func, insert, or_, literal_column, select, text, tuple_, union_all, update
from sqlalchemy.dialects import postgresql as pg_dialect
from sqlalchemy.dialects import sqlite as sqlite_dialect
from sqlalchemy.dialects.postgresql.psycopg import PGDialect_psycopg as pg_psycopg_dialect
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
    return ins.on_conflict_do_nothing(index_elements=conflict)


@functools.lru_cache(maxsize=4)
def build(dialect: str) -> SimpleNamespace:
    now = db_now_column(dialect)
    fenced = (T.c.id == bindparam("task_id"), T.c.state == "running", T.c.lease_token == bindparam("token"))
    # the same fence for several tasks at once: id IN (...) finds the rows by primary key (PostgreSQL does not
    # use an index for a row-value IN list alone), (id, lease_token) IN ((?, ?), ...) checks each token
    fenced_many = (T.c.id.in_(bindparam("ids", expanding=True)), T.c.state == "running",
                   tuple_(T.c.id, T.c.lease_token).in_(bindparam("pairs", expanding=True)))
    # (bind parameters of UPDATE statements may not share a column's name, hence the b_ prefixes)
    # one claim takes up to :limit todo tasks in queue order (a worker batches short tasks, worker.py)
    # (a paused run hands out nothing; checked in the same statement to save a round trip)
    R = Run.__table__
    not_paused = exists().where(R.c.id == bindparam("b_run_id"), R.c.state != "paused")
    todo = (select(T.c.id).where(T.c.run_id == bindparam("b_run_id"), T.c.state == "todo", not_paused)
            .order_by(T.c.priority, T.c.id).limit(bindparam("b_limit", type_=Integer)))
    if dialect == "postgresql":
        todo = todo.with_for_update(skip_locked=True)
    ns = SimpleNamespace()
    ns.now = now
    # the columns of a queue.ClaimedTask, in its fields' order
    claimed_columns = (T.c.id, T.c.run_id, T.c.kind, T.c.lease_token, T.c.minimum_id, T.c.saddle_id,
                       T.c.string_index, T.c.seed, T.c.attempts, T.c.priority)
    ns.claim = (
        update(T).where(T.c.id.in_(todo.scalar_subquery()))
        .values(state="running", attempts=T.c.attempts + 1, lease_token=T.c.lease_token + 1,
                lease_expires_at=now + bindparam("lease_s", type_=Float), worker_id=bindparam("worker_id"))
        .returning(*claimed_columns)
    )
    # the clock as a one-row subquery, evaluated once: compared directly, a volatile clock_timestamp() keeps
    # PostgreSQL from using ix_tasks_lease
    # opening minima (queue.open_next_minimum): the run's row, locked on PostgreSQL; the next openable
    # minimum per order, with the optional stop rules as NULL-able bounds (ix_minima_open_bfs / _energy)
    run_row = select(R.c.id, R.c.state, R.c.n_opened, R.c.max_minima, R.c.max_energy, R.c.max_depth,
                     R.c.explore_order, R.c.params, R.c.seed, R.c.max_attempts).where(R.c.id == bindparam("id"))
    # FOR NO KEY UPDATE, not FOR UPDATE: every completion inserts rows whose foreign key takes FOR KEY SHARE
    # on this row, which FOR UPDATE would wait for -- while the waiting claimer holds the row of the minimum
    # those completions count their climbs on: a lock cycle per claim with 8 workers (bench_chaos.py)
    ns.run_for_open = run_row.with_for_update(key_share=True) if dialect == "postgresql" else run_row
    max_e, max_d = bindparam("max_energy", type_=Float), bindparam("max_depth", type_=Integer)
    openable = select(M.c.id, M.c.content_key).where(
        M.c.run_id == bindparam("run_id"), M.c.explore_state == "new",
        # (CAST: PostgreSQL cannot type a bare NULL parameter)
        or_(cast(max_e, Float).is_(None), M.c.energy <= max_e), or_(cast(max_d, Integer).is_(None), M.c.depth <= max_d))
    ns.next_openable = {"bfs": openable.order_by(M.c.depth, M.c.id).limit(1),
                        "energy": openable.order_by(M.c.energy, M.c.id).limit(1)}
    ns.open_minimum = (update(M).where(M.c.id == bindparam("b_id"))
                       .values(explore_state="exploring", climbs_left=bindparam("b_n"), opened_seq=bindparam("b_seq")))
    ns.count_opened = update(R).where(R.c.id == bindparam("b_id")).values(n_opened=R.c.n_opened + 1)
    # the queue's load for a fair batch (queue.claim_tasks): todo tasks, and workers stamped within the lease
    ns.queue_load = select(
        select(func.count()).select_from(T).where(T.c.run_id == bindparam("run_id"), T.c.state == "todo")
        .scalar_subquery(),
        select(func.count()).select_from(W).where(
            W.c.run_id == bindparam("run_id"), W.c.state == "running",
            W.c.last_heartbeat > select(now).scalar_subquery() - bindparam("since_s", type_=Float)).scalar_subquery())
    ns.expired = select(T.c.id).where(T.c.run_id == bindparam("run_id"), T.c.state == "running",
                                      T.c.lease_expires_at < select(now).scalar_subquery())
    if dialect == "postgresql":
        # an expired task whose row is locked (its late owner is committing or beating it, another worker is
        # reaping it) is left for the next reap: waiting for it here, while this transaction holds the rows
        # of its own completion, closed lock cycles under chaos (bench_chaos.py)
        ns.expired = ns.expired.with_for_update(skip_locked=True)
    ns.heartbeat = update(T).where(*fenced).values(lease_expires_at=now + bindparam("lease_s", type_=Float))
    ns.heartbeat_many = (update(T).where(*fenced_many).values(lease_expires_at=now + bindparam("lease_s", type_=Float))
                         .returning(T.c.id))
    ns.fence_done = (update(T).where(*fenced_many).values(state="done", finished_at=now, lease_expires_at=None)
                     .returning(T.c.id))
    # tasks marked done under these very lease tokens (a commit whose acknowledgement was lost; a token is
    # used by one claim only, so this is our own earlier commit)
    ns.done_by_claim = select(T.c.id).where(T.c.id.in_(bindparam("ids", expanding=True)), T.c.state == "done",
                                            tuple_(T.c.id, T.c.lease_token).in_(bindparam("pairs", expanding=True)))
    # the running tasks of one worker, leases extended: what a claim whose acknowledgement was lost took
    ns.adopt = (update(T).where(T.c.run_id == bindparam("b_run_id"), T.c.worker_id == bindparam("b_worker_id"),
                                T.c.state == "running")
                .values(lease_expires_at=now + bindparam("lease_s", type_=Float))
                .returning(*claimed_columns))
    ns.worker_beat = (update(W).where(W.c.id == bindparam("worker_id"))
                      .values(last_heartbeat=now, tasks_done=W.c.tasks_done + bindparam("done_delta")))
    # :n of the minimum's climb tasks finished (done or failed); the last one makes it explored
    n_finished = bindparam("b_n", type_=Integer)
    ns.climbs_finished = (update(M).where(M.c.id == bindparam("b_minimum_id"))
                          .values(climbs_left=M.c.climbs_left - n_finished,
                                  explore_state=case((M.c.climbs_left <= n_finished, "explored"),
                                                     else_=M.c.explore_state)))
    # a claimed batch's inputs, one query each for all its minima / saddles
    ids = bindparam("ids", expanding=True)
    inputs = {"minimum_inputs": (select(M.c.id, M.c.coords, M.c.energy, M.c.depth), M.c.id),
              "saddle_inputs": (select(S.c.id, S.c.coords, S.c.unstable_mode, S.c.energy), S.c.id),
              # the saddles already linked to a minimum (either half of their MEP ends there): a climb from it
              # that heads into one of them stops early (engine.climb's known_saddles); ix_edges_minimum
              "known_saddles": (select(E.c.minimum_id, S.c.id, S.c.coords, S.c.energy, S.c.rattlers, S.c.n_particles)
                                .join(E, E.c.saddle_id == S.c.id).order_by(E.c.minimum_id, S.c.id), E.c.minimum_id)}
    for name, (stmt, key) in inputs.items():
        setattr(ns, name, stmt.where(key.in_(ids)))
    # PostgreSQL: the same queries as DB-API SQL over an id array (= ANY), sent together by read_together: a
    # claimed batch's inputs in one round trip instead of three
    ns.inputs_raw = {}
    if dialect == "postgresql":
        id_array = bindparam("ids", type_=pg_dialect.ARRAY(Integer))
        ns.inputs_raw = {name: stmt.where(key == any_(id_array)).compile(dialect=pg_psycopg_dialect()).string
                         for name, (stmt, key) in inputs.items()}
    ns.minimum_energies = select(M.c.id, M.c.energy).where(M.c.id.in_(ids))
    ns.minimum_depths = select(M.c.id, M.c.depth).where(M.c.id.in_(ids))
    ns.saddle_energies = select(S.c.id, S.c.energy).where(S.c.id.in_(ids))
    ns.lower_depth = (update(M).where(M.c.id == bindparam("b_id"), M.c.depth > bindparam("b_depth"))
                      .values(depth=bindparam("b_depth")))
    ns.saddle_descended = update(S).where(S.c.id == bindparam("b_id")).values(
        descent_state=bindparam("b_state"), descent_minimum_id=bindparam("b_minimum_id"))
    ns.candidates = {}
    ns.insert_states = {}
    ns.candidates_keyed = {}
    ns.identity_columns = {}
    for table in (M, S):
        window = select(table.c.id, table.c.coords, table.c.rattlers, table.c.energy).where(
            table.c.run_id == bindparam("run_id"), table.c.energy >= bindparam("lo"), table.c.energy <= bindparam("hi"))
        ns.candidates[table.name] = window
        # the window narrowed by the key (dedup.py): two key ranges (a periodic range may wrap) and the states
        # without a key, as simple conditions the index checks on its entries before any row is read
        key = table.c.dedup_key
        ns.candidates_keyed[table.name] = union_all(
            window.where(key >= bindparam("k1lo"), key <= bindparam("k1hi")),
            window.where(key >= bindparam("k2lo"), key <= bindparam("k2hi")),
            window.where(key.is_(None)))
        # many rows in one statement, their ids returned in the rows' order
        ns.insert_states[table.name] = insert(table).returning(table.c.id, sort_by_parameter_order=True)
        # what the identity rule needs of the few candidates within tol (identity.identity_verdict), by id, and
        # their run's method (which rule): read only when a candidate is that close, so a lookup that finds
        # none costs what it did (selecting these with the candidates costs SQLite its covering index: +40 %)
        ns.identity_columns[table.name] = (
            select(table.c.id, table.c.grad_max, table.c.eigenvalues, table.c.n_zero, table.c.contact_hash, R.c.method)
            .join(R, R.c.id == table.c.run_id).where(table.c.id.in_(ids)))
    ns.run_method = select(R.c.method).where(R.c.id == bindparam("run_id"))
    # the same candidate queries compiled to DB-API SQL (text, parameter order or None for named parameters),
    # read through the raw cursor: thousands of rows per lookup at 10^5 states, where a SQLAlchemy result row
    # costs twice a raw one (SQLite) and psycopg's default text format sends bytea as hex (PostgreSQL: the raw
    # cursor asks for binary results, 6.1 -> 3.7 ms per 1300-row lookup here)
    ns.candidates_raw = {}
    compiler = {"sqlite": sqlite_dialect.dialect, "postgresql": pg_psycopg_dialect}.get(dialect)
    if compiler is not None:
        for keyed, statements in ((False, ns.candidates), (True, ns.candidates_keyed)):
            for name, stmt in statements.items():
                compiled = stmt.compile(dialect=compiler())
                ns.candidates_raw[name, keyed] = (compiled.string,
                                                  tuple(compiled.positiontup) if compiled.positional else None)
    # executed with many rows at once (one round trip); a row whose key exists is skipped; inline: no new
    # primary key is read back (a one-row INSERT would otherwise add RETURNING id, whose result a pipeline,
    # statements.one_round_trip, cannot hand over before its end)
    ns.insert_edge = _insert_ignore(dialect, E, ["saddle_id", "minimum_id"]).inline()
    ns.insert_path = _insert_ignore(dialect, P, ["saddle_id", "minimum_id"]).inline()
    ns.insert_task = _insert_ignore(dialect, T, ["run_id", "task_key"]).inline()
    ns.insert_worker = _insert_ignore(dialect, W, ["id"])
    # PostgreSQL: transaction advisory locks on the given keys, taken in the array's order (dedup.py)
    ns.advisory_locks = (text("SELECT pg_advisory_xact_lock(k) FROM unnest(CAST(:keys AS BIGINT[])) AS k")
                         if dialect == "postgresql" else None)
    ns.insert_attempt = insert(A).inline()
    return ns


def stmts(session: Session) -> SimpleNamespace:
    return build(session.get_bind().dialect.name)


def read_together(conn, queries: list[tuple[str, dict]]) -> list[list]:
    """The rows of several prebuilt read statements (``(name, params)``, a name of ``build``'s namespace),
    each list in order. PostgreSQL (psycopg 3): sent in one pipeline over the raw connection with binary
    results (``inputs_raw``), one round trip for all; elsewhere one SQLAlchemy execution each."""
    sql = build(conn.dialect.name)
    if conn.dialect.driver != "psycopg" or not all(name in sql.inputs_raw for name, _ in queries):
        return [conn.execute(getattr(sql, name), params).all() for name, params in queries]
    dbapi = conn.connection.dbapi_connection  # the session's own connection and transaction
    cursors = [dbapi.cursor(binary=True) for _ in queries]
    try:
        with _pipeline(dbapi):
            for cursor, (name, params) in zip(cursors, queries):
                cursor.execute(sql.inputs_raw[name], params)
            return [cursor.fetchall() for cursor in cursors]
    finally:
        for cursor in cursors:
            cursor.close()


@contextlib.contextmanager
def _pipeline(dbapi):
    """A psycopg pipeline on the raw connection whose errors come out as SQLAlchemy's DBAPIError (so
    Database.write still retries deadlocks and dropped connections)."""
    import psycopg
    from sqlalchemy.exc import DBAPIError

    try:
        with dbapi.pipeline():
            yield
    except psycopg.Error as exc:
        raise DBAPIError.instance(None, None, exc, psycopg.Error, connection_invalidated=dbapi.closed) from exc


@contextlib.contextmanager
def one_round_trip(conn):
    """PostgreSQL (psycopg 3): the statements executed on ``conn`` inside the block are sent in one pipeline
    and their results read at its end, one network round trip instead of one per statement (psycopg's
    executemany rides the open pipeline). They must not need each other's results; an error surfaces at
    the end of the block, as SQLAlchemy's DBAPIError (so Database.write still retries deadlocks and dropped
    connections). SQLite runs in-process: no-op."""
    if conn.dialect.name != "postgresql" or conn.dialect.driver != "psycopg":
        yield
        return
    with _pipeline(conn.connection.dbapi_connection):
        yield

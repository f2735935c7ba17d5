"""Prebuilt SQL for the hot path (claim, heartbeat, completion, dedup lookup), one set per dialect.

Building a SQLAlchemy statement costs 100-200 us of Python, executing a prebuilt one with bound parameters
about 30 us, so building them once keeps the database share of a worker's time small
(benchmarks/bench_store.py). On PostgreSQL each round trip also waits for the server process to be scheduled,
which on a busy host costs far more than the statement: a batch's statements that need no answer from each
other are sent together in a psycopg pipeline (:func:`one_round_trip`, :func:`send`), so a batch's commit
and the next claim take a handful of round trips whatever the batch's size (bench_store counts them). On
PostgreSQL each raw statement is also prepared once per connection with one generic plan (db.py; its fixed
values are written into the SQL, so that plan knows them) and its array parameters are encoded by
pg_arrays instead of psycopg's per-list type search. The statements are immutable values,
memoized per dialect name; they hold no connection or configuration.
"""

from __future__ import annotations

import contextlib
import functools
import json
import re
from types import SimpleNamespace
from typing import NamedTuple

from sqlalchemy import Float, Integer, any_, bindparam, case, exists, func, insert, literal_column, null, or_, select, text, true, tuple_, update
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
    ns.raw = {}  # name -> its DB-API SQL (a Raw), sent by ``send`` through the raw cursor
    ns.portable = {}  # name -> the same statement for SQLAlchemy (any driver; a form the raw SQL lacks)
    # the columns of a queue.ClaimedTask, in its fields' order
    claimed_columns = (T.c.id, T.c.run_id, T.c.kind, T.c.lease_token, T.c.minimum_id, T.c.saddle_id,
                       T.c.string_index, T.c.seed, T.c.attempts, T.c.priority)

    def claim_of(todo_ids):
        return (update(T).where(T.c.id.in_(todo_ids.scalar_subquery()))
                .values(state="running", attempts=T.c.attempts + 1, lease_token=T.c.lease_token + 1,
                        lease_expires_at=now + bindparam("lease_s", type_=Float), worker_id=bindparam("worker_id"))
                .returning(*claimed_columns))

    ns.portable["claim"] = claim_of(todo)
    def load_counts(run_param: str):
        """The queue's load for a fair batch (queue.claim_tasks): todo tasks, and workers stamped within the
        lease, as one-row subqueries (column ``n``)."""
        todo_n = select(func.count().label("n")).select_from(T).where(T.c.run_id == bindparam(run_param),
                                                                      T.c.state == "todo")
        live_n = select(func.count().label("n")).select_from(W).where(
            W.c.run_id == bindparam(run_param), W.c.state == "running",
            W.c.last_heartbeat > select(now).scalar_subquery() - bindparam("since_s", type_=Float))
        return todo_n.subquery("todo_n"), live_n.subquery("live_n")

    todo_q, live_q = load_counts("run_id")
    ns.portable["queue_load"] = select(todo_q.c.n, live_q.c.n).select_from(todo_q.join(live_q, true()))
    # the claim of a fair share: at most :b_limit and at most ceil(todo / live workers) tasks, counted in the
    # statement itself, so it need not wait for queue_load's answer (one pipeline, queue._send_claim_share);
    # each count is taken once, in one subquery for the LIMIT (written out inline, the share repeated them:
    # 3 counts of the queue and 12 of the workers per claim)
    todo_q, live_q = load_counts("b_run_id")
    workers = case((live_q.c.n < 1, 1), else_=live_q.c.n)
    share = (todo_q.c.n + workers - 1) // workers
    b_limit = bindparam("b_limit", type_=Integer)
    fair = select(case((share > b_limit, b_limit), (share < 1, 1), else_=share)).select_from(
        todo_q.join(live_q, true())).scalar_subquery()
    ns.portable["claim_shared"] = claim_of(todo.limit(fair))
    # the clock as a one-row subquery, evaluated once: compared directly, a volatile clock_timestamp() keeps
    # PostgreSQL from using ix_tasks_lease
    # opening minima (queue.open_next_minimum): the run's row, locked on PostgreSQL; the next openable
    # minimum per order, with the optional stop rules as NULL-able bounds (ix_minima_open_bfs / _energy)
    run_row = select(R.c.id, R.c.state, R.c.n_opened, R.c.max_minima, R.c.max_energy, R.c.max_depth,
                     R.c.explore_order, R.c.params, R.c.seed, R.c.max_attempts).where(R.c.id == bindparam("id"))
    # FOR NO KEY UPDATE, not FOR UPDATE: every completion inserts rows whose foreign key takes FOR KEY SHARE
    # on this row, which FOR UPDATE would wait for -- while the waiting claimer holds the row of the minimum
    # those completions count their climbs on: a lock cycle per claim with 8 workers (bench_chaos.py)
    ns.portable["run_for_open"] = run_row.with_for_update(key_share=True) if dialect == "postgresql" else run_row
    ns.run_columns = tuple(c.name for c in run_row.selected_columns)
    # The next minimum to open, (id, content_key) or no row, under the run's order and stop rules as the runs
    # row holds them (one-row subqueries, evaluated once): it needs only the run's id, so a claim sends it in
    # the pipeline that takes the run lock, before it has read the row (queue.claim_tasks). One subquery per
    # order, each scanning its index in order (ix_minima_open_bfs / _energy) up to its first row.
    run_id = bindparam("run_id")

    def run_column(column):
        return select(column).where(R.c.id == run_id).scalar_subquery()

    max_e, max_d = run_column(R.c.max_energy), run_column(R.c.max_depth)
    may_open = exists().where(R.c.id == run_id, or_(R.c.max_minima.is_(None), R.c.n_opened < R.c.max_minima))
    openable = select(M.c.id).where(
        M.c.run_id == run_id, M.c.explore_state == "new", may_open,
        or_(max_e.is_(None), M.c.energy <= max_e), or_(max_d.is_(None), M.c.depth <= max_d))
    # bfs: the paper's first-found-first-explored list, by depth from the start; energy: lowest first. The
    # other order's branch gets LIMIT 0 (NULL), which both databases answer without reading a row.
    by_energy = run_column(R.c.explore_order) == "energy"
    first = func.coalesce(
        openable.order_by(M.c.depth, M.c.id).limit(case((by_energy, 0), else_=1)).scalar_subquery(),
        openable.order_by(M.c.energy, M.c.id).limit(case((by_energy, 1), else_=0)).scalar_subquery())
    found = M.alias("found")
    ns.portable["next_openable"] = select(found.c.id, found.c.content_key).where(found.c.id == first)
    ns.open_minimum = (update(M).where(M.c.id == bindparam("b_id"))
                       .values(explore_state="exploring", climbs_left=bindparam("b_n"), opened_seq=bindparam("b_seq")))
    ns.count_opened = update(R).where(R.c.id == bindparam("b_id")).values(n_opened=R.c.n_opened + 1)
    expired = select(T.c.id).where(T.c.run_id == bindparam("b_run_id"), T.c.state == "running",
                                   T.c.lease_expires_at < select(now).scalar_subquery())
    if dialect == "postgresql":
        # an expired task whose row is locked (its late owner is committing or beating it, another worker is
        # reaping it) is left for the next reap: waiting for it here, while this transaction holds the rows
        # of its own completion, closed lock cycles under chaos (bench_chaos.py)
        expired = expired.with_for_update(skip_locked=True)
    # the expired leases put back to todo, or failed once max_attempts claims are used, in one statement (so
    # it can ride the pipeline of the claim that follows it, queue.claim_tasks)
    used_up = T.c.attempts >= T.c.max_attempts
    ns.portable["reap"] = (
        update(T).where(T.c.id.in_(expired.scalar_subquery()), T.c.state == "running",
                        T.c.lease_expires_at < select(now).scalar_subquery())
        .values(state=case((used_up, "failed"), else_="todo"), worker_id=null(),
                last_error=case((used_up, "lease expired on every attempt (worker killed or stalled)"),
                                else_=T.c.last_error))
        .returning(T.c.id, T.c.state))
    if dialect == "postgresql":
        for name in ("queue_load", "claim_shared", "claim", "run_for_open", "reap", "next_openable"):
            ns.raw[name] = _compiled(dialect, ns.portable[name])
    ns.heartbeat = update(T).where(*fenced).values(lease_expires_at=now + bindparam("lease_s", type_=Float))
    ns.heartbeat_many = (update(T).where(*fenced_many).values(lease_expires_at=now + bindparam("lease_s", type_=Float))
                         .returning(T.c.id))
    ns.portable["fence_done"] = (update(T).where(*fenced_many).values(state="done", finished_at=now,
                                                                      lease_expires_at=None).returning(T.c.id))
    # a dependent climb (results.Finished.same_as) fenced with its batch whose parent lost its lease: undone,
    # back to the queue as an unstarted task (queue.release_tasks)
    ns.unfence = (update(T).where(T.c.id.in_(bindparam("ids", expanding=True)), T.c.state == "done",
                                  tuple_(T.c.id, T.c.lease_token).in_(bindparam("pairs", expanding=True)))
                  .values(state="todo", attempts=T.c.attempts - 1, worker_id=None, lease_expires_at=None,
                          finished_at=None).returning(T.c.id))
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
        ns.portable[name] = stmt.where(key.in_(ids))
    # PostgreSQL: the same queries as DB-API SQL over an id array (= ANY), sent together by read_together: a
    # claimed batch's inputs in one round trip instead of three
    if dialect == "postgresql":
        id_array = bindparam("ids", type_=pg_dialect.ARRAY(Integer))
        for name, (stmt, key) in inputs.items():
            ns.raw[name] = _compiled(dialect, stmt.where(key == any_(id_array)))
    ns.minimum_energies = select(M.c.id, M.c.energy).where(M.c.id.in_(ids))
    ns.minimum_depths = select(M.c.id, M.c.depth).where(M.c.id.in_(ids))
    ns.saddle_energies = select(S.c.id, S.c.energy).where(S.c.id.in_(ids))
    ns.lower_depth = (update(M).where(M.c.id == bindparam("b_id"), M.c.depth > bindparam("b_depth"))
                      .values(depth=bindparam("b_depth")))
    ns.saddle_descended = update(S).where(S.c.id == bindparam("b_id")).values(
        descent_state=bindparam("b_state"), descent_minimum_id=bindparam("b_minimum_id"))
    ns.insert_states = {}
    ns.insert_states_with_ids = {}
    ns.identity_columns = {}
    for table in (M, S):
        # many rows in one statement, their ids returned in the rows' order
        ns.insert_states[table.name] = insert(table).returning(table.c.id, sort_by_parameter_order=True)
        # what the identity rule needs of the few candidates within tol (identity.identity_verdict), by id:
        # SQLite reads it only when a candidate is that close (selecting these with the candidates costs its
        # covering index +40 %); PostgreSQL reads the heap row anyway and selects them with the candidates
        ns.identity_columns[table.name] = select(
            table.c.id, table.c.grad_max, table.c.eigenvalues, table.c.n_zero, table.c.contact_hash
        ).where(table.c.id.in_(ids))
        if dialect == "postgresql":
            # ids for the new states of a batch, taken from the table's sequence before the dedup (one per state,
            # unused ones are gaps): the states are then inserted without RETURNING, inside the pipeline of the
            # batch's other writes (results.complete_tasks)
            ns.portable[f"allocate_{table.name}"] = text(
                f"SELECT nextval(pg_get_serial_sequence('{table.name}', 'id')) FROM generate_series(1, :n)")
            ns.raw[f"allocate_{table.name}"] = _compiled(dialect, ns.portable[f"allocate_{table.name}"])
        ns.insert_states_with_ids[table.name] = insert(table).inline()
        candidates = _candidates_sql(dialect, table.name)
        ns.portable[f"candidates_{table.name}"] = candidates
        ns.raw[f"candidates_{table.name}"] = _compiled(dialect, candidates)
    ns.run_method = select(R.c.method).where(R.c.id == bindparam("run_id"))
    # executed with many rows at once (one round trip); a row whose key exists is skipped; inline: no new
    # primary key is read back (a one-row INSERT would otherwise add RETURNING id, whose result a pipeline,
    # statements.one_round_trip, cannot hand over before its end)
    ns.insert_edge = _insert_ignore(dialect, E, ["saddle_id", "minimum_id"]).inline()
    ns.insert_path = _insert_ignore(dialect, P, ["saddle_id", "minimum_id"]).inline()
    ns.insert_task = _insert_ignore(dialect, T, ["run_id", "task_key"]).inline()
    ns.insert_worker = _insert_ignore(dialect, W, ["id"])
    if dialect == "postgresql":
        # transaction advisory locks on the given keys, taken in the array's order (dedup.py)
        ns.portable["advisory_locks"] = text("SELECT pg_advisory_xact_lock(k) FROM unnest(CAST(:keys AS BIGINT[])) AS k")
        ns.raw["advisory_locks"] = _compiled(dialect, ns.portable["advisory_locks"])
        # fence_done over arrays of ids and their lease tokens, so it can be sent in a pipeline (``send``)
        ns.raw["fence_done"] = _compiled(dialect, text(
            f"UPDATE tasks SET state = 'done', finished_at = {now}, lease_expires_at = NULL "
            "WHERE id = ANY(CAST(:ids AS INTEGER[])) AND state = 'running' AND (id, lease_token) IN "
            "(SELECT * FROM unnest(CAST(:ids AS INTEGER[]), CAST(:tokens AS BIGINT[]))) RETURNING id"))
    ns.insert_attempt = insert(A).inline()
    # PostgreSQL: the many-row writes of a completion as one statement each over one array per column (see
    # write_many), with the same effect as the SQLAlchemy statement executed once per row
    ns.arrays = {}
    if dialect == "postgresql":
        for name, table, conflict in (("insert_edge", E, ("saddle_id", "minimum_id")),
                                      ("insert_path", P, ("saddle_id", "minimum_id")),
                                      ("insert_task", T, ("run_id", "task_key")), ("insert_attempt", A, None),
                                      ("insert_minima_with_ids", M, None), ("insert_saddles_with_ids", S, None)):
            ns.arrays[name] = ArrayInsert(table, conflict)
        # (one descent per saddle: a saddle's descent task key is unique, so no saddle appears twice)
        ns.arrays["saddle_descended"] = ArrayStatement(_compiled(dialect, text(
            "UPDATE saddles SET descent_state = v.state, descent_minimum_id = v.minimum_id FROM unnest("
            "CAST(:b_id AS INTEGER[]), CAST(:b_state AS VARCHAR(16)[]), CAST(:b_minimum_id AS INTEGER[])) "
            "AS v(id, state, minimum_id) WHERE saddles.id = v.id")))
    ns.many = {"insert_edge": ns.insert_edge, "insert_path": ns.insert_path, "insert_task": ns.insert_task,
               "insert_attempt": ns.insert_attempt, "saddle_descended": ns.saddle_descended,
               "insert_minima_with_ids": ns.insert_states_with_ids[M.name],
               "insert_saddles_with_ids": ns.insert_states_with_ids[S.name]}
    return ns


class ArrayStatement:
    """A PostgreSQL statement over one array per parameter (raw DB-API SQL, :func:`_compiled`): the rows'
    values of each key become that key's array."""

    def __init__(self, raw: Raw) -> None:
        self.raw = raw

    def sql(self, columns: tuple[str, ...]) -> Raw:
        return self.raw

    @staticmethod
    def params(columns: tuple[str, ...], rows: list[dict]) -> dict:
        return {c: [r[c] for r in rows] for c in columns}


class ArrayInsert(ArrayStatement):
    """``INSERT INTO table (columns) SELECT * FROM unnest(<one array per column>) [ON CONFLICT (conflict) DO
    NOTHING]`` for the columns the rows have, plus those with a scalar Python default that the rows leave
    out (as SQLAlchemy's INSERT would fill them in). The rows are inserted in their order (unnest keeps it, so
    serial ids follow the rows as with one INSERT per row); a row whose key exists already, or repeats an
    earlier row's key, is skipped."""

    def __init__(self, table, conflict: tuple[str, ...] | None) -> None:
        self.table, self.conflict = table, conflict
        self.defaults = {c.name: c.default.arg for c in table.c
                         if c.default is not None and getattr(c.default, "is_scalar", False)}
        self._sql: dict[tuple[str, ...], Raw] = {}

    def sql(self, columns: tuple[str, ...]) -> Raw:
        columns = self._with_defaults(columns)
        if columns not in self._sql:
            t, pg = self.table, pg_psycopg_dialect()
            arrays = ", ".join(f"CAST(:{c} AS {t.c[c].type.compile(dialect=pg)}[])" for c in columns)
            sql = f"INSERT INTO {t.name} ({', '.join(columns)}) SELECT * FROM unnest({arrays})"
            if self.conflict:
                sql += f" ON CONFLICT ({', '.join(self.conflict)}) DO NOTHING"
            self._sql[columns] = _compiled("postgresql", text(sql))
        return self._sql[columns]

    def params(self, columns: tuple[str, ...], rows: list[dict]) -> dict:
        out = {c: [r[c] for r in rows] for c in columns}
        for c in self._with_defaults(columns)[len(columns):]:
            out[c] = [self.defaults[c]] * len(rows)
        return out

    def _with_defaults(self, columns: tuple[str, ...]) -> tuple[str, ...]:
        unknown = set(columns) - set(self.table.c.keys())
        if unknown:
            raise ValueError(f"write_many: {sorted(unknown)} are not columns of {self.table.name}")
        return columns + tuple(c for c in self.defaults if c not in columns)


def write_many(conn, name: str, rows: list[dict]) -> None:
    """Execute the many-row write ``name`` (``build(...).many``: an INSERT or UPDATE given one dict per row,
    all with the same keys) for ``rows``. On PostgreSQL (psycopg) it is one statement over arrays
    (``build(...).arrays``), sent on the raw connection (inside an open :func:`one_round_trip` it rides the
    pipeline): the server plans and runs one statement instead of one per row. Elsewhere SQLAlchemy executes
    the statement once per row (executemany)."""
    if not rows:
        return
    columns = tuple(rows[0])
    if any(r.keys() != rows[0].keys() for r in rows):
        raise ValueError(f"write_many({name!r}): every row needs the same keys, the first row's {columns}")
    sql = build(conn.dialect.name)
    array = sql.arrays.get(name)
    if array is None or conn.dialect.driver != "psycopg":
        conn.execute(sql.many[name], rows)
        return
    _send_raw(conn, array.sql(columns), array.params(columns, rows))


def stmts(session: Session) -> SimpleNamespace:
    return build(session.get_bind().dialect.name)


RAW_DRIVERS = ("pysqlite", "psycopg")  # the DB-API drivers the raw statements are compiled for


class Pending:
    """The rows of a statement sent by :func:`send`, read when first asked for: inside a PostgreSQL pipeline
    (:func:`one_round_trip`) ask after the block, when every statement's result has come back together."""

    def __init__(self, cursor=None, rows: list | None = None) -> None:
        self._cursor, self._rows = cursor, rows

    def rows(self) -> list:
        if self._rows is None:
            try:
                self._rows = self._cursor.fetchall()
            finally:
                self._cursor.close()
        return self._rows


def send(conn, name: str, params: dict) -> Pending:
    """Execute the prebuilt statement ``name`` of ``build(...).raw`` on ``conn``'s own DB-API connection (its
    transaction): thousands of candidate rows cost half as much there as SQLAlchemy rows (SQLite), and
    psycopg's binary results send bytea as bytes instead of hex (PostgreSQL). On psycopg the rows are read
    later (:class:`Pending`), so statements sent inside :func:`one_round_trip` share one round trip. A
    statement the dialect has no raw form of, or a driver the raw forms were not compiled for, goes through
    SQLAlchemy (``build(...).portable[name]``), read at once."""
    sql = build(conn.dialect.name)
    raw = sql.raw.get(name)
    if raw is None or conn.dialect.driver not in RAW_DRIVERS:
        return Pending(rows=conn.execute(sql.portable[name], params).all())
    return _send_raw(conn, raw, params)


def _send_raw(conn, raw: Raw, params: dict) -> Pending:
    """Execute ``raw`` (:func:`_compiled`) with ``params`` on ``conn``'s DB-API connection (:func:`send`).
    psycopg: the array parameters go encoded (pg_arrays), and the statement is prepared on the server at
    its first execution on the connection and planned once (db.py sets plan_cache_mode for that)."""
    text_sql, order, fixed, arrays = raw
    params = {**fixed, **params} if fixed else params
    dbapi = conn.connection.dbapi_connection
    if conn.dialect.driver == "psycopg":
        if arrays:
            params = {k: arrays[k](v) if k in arrays else v for k, v in params.items()}
        cursor = dbapi.cursor(binary=True)
        cursor.execute(text_sql, params, prepare=True)
        return Pending(cursor)
    cursor = dbapi.cursor()
    try:
        return Pending(rows=cursor.execute(text_sql, params if order is None else [params[k] for k in order]).fetchall())
    finally:
        cursor.close()


def read_together(conn, queries: list[tuple[str, dict]]) -> list[list]:
    """The rows of several prebuilt read statements (``(name, params)``, names of :func:`send`), each list in
    order; on PostgreSQL (psycopg 3) sent in one pipeline, one round trip for all."""
    with one_round_trip(conn):
        pending = [send(conn, name, params) for name, params in queries]
    return [p.rows() for p in pending]


class Raw(NamedTuple):
    """A statement as the DB-API SQL of a dialect's raw driver (:func:`_compiled`)."""

    sql: str
    order: tuple | None  # the parameters' order (None: named)
    fixed: dict  # the values of the parameters it fixes itself (a literal such as ``state == 'todo'``)
    arrays: dict  # PostgreSQL: parameter -> its pg_arrays encoder, for those cast to an array (sent in binary)


def _compiled(dialect: str, stmt) -> Raw:
    """``stmt`` as a :class:`Raw` of the dialect's raw driver."""
    compiled = stmt.compile(dialect={"sqlite": sqlite_dialect.dialect, "postgresql": pg_psycopg_dialect}[dialect]())
    fixed = {k: v for k, v in compiled.params.items() if v is not None}
    order = tuple(compiled.positiontup) if compiled.positional else None
    if dialect != "postgresql":
        return Raw(compiled.string, order, fixed, {})
    from . import pg_arrays  # (psycopg's module: PostgreSQL only)

    arrays = pg_arrays.array_params(compiled.string)

    def placeholder(m):
        name = m.group(1)
        if name in fixed:  # written into the SQL: the statement's one generic plan (db.py) then knows the
            return _sql_literal(fixed[name])  # value, as a custom plan would ('running' tasks are few)
        # an encoded array is sent in binary (%b): a bytea array in text form would be hex the server parses
        return f"%({name})b" if name in arrays else m.group(0)
    return Raw(re.sub(r"%\((\w+)\)s", placeholder, compiled.string), order, {}, arrays)


def _sql_literal(value) -> str:
    """A fixed parameter's value as a PostgreSQL literal in psycopg SQL (``%`` doubled)."""
    if isinstance(value, bool) or not isinstance(value, (str, int, float)):
        raise ValueError(f"statements: no SQL literal for the fixed parameter value {value!r}")
    if isinstance(value, str):
        return "'" + value.replace("'", "''").replace("%", "%%") + "'"
    return repr(value)


# The key range of a probe whose key cannot narrow its candidates (dedup.key_ranges is None): every key
UNBOUNDED_KEY = 1e308
PROBE_COLUMNS = ("i", "lo", "hi", "k1lo", "k1hi", "k2lo", "k2hi")


def _candidates_sql(dialect: str, table: str):
    """The dedup candidates of several states in one statement (dedup.read_candidates): each probe row
    ``(i, lo, hi, k1lo, k1hi, k2lo, k2hi)`` (state i, its energy window, its two key ranges) joined to the
    states of the run in the window and in either key range, or without a key. Three simple conditions,
    one per branch, that the index (run_id, energy, dedup_key) checks on its entries before any row is
    read. The probes come as arrays (PostgreSQL: unnest) or as one JSON array of rows (SQLite: json_each).
    On PostgreSQL the identity rule's columns come along (the heap row is read anyway)."""
    if dialect == "postgresql":
        arrays = ", ".join(f"CAST(:{c} AS {'INTEGER' if c == 'i' else 'FLOAT8'}[])" for c in PROBE_COLUMNS)
        probes = f"SELECT * FROM unnest({arrays}) AS p({', '.join(PROBE_COLUMNS)})"
        extra = ", t.grad_max, t.eigenvalues, t.n_zero, t.contact_hash"
    else:
        probes = "SELECT " + ", ".join(f"json_extract(value, '$[{k}]') AS {c}" for k, c in enumerate(PROBE_COLUMNS)) \
                 + " FROM json_each(:probes)"
        extra = ""
    branch = (f"SELECT q.i, t.id, t.coords, t.rattlers, t.energy{extra} FROM q JOIN {table} t ON t.run_id = :run_id "
              "AND t.energy >= q.lo AND t.energy <= q.hi AND ")
    keys = ("t.dedup_key >= q.k1lo AND t.dedup_key <= q.k1hi", "t.dedup_key >= q.k2lo AND t.dedup_key <= q.k2hi",
            "t.dedup_key IS NULL")
    return text(f"WITH q AS ({probes}) " + " UNION ALL ".join(branch + k for k in keys))


def probe_params(dialect: str, run_id: int, probes: list[tuple]) -> dict:
    """The parameters of a candidates statement for ``probes`` (rows of PROBE_COLUMNS)."""
    if dialect == "postgresql":
        return {"run_id": run_id, **{c: [p[k] for p in probes] for k, c in enumerate(PROBE_COLUMNS)}}
    return {"run_id": run_id, "probes": json.dumps([list(p) for p in probes])}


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

"""Outages survived (store.outage, worker.py): retries of an unreachable database with backoff for up to
``--db-retry-s``, a completion that is idempotent on the lease tokens when its acknowledgement is lost, the
one-by-one fallback commit of a failed batch, and the refusal of bad ``--lease`` / ``--db-retry-s`` values.

The end-to-end test puts a small asyncio TCP proxy between ``explore`` (its monitor and its workers) and
PostgreSQL, and cuts every connection through it for 30 s in the middle of a run.
"""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
import threading
import time

import numpy as np
import psycopg
import pytest
from sqlalchemy import select, text
from sqlalchemy.engine import make_url
from sqlalchemy.exc import IntegrityError, OperationalError

from hydra_db.errors import HydraInputError
from hydra_db.explore import explore, prepare_run
from hydra_db.params import HSMParams
from hydra_db.store import open_db
from hydra_db.store.models import Minimum, Run, Saddle, StringAttempt, Task
from hydra_db.store.outage import DatabaseUnavailable, RidingDatabase, check_db_retry_s, is_outage, ride_out
from hydra_db.store.queue import claim_tasks
from hydra_db.store.results import ClimbRecord, Finished, RunInfo
from hydra_db.systems import get_system
from hydra_db.worker import (BatchSizer, EngineExecutor, WorkerSummary, _commit_and_claim, _WorkerContext,
                             check_lease_s, run_worker)

from test_queue import make_run
from test_queue_batches import _saddle_record
from test_queue_chaos import _pairwise_min

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _pg_down() -> OperationalError:
    return OperationalError("SELECT 1", {}, psycopg.OperationalError("connection refused"))


# -- ride_out --------------------------------------------------------------------------------------
class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t

    def sleep(self, dt):
        assert dt >= 0
        self.t += dt


def test_an_outage_is_ridden_out_with_growing_pauses():
    clock, calls = FakeClock(), []

    def call(attempt):
        calls.append((attempt, clock.t))
        if clock.t < 60.0:
            raise _pg_down()
        return "ok"

    assert ride_out(call, 300.0, sleep=clock.sleep, clock=clock) == "ok"
    pauses = np.diff([t for _, t in calls])
    assert [a for a, _ in calls] == list(range(len(calls)))  # a repeat knows it is one
    assert pauses[0] < 1.0 and pauses.max() <= 5.0 * 1.5  # from FIRST_BACKOFF_S, capped at MAX_BACKOFF_S (x jitter)
    assert 60.0 <= calls[-1][1] < 60.0 + 7.5  # back within one capped pause of the recovery


def test_an_outage_longer_than_db_retry_s_gives_up():
    clock = FakeClock()

    def call(attempt):
        raise _pg_down()

    with pytest.raises(DatabaseUnavailable, match="--db-retry-s 30"):
        ride_out(call, 30.0, sleep=clock.sleep, clock=clock)
    assert 30.0 <= clock.t < 30.0 + 1e-9  # the last pause is cut to the deadline


def test_other_errors_are_not_retried():
    calls = []

    def call(attempt):
        calls.append(attempt)
        raise IntegrityError("INSERT", {}, Exception("UNIQUE constraint failed"))

    with pytest.raises(IntegrityError):
        ride_out(call, 300.0, sleep=lambda dt: None)
    assert calls == [0]
    assert not is_outage(ValueError("a bug"))
    disk_full = OperationalError("INSERT", {}, psycopg.errors.DiskFull("could not extend file"))
    syntax = OperationalError("SELECT", {}, psycopg.errors.SyntaxError("syntax error"))
    assert is_outage(disk_full) and not is_outage(syntax)
    import sqlite3

    assert is_outage(OperationalError("INSERT", {}, sqlite3.OperationalError("database or disk is full")))
    assert not is_outage(OperationalError("SELECT", {}, sqlite3.OperationalError("no such table: tasks")))


@pytest.mark.parametrize("bad", [-1.0, float("nan"), float("inf"), 1e9, True, "300"])
def test_bad_db_retry_s_is_refused(bad):
    with pytest.raises(HydraInputError, match="--db-retry-s must be between 0 and"):
        check_db_retry_s(bad)


@pytest.mark.parametrize("bad", [0.0, -5.0, float("nan"), float("inf"), 1e300])
def test_bad_lease_is_refused(bad):
    with pytest.raises(HydraInputError, match="--lease must be more than 0 and at most"):
        check_lease_s(bad)


@pytest.mark.parametrize("flag", [["--db-retry-s", "-1"], ["--lease", "inf"]])
def test_cli_refuses_bad_flags_before_writing(tmp_path, flag):
    path = tmp_path / "never.db"
    proc = subprocess.run([sys.executable, "-m", "hydra_db", "explore", "--db", f"sqlite:///{path}",
                           "--system", "paper2d", "--workers", "1", *flag], capture_output=True, text=True,
                          cwd=ROOT, env={**os.environ, "PYTHONPATH": ROOT}, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert flag[0] in proc.stderr
    assert not path.exists()


def test_run_worker_refuses_an_infinite_lease(sqlite_url):
    """(Used to pass validation and kill the heartbeat thread with OverflowError.)"""
    db = open_db(sqlite_url, create=True)
    run_id = make_run(db)
    db.dispose()
    with pytest.raises(HydraInputError, match="--lease"):
        run_worker(sqlite_url, run_id, lease_s=float("inf"))


# -- a lost acknowledgement ------------------------------------------------------------------------
def _context(db, run_id, worker_id="A"):
    system = get_system("paper2d")
    params = HSMParams(n_strings=3)
    info = db.read(lambda s: RunInfo.of(s.get(Run, run_id)))
    return _WorkerContext(RidingDatabase(db, 60.0), EngineExecutor(system.potential, params), system.potential,
                          params, info, worker_id, 30.0, WorkerSummary(worker_id, run_id), BatchSizer(0.0, 4))


def test_a_commit_whose_acknowledgement_is_lost_is_neither_repeated_nor_orphans_its_claim(db_url):
    """The commit-and-claim transaction commits, then the reply is lost: the worker's retry (``retried``)
    finds its tasks done under its own tokens (writes nothing again) and adopts the batch that commit claimed."""
    db = open_db(db_url, create=True)
    run_id = make_run(db, n_strings=4)
    ctx = _context(db, run_id)
    first = db.write(claim_tasks, run_id, "A", 30.0, limit=2)
    items = [Finished(t, ClimbRecord(outcome="not_converged", status="not_converged")) for t in first]
    args = (ctx.potential, ctx.params, ctx.info, "A", items, [], 2, 30.0, False, {})
    done, _, claimed = db.write(_commit_and_claim, *args)  # committed; pretend the acknowledgement was lost
    assert [c.committed for c in done] == [True, True] and len(claimed) == 2
    again, _, adopted = db.write(_commit_and_claim, *args, retried=True)
    assert [(c.committed, c.already_done) for c in again] == [(True, True), (True, True)]
    assert sorted(i.task.id for i in adopted) == sorted(i.task.id for i in claimed)
    assert [i.task.lease_token for i in adopted] == [i.task.lease_token for i in claimed]
    attempts = db.read(lambda s: s.execute(select(StringAttempt.string_index)).scalars().all())
    assert sorted(attempts) == [0, 1]  # written once
    tasks = db.read(lambda s: dict(s.execute(select(Task.string_index, Task.state)).all()))
    assert tasks == {0: "done", 1: "done", 2: "running", 3: "running"}
    # without the retry flag nothing is adopted: a worker holds no task then, so a normal claim finds none left
    assert db.write(_commit_and_claim, *args)[2] == []
    db.dispose()


# -- the fallback commit of a failed batch -----------------------------------------------------------
def test_fallback_commit_keeps_a_climb_that_stopped_into_its_batch_saddle(db_url):
    """A batch whose joint commit fails (here: one item's path is malformed) is committed item by item. A climb
    that stopped into the saddle of an earlier item (``same_as``) is then stored as that saddle's duplicate.
    (It used to index the one-item list with ``same_as``: IndexError, recorded as a failed task.)"""
    db = open_db(db_url, create=True)
    run_id = make_run(db, n_strings=3, max_attempts=1)
    ctx = _context(db, run_id)
    a, b, c = db.write(claim_tasks, run_id, "A", 30.0, limit=3)
    path = (np.zeros((2, 2)), np.zeros(2))
    far = _saddle_record()
    far.coords, far.energy = np.array([0.7, -0.4]), 2.5
    items = [Finished(a, ClimbRecord(outcome="converged", saddle=_saddle_record(), path_images=path[0],
                                     path_energies=path[1])),
             Finished(b, ClimbRecord(outcome="duplicate", status="known_saddle"), same_as=0),
             Finished(c, ClimbRecord(outcome="converged", saddle=far), path=("not", "a path"))]
    ctx.commit_and_claim(items, [], 0, False)
    rows = db.read(lambda s: s.execute(select(StringAttempt.string_index, StringAttempt.outcome,
                                              StringAttempt.saddle_id).order_by(StringAttempt.string_index)).all())
    saddle_id = db.read(lambda s: s.execute(select(Saddle.id)).scalar_one())
    assert [tuple(r) for r in rows] == [(0, "new_saddle", saddle_id), (1, "duplicate", saddle_id),
                                        (2, "task_failed", None)]
    assert ctx.summary.failed_attempts == 1 and ctx.summary.done == 2
    db.dispose()


def test_fallback_commit_sends_a_climb_back_when_its_batch_saddle_is_not_stored(sqlite_url):
    db = open_db(sqlite_url, create=True)
    run_id = make_run(db, n_strings=2, max_attempts=1)
    ctx = _context(db, run_id)
    a, b = db.write(claim_tasks, run_id, "A", 30.0, limit=2)
    items = [Finished(a, ClimbRecord(outcome="converged", saddle=_saddle_record()), path=("bad",)),
             Finished(b, ClimbRecord(outcome="duplicate", status="known_saddle"), same_as=0)]
    ctx.commit_and_claim(items, [], 0, False)
    states = db.read(lambda s: dict(s.execute(select(Task.string_index, Task.state)).all()))
    assert states == {0: "failed", 1: "todo"}  # b is recomputed later
    assert ctx.summary.released == 1
    db.dispose()


# -- PostgreSQL behind a proxy that cuts every connection for 30 s -----------------------------------
class CuttingProxy:
    """A TCP proxy on 127.0.0.1 (an ephemeral port) to ``host:port``, run by an asyncio loop in a thread.
    :meth:`cut` closes every open connection and refuses new ones for ``seconds``."""

    def __init__(self, host: str, port: int) -> None:
        self.host, self.port_to = host, port
        self.loop = asyncio.new_event_loop()
        self.pairs: set = set()
        self.cut_until = 0.0
        self.cut_connections = self.refused = 0
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)

    def __enter__(self):
        self.thread.start()
        self.server = asyncio.run_coroutine_threadsafe(
            asyncio.start_server(self._handle, "127.0.0.1", 0), self.loop).result(10)
        self.port = self.server.sockets[0].getsockname()[1]
        return self

    def __exit__(self, *exc):
        async def close():
            self.server.close()
            for pair in list(self.pairs):
                for w in pair:
                    w.transport.abort()

        asyncio.run_coroutine_threadsafe(close(), self.loop).result(10)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(10)

    async def _handle(self, reader, writer):
        if time.monotonic() < self.cut_until:
            self.refused += 1
            writer.transport.abort()
            return
        try:
            up_reader, up_writer = await asyncio.open_connection(self.host, self.port_to)
        except OSError:
            writer.transport.abort()
            return
        pair = (writer, up_writer)
        self.pairs.add(pair)

        async def pipe(src, dst):
            try:
                while data := await src.read(1 << 16):
                    dst.write(data)
                    await dst.drain()
            except (ConnectionError, OSError):
                pass
            finally:
                dst.transport.abort()

        await asyncio.gather(pipe(reader, up_writer), pipe(up_reader, writer))
        self.pairs.discard(pair)

    def cut(self, seconds: float) -> None:
        def now():
            self.cut_until = time.monotonic() + seconds
            self.cut_connections += len(self.pairs)
            for pair in list(self.pairs):
                for w in pair:
                    w.transport.abort()

        self.loop.call_soon_threadsafe(now)


@pytest.mark.slow
@pytest.mark.postgres
def test_explore_rides_out_a_30_s_cut_of_every_connection(pg_url):
    outage_s = 30.0
    url = make_url(pg_url)
    params = HSMParams(n_strings=48)  # 196 tasks (4 minima, 4 saddles: the analytic count, test_explore.py)
    db = open_db(pg_url, create=True)
    with CuttingProxy(url.host, url.port or 5432) as proxy:
        proxied = url.set(host="127.0.0.1", port=proxy.port).render_as_string(hide_password=False)
        run_id = prepare_run(db, get_system("paper2d"), params)

        def cut_mid_run():  # through the direct URL: once a fifth of the tasks are done, cut for 30 s
            deadline = time.monotonic() + 300
            while time.monotonic() < deadline:
                done = db.read(lambda s: s.execute(text("SELECT count(*) FROM tasks WHERE state = 'done'")).scalar())
                if done >= 40:
                    proxy.cut(outage_s)
                    return
                time.sleep(0.05)

        cutter = threading.Thread(target=cut_mid_run, daemon=True)
        cutter.start()
        t0 = time.monotonic()
        result = explore(proxied, get_system("paper2d"), params, workers=2, run_id=run_id, db_retry_s=120.0)
        wall = time.monotonic() - t0
        cutter.join(10)

    def facts(s):
        tasks = s.execute(select(Task.state)).scalars().all()
        attempts = s.execute(select(StringAttempt.minimum_id, StringAttempt.string_index)).all()
        minima = s.execute(select(Minimum.explore_state, Minimum.coords)).all()
        saddles = s.execute(select(Saddle.descent_state, Saddle.coords)).all()
        return tasks, attempts, minima, saddles

    tasks, attempts, minima, saddles = db.read(facts)
    db.dispose()
    ridden = sum(s.db_outages for s in result.summaries)
    print(f"\noutage: cut {proxy.cut_connections} connections, refused {proxy.refused} during {outage_s:.0f} s; "
          f"workers rode out {ridden} failed attempts; run {wall:.0f} s, {len(tasks)} tasks")
    assert proxy.cut_connections > 0 and proxy.refused > 0  # the outage hit a live run
    assert ridden > 0 and len(result.summaries) == 2  # both workers lived through it and reported
    assert wall > outage_s
    assert result.finished and result.status["tasks"]["failed"] == 0
    assert all(st == "done" for st in tasks)
    assert all(st == "explored" for st, _ in minima) and all(st == "done" for st, _ in saddles)
    assert len(attempts) == len(set(attempts)) == len(minima) * params.n_strings  # every string once
    assert (len(minima), len(saddles)) == (4, 4)
    assert _pairwise_min([np.frombuffer(c) for _, c in minima]) > params.tol_min
    assert _pairwise_min([np.frombuffer(c) for _, c in saddles]) > params.tol_sad


def test_a_worker_registration_retried_after_a_lost_acknowledgement_is_a_no_op(db_url):
    from hydra_db.store.models import Worker
    from hydra_db.store.queue import register_worker

    db = open_db(db_url, create=True)
    run_id = make_run(db)
    for _ in range(2):
        db.write(register_worker, "w-1", run_id, "host", 123)
    assert db.read(lambda s: s.execute(select(Worker.id, Worker.pid)).all()) == [("w-1", 123)]
    db.dispose()

"""Riding out a database that goes away: a PostgreSQL restart, a dropped link, a full disk that recovers.

``Database.write`` already retries a transaction a few times within seconds (lock waits, serialization
failures, a connection the server dropped). An outage lasts longer: :func:`ride_out` keeps retrying a unit
of work whose failure is an *outage* (:func:`is_outage`: the server is unreachable, shutting down or out of
space; SQLite's disk is full or failing) with exponential backoff, for up to ``retry_s`` seconds counted from
the first failure, then raises :class:`DatabaseUnavailable`. Any other error (a bug, a constraint violation)
is raised at once.

A retried write must be safe to run again after a commit whose acknowledgement was lost: the queue's
completion is idempotent on the lease tokens (``queue.fence_done_many``) and a worker adopts the tasks its
lost claim took (``queue.adopt_orphans``), so nothing is committed twice and no claimed task is orphaned.
"""

from __future__ import annotations

import math
import random
import sqlite3
import time
from typing import Callable, TypeVar

from sqlalchemy.exc import DBAPIError, InterfaceError, OperationalError

from ..errors import EXIT_TEMPFAIL, HydraInputError

T = TypeVar("T")

DEFAULT_DB_RETRY_S = 600.0
MAX_DB_RETRY_S = 7 * 86400.0  # a week: bounded, and far beyond any maintenance window
FIRST_BACKOFF_S = 0.2
MAX_BACKOFF_S = 5.0  # a recovered server is noticed within this

# PostgreSQL SQLSTATE classes of an outage: 08 connection exception, 53 insufficient resources (disk full,
# out of memory, too many connections), 57 operator intervention (admin shutdown, cannot connect now: the
# server is starting), 58 system error (I/O error)
_PG_OUTAGE_CLASSES = ("08", "53", "57", "58")
_SQLITE_OUTAGE_WORDS = ("disk is full", "disk i/o error", "unable to open database file", "locked", "busy")


class DatabaseUnavailable(RuntimeError):
    """The database stayed unreachable for longer than ``--db-retry-s``."""

    exit_status = EXIT_TEMPFAIL


def check_db_retry_s(retry_s: float) -> None:
    """``--db-retry-s`` must be a finite number of seconds in [0, MAX_DB_RETRY_S]."""
    if not (isinstance(retry_s, (int, float)) and not isinstance(retry_s, bool) and math.isfinite(retry_s)
            and 0 <= retry_s <= MAX_DB_RETRY_S):
        raise HydraInputError(f"--db-retry-s must be between 0 and {MAX_DB_RETRY_S:g} seconds, got {retry_s!r}")


def is_outage(exc: BaseException) -> bool:
    """Whether ``exc`` means the database is (for now) unreachable or unable to write, not that the work is
    wrong."""
    if not isinstance(exc, (OperationalError, InterfaceError, DBAPIError)):
        return False
    if getattr(exc, "connection_invalidated", False):
        return True
    orig = getattr(exc, "orig", None)
    if isinstance(orig, sqlite3.Error):
        msg = str(orig).lower()
        return any(word in msg for word in _SQLITE_OUTAGE_WORDS)
    sqlstate = getattr(orig, "sqlstate", None)
    if sqlstate is None:  # psycopg: no server answer at all (connection refused, reset, timed out)
        return isinstance(exc, (OperationalError, InterfaceError))
    return str(sqlstate)[:2] in _PG_OUTAGE_CLASSES


def ride_out(call: Callable[[int], T], retry_s: float, *, sleep: Callable[[float], None] = time.sleep,
             clock: Callable[[], float] = time.monotonic, on_retry: Callable[[BaseException, float], None] | None = None) -> T:
    """``call(attempt)`` (attempt 0, 1, ...) until it returns, retrying outages (:func:`is_outage`) with
    jittered exponential backoff (FIRST_BACKOFF_S doubling up to MAX_BACKOFF_S) for up to ``retry_s`` seconds
    from the first failure; then :class:`DatabaseUnavailable`. ``attempt > 0`` tells the call that an earlier
    attempt may have committed without its acknowledgement reaching us."""
    first_failure = None
    attempt = 0
    while True:
        try:
            return call(attempt)
        except Exception as exc:
            if not is_outage(exc):
                raise
            now = clock()
            first_failure = now if first_failure is None else first_failure
            waited = now - first_failure
            if waited >= retry_s:
                first = str(getattr(exc, "orig", exc)).strip().splitlines()
                raise DatabaseUnavailable(f"the database stayed unreachable for {waited:.0f} s (--db-retry-s "
                                          f"{retry_s:g}): {first[0] if first else type(exc).__name__}") from exc
            pause = min(MAX_BACKOFF_S, FIRST_BACKOFF_S * 2 ** min(attempt, 30)) * (0.5 + random.random())
            pause = min(pause, max(0.0, retry_s - waited))
            if on_retry is not None:
                on_retry(exc, pause)
            sleep(pause)
            attempt += 1


class RidingDatabase:
    """A :class:`~hydra_db.store.db.Database` whose ``write`` and ``read`` ride out outages of up to
    ``retry_s`` seconds (:func:`ride_out`); everything else is the wrapped database's. ``write_retried``
    passes ``retried=True`` to ``fn`` on a repeat attempt (an earlier one may have committed)."""

    def __init__(self, db, retry_s: float) -> None:
        check_db_retry_s(retry_s)
        self.db, self.retry_s = db, float(retry_s)
        self.outages = 0  # failed attempts ridden out

    def __getattr__(self, name):
        return getattr(self.db, name)

    def _count(self, exc, pause) -> None:
        self.outages += 1

    def write(self, fn: Callable[..., T], *args, **kwargs) -> T:
        return ride_out(lambda _: self.db.write(fn, *args, **kwargs), self.retry_s, on_retry=self._count)

    def write_retried(self, fn: Callable[..., T], *args, **kwargs) -> T:
        return ride_out(lambda attempt: self.db.write(fn, *args, retried=attempt > 0, **kwargs), self.retry_s,
                        on_retry=self._count)

    def read(self, fn: Callable[..., T], *args, **kwargs) -> T:
        return ride_out(lambda _: self.db.read(fn, *args, **kwargs), self.retry_s, on_retry=self._count)

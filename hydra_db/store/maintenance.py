"""Database maintenance behind `hydra-db db`: schema upgrades in place, the schema version, and online
backups of SQLite files.

An upgrade runs in one transaction (SQLite: ``BEGIN IMMEDIATE``; PostgreSQL: under the advisory lock that
also serializes schema creation), so it either completes or leaves the database as it was. Every refusal
(no hydra-db schema, a version newer than this code, one older than the baseline) comes before anything is
written.

A backup uses SQLite's online backup API in a single step: one read transaction copies every page, so the
snapshot is consistent while workers keep committing (in WAL mode a reader never blocks writers, and a copy
started by another connection's write is never restarted). It is written beside the output, made
self-contained (rollback journal instead of WAL), checked, and renamed over the output only when complete.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import time
from typing import Any

from sqlalchemy import text
from sqlalchemy.exc import DBAPIError, OperationalError

from ..errors import DatabaseBusy, HydraInputError
from .db import SCHEMA_LOCK_KEY, Database, HydraSchemaError, mask_url, schema_refusal, schema_state
from .migrations import (BASELINE_VERSION, HEAD_REVISION, migration_transaction, revision_id, stored_revision,
                         upgrade_connection)
from .models import SCHEMA_VERSION

def _pg_dump_advice(db: Database) -> str:
    libpq = mask_url(db.url.set(drivername="postgresql"))  # pg_dump takes the libpq form of the URL
    return ("`hydra-db db backup` copies SQLite files; for PostgreSQL use pg_dump, which takes a consistent snapshot "
            f"while workers run: pg_dump -Fc -f hydra.dump '{libpq}' (restore into an empty database with "
            "pg_restore -d 'postgresql://USER@HOST/NEWDB' hydra.dump); see README, Upgrades and backups")


def _upgradable(version: str | None, where: str) -> int:
    """The schema version as a number, or HydraSchemaError when `db upgrade` cannot start from it."""
    if version is None:
        raise HydraSchemaError(f"--db: {where} holds no hydra-db schema (no meta table); not a hydra-db database, "
                               "nothing to upgrade. Nothing was written")
    if schema_state(version) not in ("current", "upgradable"):
        raise HydraSchemaError(schema_refusal(version, where))
    return int(version)


def _refuse_live_leases(db: Database, conn, where: str) -> None:
    """Workers of the old code must not commit into a schema changing under them: refuse while a task's lease
    is live (checked once more inside the upgrade's transaction; on SQLite its write lock then keeps new
    claims out)."""
    live = conn.execute(text(f"SELECT count(*) FROM tasks WHERE state = 'running' AND lease_expires_at > {db.now_sql().text}")
                        ).scalar()
    if live:
        raise DatabaseBusy(f"--db: {where} has {live} task(s) leased by running workers; stop them (SIGTERM releases "
                              "their tasks) or wait until their leases expire, then upgrade. Nothing was written")


def upgrade_database(url: str) -> tuple[int, int]:
    """Bring the database at ``url`` to this code's schema version in place; returns (from, to)."""
    db = Database(url, create=False, write=True, check_schema=False)
    where = mask_url(db.url)
    try:
        with db.reader.connect() as conn:  # refusals come from a read: nothing written, not even the WAL switch
            before = _upgradable(db.stored_version(conn), where)
            if before < SCHEMA_VERSION:
                _refuse_live_leases(db, conn, where)
            conn.rollback()
        if before == SCHEMA_VERSION:
            return before, before
        with migration_transaction(db.writer) as conn:
            if not db.is_sqlite:
                conn.execute(text(f"SELECT pg_advisory_xact_lock({SCHEMA_LOCK_KEY})"))
            before = _upgradable(db.stored_version(conn), where)  # again under the lock: another upgrade may have run
            if before < SCHEMA_VERSION:
                _refuse_live_leases(db, conn, where)
                upgrade_connection(conn, before)
        return before, SCHEMA_VERSION
    except (OperationalError, DBAPIError) as exc:
        raise db.connect_error(exc) from None
    finally:
        db.dispose()


def describe_database(url: str) -> dict[str, Any]:
    """Schema version and Alembic revision of the database, against this code's head."""
    db = Database(url, create=False, write=False, check_schema=False)
    where = mask_url(db.url)
    try:
        version = db.stored_version()
        if version is None:
            raise HydraSchemaError(f"--db: {where} holds no hydra-db schema (no meta table); not a hydra-db database")
        with db.reader.connect() as conn:
            revision = stored_revision(conn)
            conn.rollback()
    except (OperationalError, DBAPIError) as exc:
        raise db.connect_error(exc) from None
    finally:
        db.dispose()
    state = {"current": "up to date", "upgradable": "needs `hydra-db db upgrade`",
             "newer": "newer than this hydra-db: use a newer hydra-db",
             "too old": f"older than in-place upgrades (they start at version {BASELINE_VERSION})",
             "foreign": "not a hydra-db schema version"}[schema_state(version)]
    return {"database": where, "schema_version": version, "revision": revision,
            "code_schema_version": SCHEMA_VERSION, "code_head": HEAD_REVISION, "state": state,
            "baseline_revision": revision_id(BASELINE_VERSION)}


def _check_output(output: str, source: str, force: bool) -> str:
    out = os.path.abspath(output)
    directory = os.path.dirname(out)
    if not os.path.isdir(directory):
        raise HydraInputError(f"-o: directory {directory!r} does not exist")
    if os.path.isdir(out):
        raise HydraInputError(f"-o: {out!r} is a directory; give a file name")
    if os.path.exists(out):
        if os.path.samefile(out, source):
            raise HydraInputError(f"-o: {out!r} is the database being backed up")
        if not force:
            raise HydraInputError(f"-o: {out!r} exists; give --force to replace it. Nothing was written")
    for suffix in ("-wal", "-shm", "-journal"):
        if os.path.exists(out + suffix):
            raise HydraInputError(f"-o: {out + suffix!r} exists: {out!r} is an SQLite database in use (or not closed "
                                  "cleanly); choose another file. Nothing was written")
    if not os.access(directory, os.W_OK):
        raise HydraInputError(f"-o: directory {directory!r} is not writable")
    return out


def _fsync(path: str) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def backup_database(url: str, output: str, *, force: bool = False) -> dict[str, Any]:
    """A consistent snapshot of the live SQLite database at ``url`` in the file ``output``."""
    import sqlite3

    db = Database(url, create=False, write=False, check_schema=False)
    try:
        if not db.is_sqlite:
            raise HydraInputError(_pg_dump_advice(db))
        where = mask_url(db.url)
        version = db.stored_version()
        if version is None:
            raise HydraSchemaError(f"--db: {where} holds no hydra-db schema (no meta table); not a hydra-db database")
        out = _check_output(output, db.path, force)
        fd, partial = tempfile.mkstemp(prefix=f".{os.path.basename(out)}.", suffix=".partial", dir=os.path.dirname(out))
        os.close(fd)
        started = time.perf_counter()
        try:
            raw = db.reader.raw_connection()  # busy_timeout set: waits out a recovery's exclusive lock
            target = sqlite3.connect(partial, isolation_level=None)
            try:
                raw.driver_connection.backup(target, pages=-1)  # every page in one step: one read snapshot
                target.execute("PRAGMA journal_mode = DELETE")  # one self-contained file
                check = target.execute("PRAGMA quick_check").fetchone()[0]
                pages = target.execute("PRAGMA page_count").fetchone()[0]
            finally:
                target.close()
                raw.close()
            if check != "ok":
                raise HydraInputError(f"--db: the snapshot of {where} failed SQLite's quick_check ({check}); "
                                      "nothing was written to -o")
            _fsync(partial)
            os.replace(partial, out)
            _fsync(os.path.dirname(out))
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(partial)
            raise
        return {"output": out, "schema_version": version, "pages": pages, "bytes": os.path.getsize(out),
                "seconds": time.perf_counter() - started}
    except (OperationalError, DBAPIError, sqlite3.DatabaseError) as exc:
        raise db.connect_error(exc) from None
    finally:
        db.dispose()


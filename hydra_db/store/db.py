"""Opening a hydra-db database: engines per backend, schema-version check, transactions with retries.

A database of another schema version is refused at open with nothing written; an older one (from schema
version 2 on) with the advice to run ``hydra-db db upgrade`` (hydra_db.store.maintenance, migrations/). New
databases are created from the models and stamped with the migrations' head revision. SQLite must be at
least 3.35 (RETURNING).

SQLite (one host): WAL journal, ``busy_timeout`` on every connection, and every transaction on the
*writer* engine starts with ``BEGIN IMMEDIATE`` (emitted from SQLAlchemy's connect/begin events, with the
driver's legacy transaction handling switched off). That takes the write lock before the first read, so a
dedup check and its insert can never interleave with another writer, and the lock wait honours
``busy_timeout`` (a deferred BEGIN upgrading to a write lock fails at once with "database is locked").
The *reader* engine uses plain deferred transactions; long reads must be paged (a read snapshot pins the
WAL). SQLite files on network or FUSE filesystems are refused: WAL needs shared memory on one host.

PostgreSQL: READ COMMITTED; the dedup insert takes ``pg_advisory_xact_lock`` on energy bins (dedup.py)
and the queue claims with ``FOR UPDATE SKIP LOCKED`` (queue.py). Serialization failures (40001) and
deadlocks (40P01) are retried by :meth:`Database.write`.

Engines are created per process (after spawn); nothing here is module-level state.
"""

from __future__ import annotations

import contextlib
import os
import random
import sqlite3
import time
from typing import Any, Callable, Iterator, TypeVar

from sqlalchemy import create_engine, event, inspect, select, text
from sqlalchemy.engine import URL, Engine, make_url
from sqlalchemy.exc import ArgumentError, DBAPIError, NoSuchModuleError, OperationalError
from sqlalchemy.orm import Session

from ..errors import EXIT_FAILURE, DatabaseUnreachable, HydraInputError
from .migrations import BASELINE_VERSION, stamp_head
from .models import SCHEMA_VERSION, Base, Meta
from .statements import build as build_statements

T = TypeVar("T")

# Filesystems on which SQLite's WAL (shared-memory index, POSIX locks) is unsafe or unsupported.
REFUSED_FS_PREFIXES = ("nfs", "cifs", "smb", "fuse", "lustre", "gpfs", "9p", "afs", "ceph", "glusterfs")
SQLITE_BUSY_TIMEOUT_MS = 60_000
MIN_SQLITE_VERSION = (3, 35, 0)  # RETURNING (the queue's claims) and ALTER TABLE DROP COLUMN
SCHEMA_LOCK_KEY = 7263001  # PostgreSQL advisory lock that serializes schema creation and upgrades
WRITE_RETRIES = 12


class HydraSchemaError(HydraInputError):
    """The database holds another schema version, or is not a hydra-db database."""

    exit_status = EXIT_FAILURE  # the database, not the command line, is what must change


class DatabaseNotCreated(HydraSchemaError):
    """No hydra-db database at the URL yet: a missing SQLite file, or a database without hydra-db tables."""


def _unescape_mount(field: str) -> str:
    # /proc/mounts escapes space, tab, newline and backslash as octal (\040 ...)
    out, i = [], 0
    while i < len(field):
        if field[i] == "\\" and i + 3 < len(field) + 1 and field[i + 1 : i + 4].isdigit():
            out.append(chr(int(field[i + 1 : i + 4], 8)))
            i += 4
        else:
            out.append(field[i])
            i += 1
    return "".join(out)


def filesystem_type(path: str, mounts_path: str = "/proc/mounts") -> str | None:
    """Type of the filesystem holding ``path`` (longest matching mount point in ``mounts_path``)."""
    real = os.path.realpath(path)
    best, best_type = "", None
    try:
        with open(mounts_path) as fh:
            lines = fh.read().splitlines()
    except OSError:
        return None
    for line in lines:
        parts = line.split()
        if len(parts) < 3:
            continue
        mount, fstype = _unescape_mount(parts[1]), parts[2]
        prefix = mount.rstrip("/") + "/"
        if (real == mount or real.startswith(prefix) or mount == "/") and len(mount) >= len(best):
            best, best_type = mount, fstype
    return best_type


def check_sqlite_version(version: str | None = None) -> None:
    """Refuse an SQLite library older than MIN_SQLITE_VERSION (the queue's statements need RETURNING)."""
    version = version or sqlite3.sqlite_version
    if tuple(int(part) for part in version.split(".")[:3]) < MIN_SQLITE_VERSION:
        need = ".".join(map(str, MIN_SQLITE_VERSION))
        raise HydraInputError(
            f"--db: this Python's SQLite library is version {version}; hydra-db needs SQLite >= {need} "
            "(for UPDATE ... RETURNING). Use a Python built with a newer SQLite (e.g. python.org or conda builds), "
            "or PostgreSQL"
        )


def schema_state(version: str) -> str:
    """How this code stands to a database at schema ``version``: ``current``, ``upgradable`` (older, from
    BASELINE_VERSION on), ``newer``, ``too old`` (before the baseline) or ``foreign`` (not a version number)."""
    if version == str(SCHEMA_VERSION):
        return "current"
    try:
        number = int(version)
    except ValueError:
        return "foreign"
    if number > SCHEMA_VERSION:
        return "newer"
    return "upgradable" if number >= BASELINE_VERSION else "too old"


def schema_refusal(version: str, where: str) -> str | None:
    """Why a database at schema ``version`` cannot be opened by this code (None: it can)."""
    head = f"--db: {where} has schema version {version}"
    return {
        "current": None,
        "foreign": f"{head}, which no hydra-db wrote; not a hydra-db database. Nothing was written",
        "newer": f"{head}, newer than this hydra-db's ({SCHEMA_VERSION}); use a newer hydra-db. Nothing was written",
        "too old": (f"{head}, older than in-place upgrades (they start at version {BASELINE_VERSION}); keep using "
                    "the hydra-db that created it, or explore again into a new database. Nothing was written"),
        "upgradable": (f"{head}, older than this hydra-db's ({SCHEMA_VERSION}). Upgrade it in place with "
                       "`hydra-db db upgrade --db URL` (stop its workers first; `hydra-db db backup` copies an "
                       "SQLite file). Nothing was written"),
    }[schema_state(version)]


def _writable(path: str) -> bool:
    return os.access(path, os.W_OK) and bool(os.stat(path).st_mode & 0o222)


def check_sqlite_location(path: str, *, write: bool, create: bool, mounts_path: str = "/proc/mounts") -> None:
    """Refuse SQLite files on network/FUSE filesystems, missing directories and unwritable files."""
    directory = os.path.dirname(os.path.abspath(path)) or "."
    if not os.path.isdir(directory):
        raise HydraInputError(f"--db: directory {directory!r} of the SQLite file does not exist")
    fstype = filesystem_type(directory, mounts_path)
    if fstype and fstype.lower().startswith(REFUSED_FS_PREFIXES):
        raise HydraInputError(
            f"--db: {path!r} is on a {fstype} filesystem; SQLite (WAL) needs a local disk on one host. "
            "Put the file on a local filesystem, or use PostgreSQL (postgresql+psycopg://...) across machines"
        )
    exists = os.path.exists(path)
    if not exists and not create:
        raise DatabaseNotCreated(f"--db: SQLite file {path!r} does not exist (create it with `hydra-db init` or `explore`)")
    if write:
        # A file without write permission bits counts as read-only even for root, who could write it anyway:
        # someone marked it so on purpose.
        if exists and not _writable(path):
            raise HydraInputError(f"--db: SQLite file {path!r} is read-only; a worker must be able to write it")
        # WAL creates -wal and -shm files next to the database
        if not _writable(directory):
            raise HydraInputError(f"--db: directory {directory!r} is not writable (SQLite needs its -wal/-shm files there)")


def _sqlite_events(engine: Engine, immediate: bool) -> None:
    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn, _record):
        # Take transaction control away from the sqlite3 module (its legacy mode never BEGINs on SELECT).
        dbapi_conn.isolation_level = None
        cur = dbapi_conn.cursor()
        cur.execute(f"PRAGMA busy_timeout = {SQLITE_BUSY_TIMEOUT_MS}")
        cur.execute("PRAGMA foreign_keys = ON")
        if immediate:
            cur.execute("PRAGMA journal_mode = WAL")
            cur.execute("PRAGMA synchronous = NORMAL")
            # Checkpoints (which fsync) mostly run from `explore`'s monitor, off the workers' commit path;
            # a worker checkpoints only once the WAL passes ~40 MB.
            cur.execute("PRAGMA wal_autocheckpoint = 10000")
        cur.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn):
        conn.exec_driver_sql("BEGIN IMMEDIATE" if immediate else "BEGIN")


_NEVER_PREPARED = 2**62  # psycopg's prepare_threshold: executions before it prepares a statement by itself


def _postgres_events(engine: Engine) -> None:
    from . import pg_arrays  # (psycopg's module: PostgreSQL only)

    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn, _record):
        # Commits return before their WAL record is flushed (the flush follows within wal_writer_delay).
        # A *server* crash can then forget the last fraction of a second of commits, never half of one:
        # a forgotten completion leaves its task leased, the lease expires and the task is redone. That
        # at-least-once-with-fencing behaviour is what the queue already guarantees, and it removes one
        # fsync per claim and per completion (about 10 ms each on this machine's disk).
        cur = dbapi_conn.cursor()
        cur.execute("SET synchronous_commit TO OFF")
        # The hot path's prebuilt statements (statements.send) are prepared at their first execution and
        # planned once, generically: a worker's connection then parses and plans each of them once instead
        # of on every one of its first ~10 executions (psycopg prepares after 5, PostgreSQL plans the first 5
        # executions of a prepared statement for their parameters), 30-40 % of the server's time on a
        # paper24 run. Their plans do not depend on the values (index lookups by id, run or energy range).
        # Nothing else is prepared (a threshold never reached; None would refuse prepare=True too), so no
        # other query gets a generic plan.
        cur.execute("SET plan_cache_mode TO force_generic_plan")
        cur.close()
        dbapi_conn.commit()
        dbapi_conn.prepare_threshold = _NEVER_PREPARED
        pg_arrays.register(dbapi_conn.adapters)  # the raw statements' array parameters (statements._send_raw)


def is_retryable(exc: BaseException) -> bool:
    """Serialization failure / deadlock (PostgreSQL), a dropped connection, or a lock wait that ran out
    (SQLite)."""
    if getattr(exc, "connection_invalidated", False):
        return True
    orig = getattr(exc, "orig", exc)
    if getattr(orig, "sqlstate", None) in ("40001", "40P01"):
        return True
    if isinstance(orig, sqlite3.OperationalError):
        msg = str(orig).lower()
        return "locked" in msg or "busy" in msg
    return False


def mask_url(url: URL) -> str:
    return url.render_as_string(hide_password=True)


class Database:
    """A writer engine and a reader engine on one URL, plus the schema check.

    Use :meth:`write` for a unit of work (retried on transient lock/serialization errors, so the function
    must only touch the session) and :meth:`read` for a short read transaction.
    """

    def __init__(self, url: str | URL, *, create: bool = False, write: bool = True,
                 mounts_path: str = "/proc/mounts", pool_size: int = 5, check_schema: bool = True) -> None:
        try:
            self.url = make_url(url)
        except (ArgumentError, ValueError) as exc:
            raise HydraInputError(f"--db: {url!r} is not a database URL ({exc}); e.g. sqlite:///hydra.db") from None
        self.backend = self.url.get_backend_name()
        if self.backend not in ("sqlite", "postgresql"):
            raise HydraInputError(f"--db: backend {self.backend!r} is not supported; use sqlite:/// or postgresql+psycopg://")
        self.is_sqlite = self.backend == "sqlite"
        self._write = write
        try:
            if self.is_sqlite:
                path = self.url.database
                if not path or path == ":memory:" or path.startswith("file:"):
                    raise HydraInputError("--db: give an SQLite file path (sqlite:///path.db); in-memory databases cannot be shared by workers")
                self.path = os.path.abspath(path)
                check_sqlite_version()
                check_sqlite_location(self.path, write=write, create=create, mounts_path=mounts_path)
                args = {"check_same_thread": False, "timeout": SQLITE_BUSY_TIMEOUT_MS / 1000}
                self.writer = create_engine(self.url.set(database=self.path), connect_args=args, pool_size=pool_size)
                self.reader = create_engine(self.url.set(database=self.path), connect_args=args, pool_size=pool_size)
                _sqlite_events(self.writer, immediate=True)
                _sqlite_events(self.reader, immediate=False)
            else:
                self.path = None
                args = {"connect_timeout": 10}
                # no pre-ping (one more round trip per transaction): a connection the server dropped fails its
                # transaction, SQLAlchemy invalidates it and Database.write retries on a fresh one
                self.writer = create_engine(self.url, connect_args=args, pool_size=pool_size, pool_recycle=600)
                self.reader = self.writer
                _postgres_events(self.writer)
        except NoSuchModuleError as exc:
            raise HydraInputError(f"--db: no driver for {mask_url(self.url)} ({exc}); for PostgreSQL install psycopg") from None
        # read transactions are READ ONLY on PostgreSQL (BEGIN READ ONLY, no extra round trip), so a read path
        # cannot write whatever code path it takes (the service's routes, `status`, a worker's checks)
        self._read_engine = self.reader if self.is_sqlite else self.reader.execution_options(postgresql_readonly=True)
        # the hot path's prebuilt SQL (statements.build, memoized per process), compiled now rather than inside
        # a worker's first write transaction, which would hold its locks for those 5-15 ms
        build_statements(self.backend)
        if check_schema:
            self._check_schema(create=create)

    # -- schema --------------------------------------------------------------------------------
    def connect_error(self, exc: Exception) -> DatabaseUnreachable:
        first = str(getattr(exc, "orig", exc)).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        return DatabaseUnreachable(f"--db: cannot open database {mask_url(self.url)}: {first}")

    def stored_version(self, conn=None) -> str | None:
        """``meta.schema_version`` (None: an empty database; HydraSchemaError: someone else's tables). Read on
        ``conn`` when given (inside its transaction), else in a short read transaction."""
        if conn is not None:
            return self._version_on(conn)
        try:
            with self.reader.connect() as conn:
                version = self._version_on(conn)
                conn.rollback()
                return version
        except (OperationalError, DBAPIError) as exc:
            raise self.connect_error(exc) from None

    def _version_on(self, conn) -> str | None:
        tables = set(inspect(conn).get_table_names())
        if "meta" not in tables:
            if tables & set(Base.metadata.tables):
                raise HydraSchemaError(f"--db: {mask_url(self.url)} has hydra-like tables but no meta table; not a hydra-db database")
            return None
        return conn.execute(select(Meta.value).where(Meta.key == "schema_version")).scalar()

    def _check_schema(self, create: bool) -> None:
        version = self.stored_version()
        if version is None:
            if not create:
                self.dispose()
                raise DatabaseNotCreated(f"--db: {mask_url(self.url)} holds no hydra-db schema; create it with `hydra-db init --db URL`")
            try:
                with self.writer.begin() as conn:
                    if not self.is_sqlite:
                        conn.execute(text(f"SELECT pg_advisory_xact_lock({SCHEMA_LOCK_KEY})"))  # serialize concurrent creates
                    Base.metadata.create_all(conn)
                    have = conn.execute(select(Meta.value).where(Meta.key == "schema_version")).scalar()
                    if have is None:
                        conn.execute(Meta.__table__.insert().values(key="schema_version", value=str(SCHEMA_VERSION)))
                        stamp_head(conn)
                        version = str(SCHEMA_VERSION)
                    else:
                        version = have
            except (OperationalError, DBAPIError) as exc:
                raise self.connect_error(exc) from None
        refusal = schema_refusal(version, mask_url(self.url))
        if refusal:
            self.dispose()
            raise HydraSchemaError(refusal)

    # -- transactions ----------------------------------------------------------------------------
    def write(self, fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
        """Run ``fn(session, *args, **kwargs)`` in one write transaction, committed on return; retried on
        transient lock/serialization errors with jittered backoff."""
        for attempt in range(WRITE_RETRIES):
            try:
                with Session(self.writer, expire_on_commit=False) as session, session.begin():
                    return fn(session, *args, **kwargs)
            except (OperationalError, DBAPIError) as exc:
                if attempt + 1 < WRITE_RETRIES and is_retryable(exc):
                    time.sleep(min(2.0, 0.01 * 2**attempt) * (0.5 + random.random()))
                    continue
                raise
        raise AssertionError("unreachable")

    def read(self, fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
        """Run ``fn(session, ...)`` in one short read transaction (rolled back on exit)."""
        for attempt in range(WRITE_RETRIES):
            try:
                # close() ends the transaction and detaches loaded objects without expiring them
                with Session(self._read_engine, expire_on_commit=False) as session:
                    return fn(session, *args, **kwargs)
            except (OperationalError, DBAPIError) as exc:
                if attempt + 1 < WRITE_RETRIES and is_retryable(exc):
                    time.sleep(min(2.0, 0.01 * 2**attempt) * (0.5 + random.random()))
                    continue
                raise
        raise AssertionError("unreachable")

    @contextlib.contextmanager
    def write_session(self) -> Iterator[Session]:
        """One write transaction without retries (for tests and one-off maintenance)."""
        with Session(self.writer, expire_on_commit=False) as session, session.begin():
            yield session

    def checkpoint(self) -> None:
        """SQLite: a PASSIVE WAL checkpoint outside any transaction (never waits for writers; best effort)."""
        if not self.is_sqlite:
            return
        raw = self.writer.raw_connection()
        try:
            raw.driver_connection.execute("PRAGMA wal_checkpoint(PASSIVE)").fetchall()
        except sqlite3.Error:
            pass  # busy or locked: the next one (or sqlite's autocheckpoint) will do it
        finally:
            raw.close()

    def now_sql(self):
        """SQL expression for the database clock in float epoch seconds."""
        if self.is_sqlite:
            return text("((julianday('now') - 2440587.5) * 86400.0)")
        return text("extract(epoch from clock_timestamp())::float8")

    def dispose(self) -> None:
        self.writer.dispose()
        if self.reader is not self.writer:
            self.reader.dispose()


def open_db(url: str, *, create: bool = False, write: bool = True, mounts_path: str = "/proc/mounts") -> Database:
    """Open (and with ``create`` initialise) a hydra-db database; raises HydraInputError with nothing written
    on an unreachable URL, a foreign schema version, or an unusable SQLite location."""
    return Database(url, create=create, write=write, mounts_path=mounts_path)


def db_now(session: Session) -> float:
    """The database clock (epoch seconds)."""
    dialect = session.get_bind().dialect.name
    sql = "SELECT (julianday('now') - 2440587.5) * 86400.0" if dialect == "sqlite" else "SELECT extract(epoch from clock_timestamp())::float8"
    return float(session.execute(text(sql)).scalar())

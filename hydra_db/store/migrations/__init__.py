"""Schema migrations (Alembic), shipped with the package.

Every schema change ships as a migration: a script in ``versions/`` whose revision id is the new
``SCHEMA_VERSION`` written as four digits (``revision_id``) and which also writes that number to
``meta.schema_version`` (so an older hydra-db refuses the upgraded database with a clear message). New
databases are created from the models (``Base.metadata.create_all``) and stamped with the head revision;
``tests/integration/test_migrations.py`` checks that an upgraded database has exactly the schema of a new
one.

Revision 0002 is the baseline: the schema of version 2, the last one before migrations, which databases
written then carry as ``meta.schema_version = 2`` without an ``alembic_version`` table. ``upgrade`` stamps
such a database with 0002 before it migrates.

SQLite cannot alter a table's constraints: a migration rebuilds the table (Alembic batch mode: create a copy,
copy the rows, drop the old table, rename the copy). Dropping a table with foreign keys on would delete, by
``ON DELETE CASCADE``, every row that references it, so migrations run in :func:`migration_transaction`, which
turns them off for the transaction and checks them all before it commits.

Alembic is imported only here, and only when a database is created or upgraded.
"""

from __future__ import annotations

import contextlib
import os
from typing import Any, Iterator

from ..models import SCHEMA_VERSION

MIGRATIONS_DIR = os.path.dirname(os.path.abspath(__file__))
BASELINE_VERSION = 2  # the first schema version that can be upgraded in place


def revision_id(version: int) -> str:
    """Alembic revision id of schema version ``version``."""
    return f"{version:04d}"


HEAD_REVISION = revision_id(SCHEMA_VERSION)


def set_schema_version(version: int) -> None:
    """Inside a migration script: record ``version`` in ``meta`` (what every hydra-db checks at open)."""
    import sqlalchemy as sa
    from alembic import op

    meta = sa.table("meta", sa.column("key", sa.String), sa.column("value", sa.Text))
    op.execute(meta.update().where(meta.c.key == "schema_version").values(value=str(version)))


def _config(connection: Any):
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", MIGRATIONS_DIR)
    cfg.attributes["connection"] = connection  # env.py migrates on this connection, inside its transaction
    return cfg


def script_head() -> str:
    """The head revision of the scripts in ``versions/`` (must equal HEAD_REVISION)."""
    from alembic.script import ScriptDirectory

    return ScriptDirectory(MIGRATIONS_DIR).get_current_head()


def stored_revision(connection: Any) -> str | None:
    """The Alembic revision recorded in the database (None: no ``alembic_version`` table)."""
    from alembic.runtime.migration import MigrationContext

    return MigrationContext.configure(connection).get_current_revision()


def stamp_head(connection: Any) -> None:
    """Record the head revision in a database just created from the models."""
    from alembic.runtime.migration import MigrationContext
    from alembic.script import ScriptDirectory

    MigrationContext.configure(connection).stamp(ScriptDirectory(MIGRATIONS_DIR), HEAD_REVISION)


@contextlib.contextmanager
def migration_transaction(engine: Any) -> Iterator[Any]:
    """A connection of ``engine`` inside one transaction, committed when the block ends without an error. On
    SQLite, foreign keys are off for the transaction (a table rebuild must not cascade; the pragma only takes
    effect outside a transaction) and every foreign key is checked before the commit."""
    with engine.connect() as connection:
        sqlite = connection.dialect.name == "sqlite"
        if sqlite:
            connection.connection.driver_connection.execute("PRAGMA foreign_keys = OFF")
        try:
            with connection.begin():
                yield connection
                if sqlite:
                    broken = connection.exec_driver_sql("PRAGMA foreign_key_check").fetchall()
                    if broken:
                        raise RuntimeError(f"a migration left {len(broken)} row(s) whose foreign key points nowhere "
                                           f"(first: {tuple(broken[0])}); rolled back")
        finally:
            if sqlite:
                try:
                    connection.connection.driver_connection.execute("PRAGMA foreign_keys = ON")
                except Exception:  # (a broken connection) never back into the pool with foreign keys off
                    connection.invalidate()


def _refuse_cascading_rebuilds(connection: Any) -> None:
    if connection.dialect.name == "sqlite" and connection.exec_driver_sql("PRAGMA foreign_keys").scalar():
        raise RuntimeError("migrate SQLite inside migrations.migration_transaction: with foreign keys on, the table "
                           "rebuild of a batch migration would delete the rows that reference the table")


def upgrade_connection(connection: Any, version: int, target: str = HEAD_REVISION) -> None:
    """Migrate a database at schema ``version`` (BASELINE_VERSION <= version) to ``target``, on
    ``connection`` and inside its open transaction (:func:`migration_transaction`; the caller commits)."""
    from alembic import command

    _refuse_cascading_rebuilds(connection)
    cfg = _config(connection)
    if stored_revision(connection) is None:
        command.stamp(cfg, revision_id(version))  # a version-2 database from before migrations
    command.upgrade(cfg, target)


def downgrade_connection(connection: Any, target: str) -> None:
    """Migrate back to revision ``target`` (tests build older databases this way), inside
    :func:`migration_transaction`."""
    from alembic import command

    _refuse_cascading_rebuilds(connection)
    command.downgrade(_config(connection), target)

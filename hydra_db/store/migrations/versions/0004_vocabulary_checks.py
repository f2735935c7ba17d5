"""CHECK constraints on the columns of a closed vocabulary (issue 12): states, kinds, orders and outcomes.

Revision ID: 0004
Revises: 0003

Each such column gets ``ck_<table>_<column>``, ``column IN (...)``: the database refuses a value outside
its vocabulary. The lists are those of ``hydra_db.vocabulary`` at this revision, written out here because a
migration describes one step of the schema's history: a later change to a vocabulary is a later migration
(tests/integration/test_vocabulary.py holds the head's lists to the Enums).

A row already outside a vocabulary stops the upgrade before anything is changed, with the values named.
SQLite cannot add a constraint to a table, so each table is rebuilt (Alembic batch mode: copy, drop, rename)
with foreign keys off (``migrations.migration_transaction``); PostgreSQL adds them with ALTER TABLE, which
checks the existing rows.
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

from hydra_db.store.migrations import set_schema_version

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None

VOCABULARIES = {
    ("runs", "state"): ("running", "paused", "done"),
    ("runs", "explore_order"): ("bfs", "energy"),
    ("minima", "explore_state"): ("new", "exploring", "explored"),
    ("saddles", "descent_state"): ("pending", "done", "failed"),
    ("paths", "half"): ("climb", "descent"),
    ("string_attempts", "outcome"): ("new_saddle", "duplicate", "not_converged", "index_not_one", "runaway",
                                     "not_linked", "left_basin", "collapsed", "unjammed", "not_stationary",
                                     "zero_modes", "task_failed"),
    ("tasks", "kind"): ("climb", "descend"),
    ("tasks", "state"): ("todo", "running", "done", "failed"),
    ("workers", "state"): ("running", "stopped", "dead"),
}


def _quoted(values) -> str:
    return ", ".join(f"'{v}'" for v in values)


def _columns_by_table() -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for table, column in VOCABULARIES:
        out.setdefault(table, []).append(column)
    return out


def _refuse_values_outside_the_vocabularies() -> None:
    """Name every stored value a constraint would refuse, before any table is touched."""
    from hydra_db.store.db import HydraSchemaError

    bind = op.get_bind()
    found = []
    for (table, column), values in VOCABULARIES.items():
        rows = bind.execute(sa.text(f"SELECT {column}, count(*) FROM {table} WHERE {column} NOT IN ({_quoted(values)}) "
                                    f"GROUP BY {column} ORDER BY {column}")).all()
        found += [f"{table}.{column} = {value!r} in {n} row(s) (allowed: {', '.join(values)})" for value, n in rows]
    if found:
        raise HydraSchemaError("--db: the upgrade to schema version 4 checks the columns of a closed vocabulary, and "
                               "these rows hold other values: " + "; ".join(found) + ". Correct or delete them, then "
                               "upgrade again. The upgrade was rolled back: no table changed")


def upgrade() -> None:
    _refuse_values_outside_the_vocabularies()
    for table, columns in _columns_by_table().items():
        with op.batch_alter_table(table) as batch:
            for column in columns:
                batch.create_check_constraint(f"ck_{table}_{column}",
                                              f"{column} IN ({_quoted(VOCABULARIES[(table, column)])})")
    set_schema_version(4)


def downgrade() -> None:
    for table, columns in _columns_by_table().items():
        with op.batch_alter_table(table) as batch:
            for column in columns:
                batch.drop_constraint(f"ck_{table}_{column}", type_="check")
    set_schema_version(3)

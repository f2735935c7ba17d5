"""One vocabulary per stored column (hydra_db.vocabulary): the Enums, the models' CHECK constraints, a new
database's and a migrated database's agree, and the database refuses any other value. SQLite and PostgreSQL."""

from __future__ import annotations

import re
import shutil
import sqlite3
from pathlib import Path

import pytest
import sqlalchemy as sa
from sqlalchemy import CheckConstraint, inspect, select, text
from sqlalchemy.exc import IntegrityError

from hydra_db.cli import main
from hydra_db.store import open_db
from hydra_db.store.migrations import downgrade_connection, migration_transaction, revision_id, upgrade_connection
from hydra_db.store.models import SCHEMA_VERSION, Base
from hydra_db.vocabulary import STORED_VOCABULARIES, AttemptOutcome

FIXTURE = Path(__file__).resolve().parents[1] / "data" / "store_v2_paper2d.db"  # a version-2 database with rows
TABLES = ("runs", "minima", "saddles", "paths", "edges", "string_attempts", "tasks", "workers")  # foreign-key order
OUTSIDE = "not_a_value"


def _listed(sqltext: str) -> list[str]:
    """The quoted values of a CHECK's text: ``state IN ('a', 'b')`` as written, or PostgreSQL's
    ``((state)::text = ANY ((ARRAY['a'::character varying, ...])::text[]))``."""
    return re.findall(r"'([^']*)'", sqltext)


def _expected() -> dict[str, tuple[str, list[str]]]:
    """constraint name -> (its column, the Enum's values in order)."""
    return {f"ck_{table}_{column}": (column, [v.value for v in enum])
            for (table, column), enum in STORED_VOCABULARIES.items()}


def _database_checks(url: str) -> dict[str, tuple[str, list[str]]]:
    engine = sa.create_engine(url, poolclass=sa.pool.NullPool)
    try:
        insp = inspect(engine)
        out = {}
        for table in TABLES:
            for check in insp.get_check_constraints(table):
                column = re.match(r"\W*(\w+)", check["sqltext"]).group(1)
                out[check["name"]] = (column, _listed(check["sqltext"]))
        return out
    finally:
        engine.dispose()


def _fill_from_fixture(url: str) -> None:
    """A new database at ``url`` holding the fixture's rows (its columns; the newer ones stay NULL)."""
    open_db(url, create=True).dispose()
    source = sa.create_engine(f"sqlite:///{FIXTURE}", poolclass=sa.pool.NullPool)
    target = sa.create_engine(url, poolclass=sa.pool.NullPool)
    try:
        insp = inspect(source)
        with source.connect() as src, target.begin() as dst:
            for table in TABLES:
                t = Base.metadata.tables[table]
                cols = [t.c[c["name"]] for c in insp.get_columns(table)]
                rows = [dict(zip([c.name for c in cols], r)) for r in src.execute(select(*cols))]
                dst.execute(t.insert(), rows)
                if dst.dialect.name == "postgresql" and table != "workers":  # new rows take ids after the copied ones
                    dst.execute(text(f"SELECT setval(pg_get_serial_sequence('{table}', 'id'), "
                                     f"(SELECT max(id) FROM {table}))"))
    finally:
        source.dispose()
        target.dispose()


def _first_id(conn, table: str):
    return conn.execute(text(f"SELECT min(id) FROM {table}")).scalar()


# -- the Enums and the CHECK lists ------------------------------------------------------------------------
def test_every_stored_vocabulary_is_a_check_of_the_models_and_every_check_a_vocabulary():
    checks = {c.name: c for table in Base.metadata.tables.values() for c in table.constraints
              if isinstance(c, CheckConstraint)}
    assert {name: (re.match(r"(\w+) IN \(", str(c.sqltext)).group(1), _listed(str(c.sqltext)))
            for name, c in checks.items()} == _expected()
    for (table, column), enum in STORED_VOCABULARIES.items():
        assert checks[f"ck_{table}_{column}"].table.name == table
        assert Base.metadata.tables[table].c[column].type.length >= max(len(v) for v in enum)  # every value fits


def test_the_stored_defaults_are_in_their_vocabularies():
    for (table, column), enum in STORED_VOCABULARIES.items():
        default = Base.metadata.tables[table].c[column].default
        if default is not None:
            assert default.arg in tuple(enum), (table, column, default.arg)


def test_a_new_database_checks_the_enums(db_url):
    open_db(db_url, create=True).dispose()
    assert _database_checks(db_url) == _expected()


def test_migrating_back_and_forth_gives_the_enums_checks(db_url):
    """0004 adds exactly the head's CHECK lists (SQLite: compared as written; PostgreSQL: as the server
    normalizes them), and its downgrade removes them: the migration and the models agree on both backends."""
    open_db(db_url, create=True).dispose()
    db = open_db(db_url)
    with migration_transaction(db.writer) as conn:
        downgrade_connection(conn, revision_id(SCHEMA_VERSION - 1))
    assert _database_checks(db_url) == {}
    with migration_transaction(db.writer) as conn:
        upgrade_connection(conn, SCHEMA_VERSION - 1)
    db.dispose()
    assert _database_checks(db_url) == _expected(), "a changed vocabulary ships as a migration (models.py, docstring)"


def test_migrating_sqlite_outside_migration_transaction_is_refused(sqlite_url):
    """With foreign keys on, rebuilding ``runs`` would cascade-delete every row of the run: refused."""
    _fill_from_fixture(sqlite_url)
    db = open_db(sqlite_url)
    count = lambda s: s.execute(text("SELECT count(*) FROM string_attempts")).scalar()  # noqa: E731
    before = db.read(count)
    assert before > 0
    with pytest.raises(RuntimeError, match="migration_transaction"):
        with db.writer.begin() as conn:
            downgrade_connection(conn, revision_id(SCHEMA_VERSION - 1))
    assert db.read(count) == before
    assert _database_checks(sqlite_url) == _expected()
    db.dispose()


# -- the database refuses what is outside a vocabulary -------------------------------------------------
def _insert_attempt(conn, outcome: str, string_index: int) -> None:
    run_id, minimum_id = _first_id(conn, "runs"), _first_id(conn, "minima")
    conn.execute(text("INSERT INTO string_attempts (run_id, minimum_id, string_index, seed, outcome, status, message, "
                      "n_cuts, steps, grad_calls, wall_s) VALUES (:run, :minimum, :index, 0, :outcome, '', '', 0, 0, "
                      "0, 0.0)"), {"run": run_id, "minimum": minimum_id, "index": string_index, "outcome": outcome})


def _attempt_outside_the_vocabulary_refused(url: str) -> None:
    engine = sa.create_engine(url, poolclass=sa.pool.NullPool)
    try:
        with engine.begin() as conn:
            before = conn.execute(text("SELECT count(*) FROM string_attempts")).scalar()
            _insert_attempt(conn, AttemptOutcome.UNJAMMED, 10_000)  # the same statement with a value of the vocabulary
        for outcome in (OUTSIDE, "converged", "Duplicate", ""):  # an engine status is not an outcome; case counts
            with pytest.raises(IntegrityError, match="ck_string_attempts_outcome"):
                with engine.begin() as conn:
                    _insert_attempt(conn, outcome, 10_001)
        with engine.connect() as conn:
            assert conn.execute(text("SELECT count(*) FROM string_attempts")).scalar() == before + 1
    finally:
        engine.dispose()


def test_an_outcome_outside_the_vocabulary_is_refused_sqlite(sqlite_url):
    _fill_from_fixture(sqlite_url)
    _attempt_outside_the_vocabulary_refused(sqlite_url)


@pytest.mark.postgres
def test_an_outcome_outside_the_vocabulary_is_refused_postgres(pg_url):
    _fill_from_fixture(pg_url)
    _attempt_outside_the_vocabulary_refused(pg_url)


def test_an_outcome_outside_the_vocabulary_is_refused_after_the_upgrade(tmp_path, capsys):
    path = tmp_path / "v2.db"
    shutil.copy(FIXTURE, path)
    url = f"sqlite:///{path}"
    assert main(["db", "upgrade", "--db", url]) == 0
    capsys.readouterr()
    _attempt_outside_the_vocabulary_refused(url)


def test_every_checked_column_refuses_a_value_outside_and_takes_each_of_its_own(db_url):
    """An UPDATE of a stored row to each value of the column's Enum goes through; to any other it is refused."""
    _fill_from_fixture(db_url)
    engine = sa.create_engine(db_url, poolclass=sa.pool.NullPool)
    try:
        for (table, column), enum in STORED_VOCABULARIES.items():
            with engine.connect() as conn:
                key = conn.execute(text(f"SELECT min(id) FROM {table}")).scalar()
            assert key is not None, f"the fixture has no {table} row"
            update = text(f"UPDATE {table} SET {column} = :value WHERE id = :id")
            for value in enum:
                with engine.connect() as conn:
                    with conn.begin() as tx:
                        assert conn.execute(update, {"value": value, "id": key}).rowcount == 1
                        tx.rollback()
            with pytest.raises(IntegrityError, match=f"ck_{table}_{column}"):
                with engine.begin() as conn:
                    conn.execute(update, {"value": OUTSIDE, "id": key})
    finally:
        engine.dispose()


# -- an upgrade meets a value outside a vocabulary ------------------------------------------------------
def test_upgrade_refuses_rows_outside_the_vocabularies_naming_them(tmp_path, capsys):
    path = tmp_path / "v2.db"
    shutil.copy(FIXTURE, path)
    with sqlite3.connect(path) as con:
        con.execute("UPDATE tasks SET state = 'lost' WHERE id IN (SELECT id FROM tasks ORDER BY id LIMIT 2)")
        con.execute("UPDATE workers SET state = 'gone'")
        before = {t: con.execute(f"SELECT * FROM {t} ORDER BY id").fetchall() for t in TABLES}
    con.close()
    url = f"sqlite:///{path}"
    assert main(["db", "upgrade", "--db", url]) == 1
    err = capsys.readouterr().err
    assert "tasks.state = 'lost' in 2 row(s) (allowed: todo, running, done, failed)" in err
    assert "workers.state = 'gone' in 1 row(s) (allowed: running, stopped, dead)" in err
    assert "rolled back" in err
    con = sqlite3.connect(path)
    assert con.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone() == ("2",)
    assert con.execute("SELECT name FROM sqlite_master WHERE name = 'alembic_version'").fetchall() == []
    assert {t: con.execute(f"SELECT * FROM {t} ORDER BY id").fetchall() for t in TABLES} == before
    con.close()


def test_upgrade_from_3_refuses_rows_outside_the_vocabularies(db_url, capsys):
    """The same refusal from schema version 3, on both backends: the constraints stay absent, the rows as they were."""
    _fill_from_fixture(db_url)
    db = open_db(db_url)
    with migration_transaction(db.writer) as conn:
        downgrade_connection(conn, revision_id(SCHEMA_VERSION - 1))
        conn.execute(text("UPDATE runs SET explore_order = 'random'"))
    db.dispose()
    assert main(["db", "upgrade", "--db", db_url]) == 1
    assert "runs.explore_order = 'random' in 1 row(s) (allowed: bfs, energy)" in capsys.readouterr().err
    assert _database_checks(db_url) == {}
    engine = sa.create_engine(db_url, poolclass=sa.pool.NullPool)
    with engine.connect() as conn:
        assert conn.execute(text("SELECT explore_order FROM runs")).scalars().all() == ["random"]
        version = conn.execute(text("SELECT value FROM meta WHERE key = 'schema_version'")).scalar()
    assert version == str(SCHEMA_VERSION - 1)
    engine.dispose()

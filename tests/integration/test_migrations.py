"""Schema migrations: a genuine version-2 database (tests/data, written by the version-2 code) refused until
`hydra-db db upgrade`, upgraded in place with every row kept, the exploration resumed on it; the upgraded
schema equals a new database's; bad input refused with nothing written. SQLite and PostgreSQL."""

from __future__ import annotations

import hashlib
import os
import shutil
import sqlite3
from pathlib import Path

import pytest
import sqlalchemy as sa
from sqlalchemy import inspect, select, text

from hydra_db.cli import main
from hydra_db.params import HSMParams
from hydra_db.store import SCHEMA_VERSION, HydraSchemaError, open_db
from hydra_db.store.maintenance import describe_database
from hydra_db.store.migrations import (
    BASELINE_VERSION,
    HEAD_REVISION,
    MIGRATIONS_DIR,
    downgrade_connection,
    migration_transaction,
    revision_id,
    script_head,
    stored_revision,
)
from hydra_db.store.models import Base

FIXTURE = Path(__file__).resolve().parents[1] / "data" / "store_v2_paper2d.db"
# tables in foreign-key order, and the columns that schema version 3 added (the rest is version 2's)
TABLES = ("meta", "runs", "minima", "saddles", "paths", "edges", "string_attempts", "tasks", "workers")
ADDED_IN_3 = {"minima": {"ln_prod_eig"}, "saddles": {"ln_prod_eig", "unstable_eig"}}


def _digest(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _v2_fixture(tmp_path) -> tuple[str, Path]:
    path = tmp_path / "v2.db"
    shutil.copy(FIXTURE, path)
    return f"sqlite:///{path}", path


def _rows(engine, table: str, columns=None, skip=()) -> list[tuple]:
    """Every row of ``table`` (its version-2 columns but ``skip``, unless ``columns``), ordered by primary key."""
    t = Base.metadata.tables[table]
    if columns is None:
        columns = [c.name for c in t.c if c.name not in ADDED_IN_3.get(table, set()) | set(skip)]
    cols = [t.c[n] for n in columns]
    with engine.connect() as conn:
        return [tuple(r) for r in conn.execute(select(*cols).order_by(*t.primary_key.columns))]


def _all_rows(url: str, skip=()) -> dict[str, list[tuple]]:
    engine = sa.create_engine(url, poolclass=sa.pool.NullPool)
    try:
        return {t: _rows(engine, t, skip=skip) for t in TABLES if t != "meta"}
    finally:
        engine.dispose()


def _schema(url: str) -> dict:
    """Columns (name, type, nullable), indexes, unique constraints, CHECK constraints and foreign keys of every
    hydra-db table."""
    engine = sa.create_engine(url, poolclass=sa.pool.NullPool)
    try:
        insp = inspect(engine)
        return {
            t: {
                "columns": sorted((c["name"], str(c["type"]), c["nullable"]) for c in insp.get_columns(t)),
                "indexes": sorted((i["name"], tuple(i["column_names"]), bool(i["unique"])) for i in insp.get_indexes(t)),
                "unique": sorted((u["name"], tuple(u["column_names"])) for u in insp.get_unique_constraints(t)),
                "fks": sorted((tuple(f["constrained_columns"]), f["referred_table"]) for f in insp.get_foreign_keys(t)),
                "checks": sorted((c["name"], c["sqltext"]) for c in insp.get_check_constraints(t)),
            }
            for t in TABLES
        }
    finally:
        engine.dispose()


def _version(url: str) -> tuple[str, str | None]:
    engine = sa.create_engine(url, poolclass=sa.pool.NullPool)
    try:
        with engine.connect() as conn:
            return conn.execute(text("SELECT value FROM meta WHERE key='schema_version'")).scalar(), stored_revision(conn)
    finally:
        engine.dispose()


def _resume_explore(url: str, capsys) -> None:
    """`explore` continues the fixture's run (stopped by max_minima=2) to the whole of paper2d."""
    assert main(["explore", "--db", url, "--max-minima", "none", "--workers", "2", "--quiet"]) == 0
    assert "finished" in capsys.readouterr().out
    db = open_db(url, write=False)
    try:
        counts = db.read(lambda s: {t: s.execute(text(f"SELECT count(*) FROM {t}")).scalar()
                                    for t in ("minima", "saddles", "edges")})
        states = db.read(lambda s: s.execute(text("SELECT explore_state, count(*) FROM minima GROUP BY 1")).all())
        per_minimum = db.read(lambda s: s.execute(text(
            "SELECT count(*) FROM string_attempts GROUP BY minimum_id")).scalars().all())
        failed = db.read(lambda s: s.execute(text("SELECT count(*) FROM tasks WHERE state != 'done'")).scalar())
    finally:
        db.dispose()
    # paper2d has 4 minima and 4 index-1 saddles, each saddle joining 2 minima (the analytic reference in
    # test_explore.py); the fixture had 4 minima, 2 explored, 3 saddles
    assert counts == {"minima": 4, "saddles": 4, "edges": 8}
    assert dict(states) == {"explored": 4}
    assert sorted(per_minimum) == [HSMParams().n_strings] * 4  # one attempt per string: nothing redone twice
    assert failed == 0


# -- the code and its scripts -------------------------------------------------------------------------
def test_code_head_is_the_scripts_head_and_revisions_follow_the_versions():
    from alembic.script import ScriptDirectory

    assert script_head() == HEAD_REVISION == revision_id(SCHEMA_VERSION)
    chain = [rev.revision for rev in ScriptDirectory(MIGRATIONS_DIR).walk_revisions()][::-1]  # base first
    assert chain == [revision_id(v) for v in range(BASELINE_VERSION, SCHEMA_VERSION + 1)]


def test_fixture_is_a_version_2_database():
    assert _version(f"sqlite:///{FIXTURE}") == ("2", None)  # written before migrations: no alembic_version


def test_new_database_is_stamped_at_head(db_url):
    open_db(db_url, create=True).dispose()
    assert _version(db_url) == (str(SCHEMA_VERSION), HEAD_REVISION)
    assert describe_database(db_url)["state"] == "up to date"


# -- upgrading the version-2 fixture ----------------------------------------------------------------------
def test_v2_database_refused_until_upgraded_then_every_row_kept_and_explore_resumes(tmp_path, capsys):
    url, path = _v2_fixture(tmp_path)
    before_rows, before_digest = _all_rows(url), _digest(path)
    assert before_rows["minima"] and before_rows["tasks"]
    for args in (["status", "--db", url], ["explore", "--db", url, "--quiet"]):
        assert main(args) == 1
        assert "hydra-db db upgrade --db URL" in capsys.readouterr().err
    with pytest.raises(HydraSchemaError, match="older than this hydra-db"):
        open_db(url, write=False)
    assert _digest(path) == before_digest

    assert main(["db", "current", "--db", url]) == 0
    assert "schema version 2, revision none" in capsys.readouterr().out
    assert main(["db", "upgrade", "--db", url]) == 0
    assert f"from version 2 to {SCHEMA_VERSION}" in capsys.readouterr().out
    assert _version(url) == (str(SCHEMA_VERSION), HEAD_REVISION)
    assert _all_rows(url) == before_rows
    engine = sa.create_engine(url, poolclass=sa.pool.NullPool)
    for table, added in ADDED_IN_3.items():
        assert {v for row in _rows(engine, table, sorted(added)) for v in row} == {None}  # no harmonic data yet
    engine.dispose()
    con = sqlite3.connect(path)
    assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    assert con.execute("PRAGMA foreign_key_check").fetchall() == []
    con.close()

    fresh = f"sqlite:///{tmp_path / 'fresh.db'}"
    open_db(fresh, create=True).dispose()
    assert _schema(url) == _schema(fresh)

    # a second upgrade is a no-op
    digest = _digest(path)
    assert main(["db", "upgrade", "--db", url]) == 0
    assert "already up to date" in capsys.readouterr().out
    assert _digest(path) == digest

    _resume_explore(url, capsys)
    old_minima = {r[0]: r for r in before_rows["minima"]}
    assert {r[0]: r for r in _all_rows(url)["minima"] if r[0] in old_minima}.keys() == old_minima.keys()


def test_downgrade_to_baseline_gives_the_version_2_schema(tmp_path):
    """The downgrade (which the PostgreSQL test uses to build a version-2 database) undoes 0004 and 0003
    exactly: the result has the schema the version-2 code wrote (the fixture)."""
    url = f"sqlite:///{tmp_path / 'down.db'}"
    db = open_db(url, create=True)
    with migration_transaction(db.writer) as conn:
        downgrade_connection(conn, revision_id(BASELINE_VERSION))
    db.dispose()
    assert _version(url) == ("2", revision_id(BASELINE_VERSION))
    assert _schema(url) == _schema(f"sqlite:///{FIXTURE}")


@pytest.mark.postgres
def test_v2_database_upgraded_on_postgres(pg_url, capsys):
    """PostgreSQL: a version-2 schema (head downgraded to the baseline, alembic_version removed, as the
    version-2 code left it) filled with the fixture's rows, refused, upgraded, resumed."""
    db = open_db(pg_url, create=True)
    with migration_transaction(db.writer) as conn:
        downgrade_connection(conn, revision_id(BASELINE_VERSION))
        conn.execute(text("DROP TABLE alembic_version"))
        conn.execute(text("DELETE FROM workers"))  # keep only the fixture's rows below
    db.dispose()
    source = sa.create_engine(f"sqlite:///{FIXTURE}", poolclass=sa.pool.NullPool)
    target = sa.create_engine(pg_url, poolclass=sa.pool.NullPool)
    with target.begin() as conn:
        for table in TABLES[1:]:
            t = Base.metadata.tables[table]
            names = [c.name for c in t.c if c.name not in ADDED_IN_3.get(table, set())]
            rows = [dict(zip(names, r)) for r in _rows(source, table)]
            conn.execute(t.insert(), rows)
            conn.execute(text(f"SELECT setval(pg_get_serial_sequence('{table}', 'id'), (SELECT max(id) FROM {table}))")
                         if table != "workers" else text("SELECT 1"))
    source.dispose()
    target.dispose()
    before = _all_rows(pg_url)
    # the server-side timestamps come back timezone-aware from PostgreSQL and naive from SQLite
    assert _all_rows(pg_url, skip=("created_at",)) == _all_rows(f"sqlite:///{FIXTURE}", skip=("created_at",))
    assert _version(pg_url) == ("2", None)

    assert main(["status", "--db", pg_url]) == 1
    assert "hydra-db db upgrade" in capsys.readouterr().err
    assert main(["db", "upgrade", "--db", pg_url]) == 0
    capsys.readouterr()
    assert _version(pg_url) == (str(SCHEMA_VERSION), HEAD_REVISION)
    assert _all_rows(pg_url) == before
    _resume_explore(pg_url, capsys)


# -- bad input: a clear error, nothing written, exit status 2 ------------------------------------------------
def _set_version(path, version: str) -> None:
    with sqlite3.connect(path) as con:
        con.execute("UPDATE meta SET value=? WHERE key='schema_version'", (version,))
    con.close()


@pytest.mark.parametrize("version, message", [(str(SCHEMA_VERSION + 1), "newer than this hydra-db"),
                                              (str(BASELINE_VERSION - 1), "older than in-place upgrades"),
                                              ("x", "not a hydra-db database")])
def test_upgrade_refuses_versions_it_cannot_start_from(tmp_path, capsys, version, message):
    url, path = _v2_fixture(tmp_path)
    _set_version(path, version)
    digest = _digest(path)
    assert main(["db", "upgrade", "--db", url]) == 1
    assert message in capsys.readouterr().err
    assert _digest(path) == digest
    assert not os.path.exists(str(path) + "-wal")


def test_upgrade_refuses_what_is_not_a_hydra_db_database(tmp_path, capsys):
    text_file = tmp_path / "notes.db"
    text_file.write_text("not a database at all\n" * 100)
    empty = tmp_path / "empty.db"
    empty.write_bytes(b"")
    foreign = tmp_path / "foreign.db"
    with sqlite3.connect(foreign) as con:
        con.execute("CREATE TABLE parts (id INTEGER PRIMARY KEY, name TEXT)")
        con.execute("INSERT INTO parts VALUES (1, 'bolt')")
    con.close()
    for path, message in ((text_file, "not a database"), (empty, "not a hydra-db database"),
                          (foreign, "not a hydra-db database")):
        digest = _digest(path)
        assert main(["db", "upgrade", "--db", f"sqlite:///{path}"]) == 1
        assert message in capsys.readouterr().err
        assert _digest(path) == digest
    assert main(["db", "upgrade", "--db", f"sqlite:///{tmp_path / 'missing.db'}"]) == 1
    assert "does not exist" in capsys.readouterr().err
    assert not (tmp_path / "missing.db").exists()


@pytest.mark.postgres
def test_upgrade_refuses_newer_and_empty_postgres(pg_url, capsys):
    assert main(["db", "upgrade", "--db", pg_url]) == 1  # empty schema: nothing to upgrade, nothing created
    assert "not a hydra-db database" in capsys.readouterr().err
    engine = sa.create_engine(pg_url, poolclass=sa.pool.NullPool)
    assert inspect(engine).get_table_names() == []
    engine.dispose()
    open_db(pg_url, create=True).dispose()
    db = open_db(pg_url)
    db.write(lambda s: s.execute(text(f"UPDATE meta SET value='{SCHEMA_VERSION + 1}' WHERE key='schema_version'")))
    db.dispose()
    assert main(["db", "upgrade", "--db", pg_url]) == 1
    assert "newer than this hydra-db" in capsys.readouterr().err
    assert _version(pg_url) == (str(SCHEMA_VERSION + 1), HEAD_REVISION)


def test_upgrade_waits_for_live_leases(tmp_path, capsys):
    """A task leased by a running worker (of the old code) blocks the upgrade, nothing written; once the lease
    has expired (a killed worker) the upgrade goes ahead."""
    url, path = _v2_fixture(tmp_path)
    con = sqlite3.connect(path)
    now = con.execute("SELECT (julianday('now') - 2440587.5) * 86400.0").fetchone()[0]
    con.execute("UPDATE tasks SET state='running', lease_expires_at=? WHERE id=(SELECT min(id) FROM tasks)", (now + 3600,))
    con.commit()
    digest = _digest(path)
    assert main(["db", "upgrade", "--db", url]) == 75
    assert "1 task(s) leased by running workers" in capsys.readouterr().err
    assert _digest(path) == digest and _version(url) == ("2", None)
    con.execute("UPDATE tasks SET lease_expires_at=? WHERE state='running'", (now - 1,))
    con.commit()
    con.close()
    assert main(["db", "upgrade", "--db", url]) == 0
    assert _version(url) == (str(SCHEMA_VERSION), HEAD_REVISION)

"""Opening databases: schema version, bad input (each a clear error with nothing written), SQLite settings."""

from __future__ import annotations

import hashlib
import os
import sqlite3

import pytest
from sqlalchemy import text

from hydra_db.errors import HydraInputError
from hydra_db.store import SCHEMA_VERSION, HydraSchemaError, open_db
from hydra_db.store.db import check_sqlite_location, filesystem_type


def _digest(path):
    return hashlib.sha256(open(path, "rb").read()).hexdigest()


def test_create_writes_version_and_wal(sqlite_url, tmp_path):
    db = open_db(sqlite_url, create=True)
    assert db.read(lambda s: s.execute(text("SELECT value FROM meta WHERE key='schema_version'")).scalar()) == str(SCHEMA_VERSION)
    with db.writer.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert conn.exec_driver_sql("PRAGMA busy_timeout").scalar() >= 10_000
    db.dispose()
    open_db(sqlite_url).dispose()  # reopening without create works


def test_writer_transactions_begin_immediate(sqlite_url):
    """A write transaction holds the RESERVED lock from its first statement (a SELECT): another writer's
    BEGIN IMMEDIATE must fail while it is open."""
    db = open_db(sqlite_url, create=True)
    other = sqlite3.connect(db.path, isolation_level=None, timeout=0.05)
    with db.write_session() as s:
        s.execute(text("SELECT 1 FROM meta")).all()
        with pytest.raises(sqlite3.OperationalError, match="locked"):
            other.execute("BEGIN IMMEDIATE")
    other.execute("BEGIN IMMEDIATE")  # free again after commit
    other.execute("ROLLBACK")
    db.dispose()


def test_other_schema_version_refused_nothing_written(sqlite_url, tmp_path):
    db = open_db(sqlite_url, create=True)
    db.write(lambda s: s.execute(text("UPDATE meta SET value='999' WHERE key='schema_version'")))
    db.dispose()
    path = str(tmp_path / "hydra.db")
    before = _digest(path)
    with pytest.raises(HydraSchemaError, match="schema version 999"):
        open_db(sqlite_url, create=True)
    assert _digest(path) == before


def test_other_schema_version_refused_postgres(pg_url):
    db = open_db(pg_url, create=True)
    db.write(lambda s: s.execute(text("UPDATE meta SET value='0' WHERE key='schema_version'")))
    db.dispose()
    with pytest.raises(HydraSchemaError, match="schema version 0"):
        open_db(pg_url, create=True)


def test_missing_schema_without_create(sqlite_url, tmp_path):
    sqlite3.connect(tmp_path / "hydra.db").close()
    with pytest.raises(HydraSchemaError, match="hydra-db init"):
        open_db(sqlite_url)
    with pytest.raises(HydraInputError, match="does not exist"):
        open_db(f"sqlite:///{tmp_path / 'nope.db'}")


def test_foreign_database_refused(tmp_path):
    path = tmp_path / "other.db"
    con = sqlite3.connect(path)
    con.execute("CREATE TABLE minima (x)")
    con.commit()
    con.close()
    with pytest.raises(HydraSchemaError, match="not a hydra-db database"):
        open_db(f"sqlite:///{path}", create=True)


def test_unreachable_and_malformed_urls():
    with pytest.raises(HydraInputError, match="cannot open database"):
        open_db("postgresql+psycopg://postgres@127.0.0.1:1/none", create=True)
    with pytest.raises(HydraInputError, match="not a database URL"):
        open_db("not a url")
    with pytest.raises(HydraInputError, match="not supported"):
        open_db("mysql://x@localhost/db")
    with pytest.raises(HydraInputError, match="in-memory"):
        open_db("sqlite://")


def test_read_only_file_and_directory(sqlite_url, tmp_path):
    open_db(sqlite_url, create=True).dispose()
    path = tmp_path / "hydra.db"
    os.chmod(path, 0o444)
    before = _digest(path)
    with pytest.raises(HydraInputError, match="read-only"):
        open_db(sqlite_url)
    assert _digest(path) == before
    os.chmod(path, 0o644)
    ro_dir = tmp_path / "ro"
    ro_dir.mkdir()
    os.chmod(ro_dir, 0o555)
    try:
        with pytest.raises(HydraInputError, match="not writable"):
            open_db(f"sqlite:///{ro_dir / 'x.db'}", create=True)
        assert not (ro_dir / "x.db").exists()
    finally:
        os.chmod(ro_dir, 0o755)


@pytest.mark.parametrize("fstype", ["nfs", "nfs4", "cifs", "smb3", "fuse.sshfs", "lustre", "gpfs"])
def test_network_filesystems_refused(tmp_path, fstype):
    mounts = tmp_path / "mounts"
    mounts.write_text(f"/dev/root / ext4 rw 0 0\nserver:/x {tmp_path} {fstype} rw 0 0\n")
    assert filesystem_type(str(tmp_path / "a.db"), str(mounts)) == fstype
    with pytest.raises(HydraInputError, match=f"{fstype} filesystem"):
        open_db(f"sqlite:///{tmp_path / 'a.db'}", create=True, mounts_path=str(mounts))
    assert not (tmp_path / "a.db").exists()


def test_local_filesystem_accepted_and_mount_escapes(tmp_path):
    mounts = tmp_path / "mounts"
    mounts.write_text(f"/dev/root / ext4 rw 0 0\nsrv:/y {tmp_path}/with\\040space nfs rw 0 0\n")
    assert filesystem_type(str(tmp_path / "a.db"), str(mounts)) == "ext4"
    assert filesystem_type(str(tmp_path / "with space" / "a.db"), str(mounts)) == "nfs"
    check_sqlite_location(str(tmp_path / "a.db"), write=True, create=True, mounts_path=str(mounts))


@pytest.mark.parametrize("version", ["3.34.1", "3.7.17"])
def test_sqlite_without_returning_refused_at_open(sqlite_url, tmp_path, monkeypatch, version):
    """SQLite < 3.35 has no RETURNING (the queue's claims): refused at open with the version named, nothing
    created; the version this Python really links passes the same check."""
    import hydra_db.store.db as store_db

    monkeypatch.setattr(store_db.sqlite3, "sqlite_version", version)
    with pytest.raises(HydraInputError, match=rf"SQLite library is version {version}; hydra-db needs SQLite >= 3\.35"):
        open_db(sqlite_url, create=True)
    assert not (tmp_path / "hydra.db").exists()
    monkeypatch.undo()
    store_db.check_sqlite_version()
    open_db(sqlite_url, create=True).dispose()


def _explore_refused(url, *flags):
    from hydra_db.cli import main

    return main(["explore", "--db", url, "--quiet", "--workers", "1", *flags])


@pytest.mark.parametrize("flags, message", [(("--system", "paper2d", "--n-strings", "0"), "n_strings must be"),
                                            (("--system", "nosuch"), "unknown system 'nosuch'")])
def test_explore_validates_before_it_creates_the_database(tmp_path, capsys, flags, message):
    assert _explore_refused(f"sqlite:///{tmp_path / 'hydra.db'}", *flags) == 2
    assert message in capsys.readouterr().err
    assert os.listdir(tmp_path) == []


@pytest.mark.postgres
@pytest.mark.parametrize("flags, message", [(("--system", "paper2d", "--n-strings", "0"), "n_strings must be"),
                                            (("--system", "nosuch"), "unknown system 'nosuch'")])
def test_explore_validates_before_it_creates_postgres_tables(pg_url, capsys, flags, message):
    import sqlalchemy as sa

    assert _explore_refused(pg_url, *flags) == 2
    assert message in capsys.readouterr().err
    engine = sa.create_engine(pg_url, poolclass=sa.pool.NullPool)
    assert sa.inspect(engine).get_table_names() == []
    engine.dispose()


def test_explore_resume_flags_still_validated_against_the_run(tmp_path, capsys):
    """On an existing database the parameters are checked (merged with the run's) before anything changes."""
    url = f"sqlite:///{tmp_path / 'hydra.db'}"
    open_db(url, create=True).dispose()
    before = _digest(tmp_path / "hydra.db")
    assert _explore_refused(url, "--system", "paper2d", "--n-strings", "0") == 2
    assert "n_strings must be" in capsys.readouterr().err
    assert _digest(tmp_path / "hydra.db") == before
    assert _explore_refused(f"sqlite:///{tmp_path / 'other.db'}", "--run", "3") == 2
    assert "database does not exist yet" in capsys.readouterr().err
    assert not (tmp_path / "other.db").exists()


def test_read_transactions_cannot_write(db_url):
    """Database.read is for reads (the service's routes, `status`): on PostgreSQL its transaction is READ ONLY,
    so a read path that writes fails instead of committing silently whatever code path it takes; on SQLite
    a read is rolled back on exit."""
    from sqlalchemy import select
    from sqlalchemy.exc import DBAPIError

    from hydra_db.store.models import Meta

    db = open_db(db_url, create=True)
    try:
        def write_in_read(session):
            session.execute(Meta.__table__.insert().values(key="written_by_a_read", value="1"))
            session.flush()
            return "wrote"

        if db.is_sqlite:
            db.read(write_in_read)
        else:
            with pytest.raises(DBAPIError, match="read-only transaction"):
                db.read(write_in_read)
        assert db.read(lambda s: s.execute(select(Meta.value).where(Meta.key == "written_by_a_read")).first()) is None
        # and the writer engine still writes (the read-only flag is the read path's own)
        db.write(lambda s: s.execute(Meta.__table__.insert().values(key="written_by_a_write", value="1")))
        assert db.read(lambda s: s.execute(select(Meta.value).where(Meta.key == "written_by_a_write")).scalar()) == "1"
    finally:
        db.dispose()

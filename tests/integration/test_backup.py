"""`hydra-db db backup`: consistent snapshots of a live SQLite exploration (workers committing meanwhile),
each one usable by every command; bad input refused with nothing written."""

from __future__ import annotations

import hashlib
import json
import os
import sqlite3
import subprocess
import sys
import time

import pytest
from sqlalchemy import text

from hydra_db.cli import main
from hydra_db.store import open_db
from hydra_db.store.maintenance import backup_database

HYDRA = [sys.executable, "-m", "hydra_db"]


def _digest(path) -> str:
    return hashlib.sha256(open(path, "rb").read()).hexdigest()


def _snapshot_facts(path) -> dict:
    """Structural checks and the cross-table invariants that every committed transaction keeps."""
    con = sqlite3.connect(path)
    try:
        q = lambda sql: con.execute(sql).fetchall()  # noqa: E731
        facts = {
            "integrity": q("PRAGMA integrity_check")[0][0],
            "foreign_keys": q("PRAGMA foreign_key_check"),
            "journal_mode": q("PRAGMA journal_mode")[0][0],
            # a climb task is marked done in the transaction that records its string attempt, and back
            "done_without_attempt": q("SELECT count(*) FROM tasks t WHERE t.kind='climb' AND t.state='done' AND NOT EXISTS "
                                      "(SELECT 1 FROM string_attempts a WHERE a.minimum_id=t.minimum_id "
                                      "AND a.string_index=t.string_index)")[0][0],
            "attempt_without_task": q("SELECT count(*) FROM string_attempts a WHERE NOT EXISTS (SELECT 1 FROM tasks t "
                                      "WHERE t.kind='climb' AND t.state IN ('done','failed') "
                                      "AND t.minimum_id=a.minimum_id AND t.string_index=a.string_index)")[0][0],
            # the run's counter moves with the minimum it opens
            "opened": q("SELECT coalesce((SELECT n_opened FROM runs), 0), (SELECT count(*) FROM minima WHERE opened_seq IS NOT NULL)")[0],
            "tasks": dict(q("SELECT state, count(*) FROM tasks GROUP BY state")),
            "minima": q("SELECT count(*) FROM minima")[0][0],
            "saddles": q("SELECT count(*) FROM saddles")[0][0],
        }
    finally:
        con.close()
    return facts


def _live_done(path) -> int:
    """Done tasks in the live database now (0 before explore has created it)."""
    if not os.path.exists(path):
        return 0
    con = sqlite3.connect(path, timeout=60)
    try:
        return con.execute("SELECT count(*) FROM tasks WHERE state='done'").fetchone()[0]
    except sqlite3.OperationalError as exc:
        assert "no such table" in str(exc)
        return 0
    finally:
        con.close()


LIVE_STRINGS = 240


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_backups_of_a_live_exploration_are_consistent_and_open_with_every_command(tmp_path, capsys):
    url = f"sqlite:///{tmp_path / 'live.db'}"
    # 4 x 240 strings claimed one at a time: a run long enough, with enough commits, for several mid-run
    # snapshots even when the engine is warm and fast (with 24 strings and batched claims a warm run took ~1 s)
    proc = subprocess.Popen(HYDRA + ["explore", "--db", url, "--system", "paper2d", "--max-minima", "none",
                                     "--workers", "2", "--quiet", "--n-strings", str(LIVE_STRINGS),
                                     "--batch-seconds", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    mid_run, taken = [], 0
    try:
        deadline = time.monotonic() + 240
        while proc.poll() is None and time.monotonic() < deadline:
            try:
                out = str(tmp_path / f"snap{taken % 2}.db")
                done_before = _live_done(tmp_path / "live.db")
                backup_database(url, out, force=True)
            except Exception as exc:  # before explore has created the schema
                assert "does not exist" in str(exc) or "no hydra-db schema" in str(exc), exc
                time.sleep(0.05)
                continue
            taken += 1
            facts = _snapshot_facts(out)
            assert facts["integrity"] == "ok" and facts["foreign_keys"] == [], facts
            assert facts["journal_mode"] == "delete" and not os.path.exists(out + "-wal")
            assert facts["done_without_attempt"] == 0 and facts["attempt_without_task"] == 0, facts
            assert facts["opened"][0] == facts["opened"][1], facts
            # not stale: it holds every commit made before it started (most of them still in the WAL)
            assert facts["tasks"].get("done", 0) >= done_before, (facts, done_before)
            tasks = facts["tasks"]
            if tasks.get("done", 0) > 0 and tasks.get("todo", 0) + tasks.get("running", 0) > 0:
                keep = tmp_path / f"mid{len(mid_run)}.db"
                os.replace(out, keep)
                mid_run.append((keep, facts))
            time.sleep(0.2)  # leave the 2 cores to the workers
    finally:
        if proc.poll() is None:
            proc.kill()
        stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 0, stderr
    assert "finished" in stdout
    assert len(mid_run) >= 2, (taken, [f["tasks"] for _, f in mid_run])  # snapshots while workers committed

    snap, facts = mid_run[-1]
    snap_url = f"sqlite:///{snap}"
    assert main(["db", "current", "--db", snap_url]) == 0
    assert "up to date" in capsys.readouterr().out
    assert main(["status", "--db", snap_url, "--json"]) == 0
    status = json.loads(capsys.readouterr().out)[0]
    assert status["minima"]["total"] == facts["minima"] and status["saddles"] == facts["saddles"]
    assert status["tasks"]["done"] == facts["tasks"]["done"]
    export = tmp_path / "snap.json"
    assert main(["export", "--db", snap_url, "-o", str(export)]) == 0
    graph = json.loads(export.read_text())
    assert len(graph["nodes"]) == facts["minima"] + facts["saddles"]
    # the snapshot is a resumable run: explore finishes it (paper2d: 4 minima, 4 saddles; test_explore.py)
    assert main(["explore", "--db", snap_url, "--workers", "2", "--quiet"]) == 0
    assert "finished; 4 minima (4 explored), 4 saddles, 8 edges; 0 failed tasks" in capsys.readouterr().out
    db = open_db(snap_url, write=False)
    per_minimum = db.read(lambda s: s.execute(text("SELECT count(*) FROM string_attempts GROUP BY minimum_id")).scalars().all())
    db.dispose()
    assert sorted(per_minimum) == [LIVE_STRINGS] * 4


@pytest.fixture
def small_db(tmp_path):
    url = f"sqlite:///{tmp_path / 'hydra.db'}"
    open_db(url, create=True).dispose()
    return url, tmp_path / "hydra.db"


def test_backup_refuses_an_existing_file_without_force(small_db, tmp_path, capsys):
    url, _ = small_db
    out = tmp_path / "copy.db"
    out.write_text("precious\n")
    assert main(["db", "backup", "--db", url, "-o", str(out)]) == 2
    assert "exists; give --force" in capsys.readouterr().err
    assert out.read_text() == "precious\n"
    assert main(["db", "backup", "--db", url, "-o", str(out), "--force"]) == 0
    capsys.readouterr()
    assert main(["db", "current", "--db", f"sqlite:///{out}"]) == 0
    assert "up to date" in capsys.readouterr().out
    assert not [name for name in os.listdir(tmp_path) if name.endswith(".partial") or name.startswith("copy.db-")]


def test_backup_bad_input_writes_nothing(small_db, tmp_path, capsys):
    url, source = small_db
    digest = _digest(source)
    in_use = tmp_path / "in_use.db"
    in_use.write_bytes(b"")
    (tmp_path / "in_use.db-wal").write_bytes(b"")
    foreign = tmp_path / "foreign.db"
    con = sqlite3.connect(foreign)
    con.execute("CREATE TABLE parts (id INTEGER PRIMARY KEY)")
    con.commit()
    con.close()
    # exit 2: a bad -o (usage); exit 1: a --db that holds no hydra-db database (a runtime failure)
    cases = [
        (url, source, ["--force"], "is the database being backed up", 2),
        (url, in_use, ["--force"], "is an SQLite database in use", 2),
        (url, tmp_path / "nodir" / "x.db", [], "does not exist", 2),
        (url, tmp_path, [], "is a directory", 2),
        (f"sqlite:///{foreign}", tmp_path / "f.db", [], "not a hydra-db database", 1),
        (f"sqlite:///{tmp_path / 'missing.db'}", tmp_path / "m.db", [], "does not exist", 1),
    ]
    before = sorted(os.listdir(tmp_path))
    for db_url, out, extra, message, status in cases:
        assert main(["db", "backup", "--db", db_url, "-o", str(out), *extra]) == status, message
        assert message in capsys.readouterr().err
    assert sorted(os.listdir(tmp_path)) == before
    assert _digest(source) == digest


def test_backup_of_postgres_points_to_pg_dump(capsys):
    # refused before any connection: the URL's server need not exist
    assert main(["db", "backup", "--db", "postgresql+psycopg://u@127.0.0.1:1/none", "-o", "x.dump"]) == 2
    err = capsys.readouterr().err
    assert "pg_dump" in err and "pg_restore" in err
    assert not os.path.exists("x.dump")


def test_backup_of_an_older_database_before_upgrading(tmp_path, capsys):
    """The copy to take before `db upgrade`: backing up a version-2 database works and keeps its version."""
    import shutil
    from pathlib import Path

    source = tmp_path / "v2.db"
    shutil.copy(Path(__file__).resolve().parents[1] / "data" / "store_v2_paper2d.db", source)
    digest = _digest(source)
    assert main(["db", "backup", "--db", f"sqlite:///{source}", "-o", str(tmp_path / "before.db")]) == 0
    assert "schema version 2" in capsys.readouterr().out
    assert _digest(source) == digest  # a backup reads only
    assert main(["db", "current", "--db", f"sqlite:///{tmp_path / 'before.db'}"]) == 0
    assert "schema version 2, revision none" in capsys.readouterr().out
    con = sqlite3.connect(tmp_path / "before.db")
    assert con.execute("SELECT count(*) FROM minima").fetchone()[0] == 4  # the fixture's (tests/data/README.md)
    con.close()

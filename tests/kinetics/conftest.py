"""Stored networks for the kinetics tests, each built once per session by `hydra-db explore` itself.

* Mueller-Brown, explored to the end: its 3 minima and 2 saddles (8 strings per minimum find them all).
* paper24 (the paper's 24 disks), 5 minima explored with 8 strings each: 23 minima and 22 saddles stored,
  all joined into one network (measured; the tests assert what they need, >= 20 minima).
"""

from __future__ import annotations

import pytest

from hydra_db.cli import main


def explore(url: str, system: str, max_minima: int, n_strings: int) -> None:
    code = main(["explore", "--db", url, "--system", system, "--workers", "1", "--quiet",
                 "--max-minima", str(max_minima), "--n-strings", str(n_strings)])
    assert code == 0


@pytest.fixture(scope="session")
def mb_db(tmp_path_factory):
    url = f"sqlite:///{tmp_path_factory.mktemp('kinetics_mb') / 'mb.db'}"
    explore(url, "muller-brown", max_minima=10, n_strings=8)
    return url


@pytest.fixture(scope="session")
def p24_db(tmp_path_factory):
    url = f"sqlite:///{tmp_path_factory.mktemp('kinetics_p24') / 'p24.db'}"
    explore(url, "paper24", max_minima=5, n_strings=8)
    return url


def read(url: str, run_id: int | None = None):
    """(run id, minima, saddles) of the database's run, through the store's kinetics reader."""
    from hydra_db.store import open_db
    from hydra_db.store.harmonic import read_network
    from hydra_db.store.runs import select_run

    db = open_db(url, write=False)
    try:
        rid = db.read(select_run, run_id).id
        return (rid, *read_network(db, rid))
    finally:
        db.dispose()


def copy_db(url: str, target) -> str:
    """A private copy (SQLite backup API) of a session database, for tests that write."""
    import sqlite3

    src, dst = sqlite3.connect(url.removeprefix("sqlite:///")), sqlite3.connect(target)
    try:
        src.backup(dst)
    finally:
        dst.close()
        src.close()
    return f"sqlite:///{target}"

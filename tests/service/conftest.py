"""Fixtures of the service tests: one database filled by a real exploration, built once per session.

Run 1 explores paper2d to the end (every minimum the strings reach); run 2 explores two minima of the paper's
24-disk system (paper24) with 6 strings each. Both go through the store and the queue worker exactly as
``hydra-db explore`` does: descend to the first minimum, create the run, open it, let a worker drain the queue.
"""

from __future__ import annotations

import shutil
import sqlite3

import pytest

from hydra_db.params import HSMParams

# paper2d: Table 1 except dist_ext; its basins are ~0.6 across, 0.3 keeps the first strings inside them.
PAPER2D = dict(system="paper2d", params=dict(n_strings=12, dist_ext=0.3), max_minima=None, seed=0)
# paper24: Table 1 (dist_ext 0.16) with 6 strings from each of 2 minima: a few minima, seconds of work.
PAPER24 = dict(system="paper24", params=dict(n_strings=6), max_minima=2, seed=1)


def explore_into(url: str, system: str, params: dict, max_minima: int | None, seed: int) -> int:
    from hydra_db.engine import descend
    from hydra_db.store.db import open_db
    from hydra_db.store.dedup import StateRecord, energy_window
    from hydra_db.store.queue import open_next_minimum
    from hydra_db.store.runs import create_run
    from hydra_db.systems import get_system
    from hydra_db.worker import run_worker

    sysobj = get_system(system)
    p = HSMParams(**params)
    first = descend(sysobj.potential, sysobj.start, p)
    assert first.success, first.message
    rec = StateRecord(first.x, first.energy, n_negative=first.n_negative, n_zero=first.n_zero, grad_max=first.grad_max)
    window = energy_window(sysobj.potential, first.x, first.energy, p.tol)
    db = open_db(url, create=True)
    try:
        run_id = db.write(lambda s: create_run(s, system=sysobj, params=p, seed=seed, first=rec, energy_window_min=window,
                                               energy_window_sad=window, max_minima=max_minima))
        db.write(open_next_minimum, run_id)
    finally:
        db.dispose()
    run_worker(url, run_id, poll_s=0.01, idle_timeout_s=30)
    return run_id


@pytest.fixture(scope="session")
def explored(tmp_path_factory):
    """(url, path, {"paper2d": run id, "paper24": run id}) of the shared, read-only test database."""
    path = tmp_path_factory.mktemp("service_db") / "explored.db"
    url = f"sqlite:///{path}"
    runs = {cfg["system"]: explore_into(url, **cfg) for cfg in (PAPER2D, PAPER24)}
    return url, path, runs


@pytest.fixture(scope="session")
def db_url(explored):
    return explored[0]


@pytest.fixture(scope="session")
def runs(explored):
    return explored[2]


@pytest.fixture(scope="session")
def app(db_url):
    from service import ServiceSettings, create_app

    return create_app(ServiceSettings(db_url=db_url))


@pytest.fixture(scope="session")
def client(app):
    from fastapi.testclient import TestClient

    with TestClient(app) as c:
        yield c


@pytest.fixture
def db_copy(explored, tmp_path):
    """A private copy of the explored database (SQLite backup API: consistent even with a WAL) for tests that write."""
    target = tmp_path / "copy.db"
    src = sqlite3.connect(explored[1])
    dst = sqlite3.connect(target)
    try:
        src.backup(dst)
    finally:
        dst.close()
        src.close()
    yield f"sqlite:///{target}"
    shutil.rmtree(tmp_path, ignore_errors=True)


@pytest.fixture(scope="session")
def store_db(db_url):
    """The store's own Database on the test file, for independent checks of what the API reports."""
    from hydra_db.store import open_db

    db = open_db(db_url, write=False)
    yield db
    db.dispose()

"""Fixtures of the service tests: one database filled by a real exploration, built once per session.

Run 1 is ``hydra_db.explore.explore`` of paper2d to the end (every minimum its strings reach, one spawned
worker), exactly what ``hydra-db explore`` does. ``explore`` keeps one run per database, but the service
serves any number, so run 2 (two minima of the paper's 24-disk system, 6 strings each) is added through the
same library steps ``explore`` takes: its first minimum (``explore.first_minimum``), ``store.runs.create_run``,
and a queue worker (``worker.run_worker``) draining the tasks.
"""

from __future__ import annotations

import shutil
import sqlite3

import pytest
from svc_support import add_paper24_run, explore_paper2d


@pytest.fixture(scope="session")
def explored(tmp_path_factory):
    """(url, path, {"paper2d": run id, "paper24": run id}) of the shared, read-only test database."""
    path = tmp_path_factory.mktemp("service_db") / "explored.db"
    url = f"sqlite:///{path}"
    runs = {"paper2d": explore_paper2d(url), "paper24": add_paper24_run(url)}
    return url, path, runs


@pytest.fixture(scope="session")
def db_url(explored):
    return explored[0]


@pytest.fixture(scope="session")
def runs(explored):
    return explored[2]


@pytest.fixture(scope="session")
def app(db_url):
    from hydra_db_service import ServiceSettings, create_app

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

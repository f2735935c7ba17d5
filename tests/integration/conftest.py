"""Database fixtures for the store/queue/explore tests: a fresh SQLite file, or a fresh PostgreSQL schema.

PostgreSQL tests use ``HYDRA_TEST_PG_URL`` (default postgresql+psycopg://postgres@127.0.0.1:5432/test); each
test gets its own schema through the libpq ``options=-csearch_path=...`` URL parameter (so worker
subprocesses given the same URL see the same schema) and the schema is dropped afterwards. When no server
answers, the tests skip with the connection error in the message.
"""

from __future__ import annotations

import os
import uuid

import pytest

PG_URL = os.environ.get("HYDRA_TEST_PG_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test")


def _pg_admin_engine():
    import sqlalchemy as sa

    return sa.create_engine(PG_URL, connect_args={"connect_timeout": 3}, poolclass=sa.pool.NullPool)


@pytest.fixture(scope="session")
def pg_available():
    try:
        engine = _pg_admin_engine()
        with engine.connect() as conn:
            conn.exec_driver_sql("SELECT 1")
        engine.dispose()
    except Exception as exc:  # any driver/connection failure means "no server here"
        pytest.skip(f"PostgreSQL not reachable at {PG_URL} (set HYDRA_TEST_PG_URL): {str(exc).splitlines()[0]}")
    return PG_URL


@pytest.fixture
def pg_url(pg_available):
    schema = f"hydra_test_{uuid.uuid4().hex[:12]}"
    engine = _pg_admin_engine()
    with engine.begin() as conn:
        conn.exec_driver_sql(f'CREATE SCHEMA "{schema}"')
    sep = "&" if "?" in pg_available else "?"
    yield f"{pg_available}{sep}options=-csearch_path%3D{schema}"
    with engine.begin() as conn:
        conn.exec_driver_sql(f'DROP SCHEMA "{schema}" CASCADE')
    engine.dispose()


@pytest.fixture
def sqlite_url(tmp_path):
    return f"sqlite:///{tmp_path / 'hydra.db'}"


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def db_url(request, tmp_path):
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'hydra.db'}"
    return request.getfixturevalue("pg_url")

"""store.pg_arrays: hand-encoded binary arrays read back by the server as psycopg's own would be, and the hot
path's raw statements prepared once per connection with a generic plan (db.py)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("psycopg")

from hydra_db.store import open_db  # noqa: E402
from hydra_db.store.pg_arrays import array_params, encoder_for  # noqa: E402
from hydra_db.store.statements import send  # noqa: E402

VALUES = [("INTEGER", [1, None, -5, 2**31 - 1, np.int64(7)]), ("BIGINT", [2**62, None, 0]),
          ("FLOAT8", [1.5, None, -2e300, float("inf"), np.float64(0.25)]), ("FLOAT", [3]),
          ("VARCHAR(16)", ["todo", None, "héllo"]), ("TEXT", ["a" * 5000]), ("BYTEA", [b"\x00\x01", None, b""]),
          ("INTEGER", []),
          # no NULL: packed in one call (pg_arrays._fixed's whole-array encoder)
          ("INTEGER", [3, -2**31, np.int32(9)]), ("BIGINT", [-(2**63), np.int64(5)]), ("FLOAT8", [0, -0.5, np.float64(1e-300)])]


def test_array_params_finds_each_cast_once_and_refuses_two_types():
    found = array_params("SELECT CAST(%(a)s AS VARCHAR(16)[]), %(b)b::INTEGER[], CAST(%(a)s AS VARCHAR(16)[]), %(c)s")
    assert sorted(found) == ["a", "b"]
    with pytest.raises(ValueError, match="'a' is cast to INTEGER"):
        array_params("SELECT CAST(%(a)s AS INTEGER[]), CAST(%(a)s AS BIGINT[])")


def test_bad_arrays_are_clear_errors():
    with pytest.raises(ValueError, match="no binary encoding for arrays of 'TIMESTAMP'"):
        encoder_for("TIMESTAMP")
    with pytest.raises(ValueError, match="not an array of INTEGER"):
        encoder_for("INTEGER")([2**31])
    with pytest.raises(ValueError, match="not an array of BYTEA"):
        encoder_for("BYTEA")([1.5])


def test_an_array_without_nulls_packed_at_once_is_the_same_bytes_as_element_by_element():
    for sql_type, values in [("INTEGER", [1, -7, np.int64(2**31 - 1)]), ("BIGINT", [2**62, -1]), ("FLOAT8", [1.5, 3, -1e300])]:
        with_null, without = encoder_for(sql_type)(values + [None]), encoder_for(sql_type)(values)
        # the header's has-NULL flag and length differ; the elements before the NULL are the same bytes
        assert with_null[20:-4] == without[20:] and len(without) == 20 + len(values) * (4 + (4 if sql_type == "INTEGER" else 8))
    with pytest.raises(ValueError, match="not an array of BIGINT"):
        encoder_for("BIGINT")([1, 2.5])


@pytest.mark.postgres
def test_the_server_reads_encoded_arrays_back(pg_url):
    db = open_db(pg_url, create=True)
    try:
        with db.writer.connect() as conn:
            cursor = conn.connection.dbapi_connection.cursor(binary=True)
            for sql_type, values in VALUES:
                got = cursor.execute(f"SELECT CAST(%b AS {sql_type}[])", (encoder_for(sql_type)(values),)).fetchone()[0]
                assert got == [None if v is None else type(v)(v) if isinstance(v, np.generic) else v for v in values]
    finally:
        db.dispose()


@pytest.mark.postgres
def test_raw_statements_are_prepared_at_first_use_and_nothing_else(pg_url):
    db = open_db(pg_url, create=True)
    try:
        with db.writer.connect() as conn:
            send(conn, "advisory_locks", {"keys": [3, 1]}).rows()
            conn.exec_driver_sql("SELECT 1").all()
            conn.exec_driver_sql("SELECT 1").all()
            prepared = conn.exec_driver_sql("SELECT statement FROM pg_prepared_statements").scalars().all()
            mode = conn.exec_driver_sql("SHOW plan_cache_mode").scalar()
            conn.rollback()
        assert len(prepared) == 1 and "pg_advisory_xact_lock" in prepared[0]
        assert mode == "force_generic_plan"
    finally:
        db.dispose()

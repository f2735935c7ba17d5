"""A small exploration into SQLite, every row read back: no NaN/inf anywhere, every stored saddle a verified
index-1 saddle within tolerance, every failure recorded with its reason; unjammed starts refused clearly."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import sqlalchemy as sa

from hydra_db.engine.scales import gradient_tolerance
from hydra_db.engine import verify
from hydra_db.errors import HydraInputError
from hydra_db.explore import explore
from hydra_db.params import HSMParams
from hydra_db.systems import get_system

pytestmark = pytest.mark.stress

# LargeBinary columns that hold float64 arrays (hydra_db.store.arrays.to_bytes); others (rattler masks) are uint8
FLOAT_BLOBS = {"coords", "eigenvalues", "unstable_mode", "images", "energies"}


def all_rows(url: str) -> dict[str, list[dict]]:
    engine = sa.create_engine(url)
    meta = sa.MetaData()
    meta.reflect(engine)
    with engine.connect() as conn:
        rows = {name: [dict(r._mapping) for r in conn.execute(sa.select(table))] for name, table in meta.tables.items()}
    engine.dispose()
    return rows


def json_nonfinite(value) -> bool:
    if isinstance(value, float):
        return not math.isfinite(value)
    if isinstance(value, dict):
        return any(json_nonfinite(v) for v in value.values())
    if isinstance(value, list):
        return any(json_nonfinite(v) for v in value)
    return False


def assert_rows_finite(rows: dict[str, list[dict]]) -> int:
    """Every float, float64 blob and JSON value in every row is finite; returns the number of values checked."""
    checked = 0
    for table, table_rows in rows.items():
        for row in table_rows:
            for col, value in row.items():
                where = f"{table}.{col} (id {row.get('id')})"
                if isinstance(value, float):
                    assert math.isfinite(value), where
                elif isinstance(value, (bytes, memoryview)) and col in FLOAT_BLOBS:
                    arr = np.frombuffer(bytes(value), dtype="<f8")
                    assert np.all(np.isfinite(arr)), where
                elif isinstance(value, str) and value[:1] in "[{":
                    try:
                        parsed = json.loads(value)
                    except json.JSONDecodeError:
                        continue
                    assert not json_nonfinite(parsed), where
                elif isinstance(value, (dict, list)):
                    assert not json_nonfinite(value), where
                checked += 1
    return checked


EXPLORATIONS = [
    pytest.param(("disks", {"n": 16, "phi": 0.9, "seed": 0}, 1, 3), id="disks16-1worker"),
    pytest.param(("disks", {"n": 64, "phi": 0.86, "seed": 1}, 2, 3), id="disks64-rattler-2workers", marks=pytest.mark.slow),
    pytest.param(("paper24", {}, 2, 6), id="paper24-2workers", marks=pytest.mark.slow),
]


@pytest.fixture(scope="module", params=EXPLORATIONS)
def explored(request, tmp_path_factory):
    name, options, workers, max_minima = request.param
    url = f"sqlite:///{tmp_path_factory.mktemp('stress-explore') / 'run.db'}"
    system = get_system(name, **options)
    params = HSMParams(method="fast")
    result = explore(url, system, params, workers=workers, max_minima=max_minima)
    return url, system, params, result


@pytest.mark.timeout(300)
def test_small_exploration_finishes(explored):
    _, _, _, result = explored
    assert result.finished
    assert result.n_minima >= 3 and result.n_saddles >= 2


@pytest.mark.timeout(300)
def test_no_nan_or_inf_in_any_row(explored):
    url, *_ = explored
    rows = all_rows(url)
    assert rows["saddles"] and rows["minima"] and rows["paths"]
    assert assert_rows_finite(rows) > 100


@pytest.mark.timeout(300)
def test_every_stored_saddle_is_verified_index_one_within_tolerance(explored):
    url, system, params, _ = explored
    p = system.potential
    for row in all_rows(url)["saddles"]:
        x = np.frombuffer(bytes(row["coords"]), dtype="<f8")
        assert row["n_negative"] == 1
        assert row["grad_max"] <= 10 * gradient_tolerance(p, params)
        ver = verify(p, x, 1)  # recomputed from the stored (wrapped) coordinates
        assert ver.ok, ver.message
        assert ver.grad_max <= 10 * gradient_tolerance(p, params)
        assert abs(p.energy(x) - row["energy"]) <= 1e-12 * max(1.0, abs(row["energy"]))


@pytest.mark.timeout(300)
def test_every_minimum_is_index_zero(explored):
    url, system, params, _ = explored
    for row in all_rows(url)["minima"]:
        x = np.frombuffer(bytes(row["coords"]), dtype="<f8")
        ver = verify(system.potential, x, 0)
        assert ver.ok and ver.grad_max <= 10 * gradient_tolerance(system.potential, params), ver.message


@pytest.mark.timeout(300)
def test_every_failure_is_recorded_with_its_reason(explored):
    url, *_ = explored
    rows = all_rows(url)
    attempts = rows["string_attempts"]
    assert attempts
    for a in attempts:
        if a["outcome"] in ("new_saddle", "duplicate"):
            assert a["saddle_id"] is not None
        else:
            assert a["status"] and a["message"].strip(), a
    for t in rows["tasks"]:
        assert t["state"] in ("done", "failed"), t  # a finished run leaves nothing queued or running
        if t["state"] == "failed":
            assert (t["last_error"] or "").strip(), t


@pytest.mark.timeout(120)
def test_unjammed_start_is_refused_with_the_reason(tmp_path):
    system = get_system("disks", n=64, phi=0.80, seed=0)
    with pytest.raises(HydraInputError, match="unjammed"):
        explore(f"sqlite:///{tmp_path / 'u.db'}", system, HSMParams(), workers=1, max_minima=2)

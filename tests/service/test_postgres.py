"""The service over PostgreSQL: the same API over a real paper2d exploration stored in a fresh schema.

Uses ``HYDRA_TEST_PG_URL`` (default postgresql+psycopg://postgres@127.0.0.1:5432/test), like the store's
tests; skipped with the connection error when no server answers.
"""

from __future__ import annotations

import os
import uuid

import pytest
import sqlalchemy as sa
from fastapi.testclient import TestClient

from hydra_db.store.models import Edge, Minimum, Saddle
from hydra_db_service import ServiceSettings, create_app
from svc_support import count, explore_paper2d

pytestmark = pytest.mark.postgres
PG_URL = os.environ.get("HYDRA_TEST_PG_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test")
TOKEN = "postgres-token-xyz"


@pytest.fixture(scope="module")
def pg_explored():
    admin = sa.create_engine(PG_URL, connect_args={"connect_timeout": 3}, poolclass=sa.pool.NullPool)
    try:
        with admin.connect() as conn:
            conn.exec_driver_sql("SELECT 1")
    except Exception as exc:  # no server here
        pytest.skip(f"PostgreSQL not reachable at {PG_URL} (set HYDRA_TEST_PG_URL): {str(exc).splitlines()[0]}")
    schema = f"hydra_svc_{uuid.uuid4().hex[:12]}"
    with admin.begin() as conn:
        conn.exec_driver_sql(f'CREATE SCHEMA "{schema}"')
    url = f"{PG_URL}{'&' if '?' in PG_URL else '?'}options=-csearch_path%3D{schema}"
    try:
        run_id = explore_paper2d(url)
        yield url, run_id
    finally:
        with admin.begin() as conn:
            conn.exec_driver_sql(f'DROP SCHEMA "{schema}" CASCADE')
        admin.dispose()


@pytest.fixture(scope="module")
def pg_client(pg_explored):
    url, _ = pg_explored
    with TestClient(create_app(ServiceSettings(db_url=url, token=TOKEN, status_refresh_s=0, threads=8))) as c:
        yield c


def test_status_and_pages_over_postgres(pg_client, pg_explored):
    from hydra_db.store import open_db

    url, rid = pg_explored
    db = open_db(url, write=False)
    try:
        s = pg_client.get(f"/runs/{rid}/status").json()
        assert s["minima"]["total"] == count(db, Minimum, run_id=rid) > 0
        assert s["saddles"] == count(db, Saddle, run_id=rid) and s["edges"] == count(db, Edge, run_id=rid)
        assert sum(b["minima"] for b in s["throughput"]["minutes"]) == s["minima"]["total"]  # minute bins on PG
        page = pg_client.get(f"/runs/{rid}/minima", params={"limit": 2}).json()
        second = pg_client.get(f"/runs/{rid}/minima", params={"limit": 100, "after": page["next_after"]}).json()
        ids = [m["id"] for m in page["items"] + second["items"]]
        assert len(ids) == len(set(ids)) == s["minima"]["total"]
        energies = [m["energy"] for m in page["items"] + second["items"]]
        assert energies == sorted(energies)
    finally:
        db.dispose()


def test_detail_path_graph_and_route_over_postgres(pg_client, pg_explored, tmp_path):
    from hydra_db.store import open_db
    from hydra_db.store.export import export_graph

    url, rid = pg_explored
    saddle = pg_client.get(f"/runs/{rid}/saddles", params={"limit": 1}).json()["items"][0]
    detail = pg_client.get(f"/runs/{rid}/saddles/{saddle['id']}").json()
    assert detail["n_negative"] == 1
    path = pg_client.get(f"/runs/{rid}/paths/{detail['path_id']}").json()
    assert path["s"][0] == 0 and abs(path["s"][-1] - 1) < 1e-12
    a, b = detail["minima"][:2]
    route = pg_client.get(f"/runs/{rid}/route", params={"source": a, "target": b}).json()
    assert route["highest_saddle_energy"] <= saddle["energy"] + 1e-12
    db = open_db(url, write=False)
    try:
        export_graph(db, rid, "json", str(tmp_path / "g.json"))
    finally:
        db.dispose()
    assert pg_client.get(f"/runs/{rid}/graph").content == (tmp_path / "g.json").read_bytes()
    dg = pg_client.get(f"/runs/{rid}/disconnectivity").json()
    assert dg["n_minima"] + dg["left_out"] == count_minima(pg_client, rid)


def count_minima(client, rid):
    return client.get(f"/runs/{rid}/status").json()["minima"]["total"]


def test_pause_and_resume_over_postgres(pg_client, pg_explored):
    _, rid = pg_explored
    auth = {"Authorization": f"Bearer {TOKEN}"}
    assert pg_client.post(f"/runs/{rid}/pause").status_code == 401
    state = pg_client.get(f"/runs/{rid}").json()["state"]
    if state == "done":  # explore marks a finished run done; pausing it is refused
        assert pg_client.post(f"/runs/{rid}/pause", headers=auth).status_code == 409
    else:
        assert pg_client.post(f"/runs/{rid}/pause", headers=auth).json()["state"] == "paused"
        assert pg_client.post(f"/runs/{rid}/resume", headers=auth).json()["state"] == "running"


def test_enqueue_racing_a_worker_that_opens_the_same_minimum_counts_it_once(pg_explored):
    """The "enqueue this minimum" action takes the run's lock before it reads the minimum, as a worker opening
    a minimum does: while a worker's transaction holds that lock and opens the minimum, the action waits,
    then finds the minimum exploring (409) instead of opening it a second time (n_opened counted twice)."""
    import threading
    import time

    from hydra_db.store import open_db
    from hydra_db.store import queue as store_queue
    from hydra_db.store.models import Run

    url, rid = pg_explored
    db = open_db(url)
    try:
        # a minimum that may be opened, in a running run (the fixture's run is finished)
        mid = db.write(lambda s: s.execute(sa.select(Minimum.id).where(Minimum.run_id == rid)
                                           .order_by(Minimum.id.desc()).limit(1)).scalar_one())
        db.write(lambda s: s.execute(sa.update(Minimum).where(Minimum.id == mid)
                                     .values(explore_state="new", climbs_left=0)))
        db.write(lambda s: s.execute(sa.update(Run).where(Run.id == rid).values(state="running")))
        opened_before = db.read(lambda s: s.get(Run, rid).n_opened)
        with TestClient(create_app(ServiceSettings(db_url=url, token=TOKEN, status_refresh_s=0, threads=4))) as c:
            with db.write_session() as worker:  # the worker: run lock taken, minimum opened, not committed yet
                row = store_queue.lock_run(worker, rid)
                store_queue.open_minimum(worker, row, mid, 0)
                answer = {}
                action = threading.Thread(target=lambda: answer.update(r=c.post(
                    f"/runs/{rid}/minima/{mid}/enqueue", headers={"Authorization": f"Bearer {TOKEN}"})))
                action.start()
                time.sleep(1.0)  # the action reaches the run lock and waits there
                assert action.is_alive(), "the action did not wait for the worker's run lock"
            action.join(60)
        assert answer["r"].status_code == 409, answer["r"].text
        assert "already exploring" in answer["r"].json()["detail"]
        assert db.read(lambda s: s.get(Run, rid).n_opened) == opened_before + 1
    finally:
        db.write(lambda s: s.execute(sa.update(Run).where(Run.id == rid).values(state="done")))
        db.dispose()

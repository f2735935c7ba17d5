"""The state-changing endpoints: absent without a token, 401/403 and nothing written with a missing or wrong
token, one short write through the store with the right one."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select

from hydra_db.errors import HydraInputError
from hydra_db.store import open_db
from hydra_db.store.models import Minimum, Run, Task
from hydra_db_service import ServiceSettings, create_app

TOKEN = "s3cret-token-for-tests"
ACTIONS = ["/runs/{rid}/pause", "/runs/{rid}/resume", "/runs/{rid}/minima/{mid}/enqueue", "/runs"]
NEW_RUN = {"system": "muller-brown", "parameters": {"n_strings": 4}, "seed": 3, "max_minima": 2}


def snapshot(url: str) -> str:
    """A digest of every row that an action could change."""
    db = open_db(url, write=False)
    try:
        def q(s):
            rows = [(r.id, r.state, r.n_opened) for r in s.execute(select(Run).order_by(Run.id)).scalars()]
            rows += [(m.id, m.explore_state, m.climbs_left, m.opened_seq) for m in s.execute(select(Minimum).order_by(Minimum.id)).scalars()]
            rows += [(t.id, t.task_key, t.state) for t in s.execute(select(Task).order_by(Task.id)).scalars()]
            return hashlib.sha256(repr(rows).encode()).hexdigest()
        return db.read(q)
    finally:
        db.dispose()


def new_minimum(url: str, run_id: int) -> int | None:
    db = open_db(url, write=False)
    try:
        return db.read(lambda s: s.execute(select(Minimum.id).where(Minimum.run_id == run_id, Minimum.explore_state == "new")
                                           .order_by(Minimum.id).limit(1)).scalar())
    finally:
        db.dispose()


@pytest.fixture
def token_client(db_copy):
    with TestClient(create_app(ServiceSettings(db_url=db_copy, token=TOKEN, status_refresh_s=0))) as c:
        yield c, db_copy


def test_read_only_service_has_no_action_routes(client, runs):
    rid = runs["paper24"]
    for path in ACTIONS:
        r = client.post(path.format(rid=rid, mid=1), headers={"Authorization": f"Bearer {TOKEN}"})
        assert r.status_code in (404, 405)
    assert client.get("/health").json()["writable"] is False


@pytest.mark.parametrize("headers,status", [
    ({}, 401),
    ({"Authorization": "Bearer wrong-token-xxxx"}, 403),
    ({"Authorization": f"Bearer {TOKEN}x"}, 403),
    ({"Authorization": f"Bearer {TOKEN[:-1]}"}, 403),
    ({"Authorization": f"Basic {TOKEN}"}, 401),
    ({"Authorization": "Bearer "}, 401),
])
def test_missing_or_wrong_token_changes_nothing(token_client, runs, headers, status):
    client, url = token_client
    rid = runs["paper24"]
    mid = new_minimum(url, rid)
    before = snapshot(url)
    for path in ACTIONS:
        r = client.post(path.format(rid=rid, mid=mid), headers=headers, json=NEW_RUN if path == "/runs" else None)
        assert r.status_code == status, (path, r.text)
    assert snapshot(url) == before


def test_token_is_compared_in_constant_time(token_client, runs, monkeypatch):
    import hmac

    client, _ = token_client
    calls = []
    real = hmac.compare_digest
    monkeypatch.setattr(hmac, "compare_digest", lambda a, b: calls.append((a, b)) or real(a, b))
    client.post(f"/runs/{runs['paper24']}/pause", headers={"Authorization": "Bearer not-the-token"})
    assert calls and calls[0][1] == TOKEN.encode()


def test_pause_resume_and_enqueue_with_the_token(token_client, runs):
    client, url = token_client
    auth = {"Authorization": f"Bearer {TOKEN}"}
    rid = runs["paper24"]
    r = client.post(f"/runs/{rid}/pause", headers=auth)
    assert r.status_code == 200 and r.json()["state"] == "paused"
    assert client.get(f"/runs/{rid}").json()["state"] == "paused"
    assert client.post(f"/runs/{rid}/pause", headers=auth).json()["detail"].endswith("already paused")
    assert client.post(f"/runs/{rid}/resume", headers=auth).json()["state"] == "running"
    assert client.post(f"/runs/{rid}/resume", headers=auth).status_code == 200

    mid = new_minimum(url, rid)
    assert mid is not None, "the paper24 run leaves unexplored minima (max_minima=2)"
    before = client.get(f"/runs/{rid}/status").json()
    r = client.post(f"/runs/{rid}/minima/{mid}/enqueue", headers=auth)
    assert r.status_code == 200, r.text
    after = client.get(f"/runs/{rid}/status").json()
    n_strings = client.get(f"/runs/{rid}").json()["parameters"]["n_strings"]
    assert after["tasks"]["todo"] == before["tasks"]["todo"] + n_strings
    assert after["minima"]["in_progress"] == before["minima"]["in_progress"] + 1
    assert client.get(f"/runs/{rid}/minima/{mid}").json()["state"] == "exploring"
    again = client.post(f"/runs/{rid}/minima/{mid}/enqueue", headers=auth)
    assert again.status_code == 409 and "already exploring" in again.json()["detail"]
    assert client.post(f"/runs/{rid}/minima/999999/enqueue", headers=auth).status_code == 404
    assert client.post("/runs/999/pause", headers=auth).status_code == 404


def test_a_paused_run_hands_out_no_tasks(token_client, runs):
    from hydra_db.store.queue import claim_task

    client, url = token_client
    auth = {"Authorization": f"Bearer {TOKEN}"}
    rid = runs["paper24"]
    mid = new_minimum(url, rid)
    assert client.post(f"/runs/{rid}/minima/{mid}/enqueue", headers=auth).status_code == 200
    assert client.post(f"/runs/{rid}/pause", headers=auth).status_code == 200
    db = open_db(url)
    try:
        assert db.write(claim_task, rid, "test-worker", 30.0) is None  # todo tasks exist, but the run is paused
        assert client.post(f"/runs/{rid}/resume", headers=auth).status_code == 200
        task = db.write(claim_task, rid, "test-worker", 30.0)
        assert task is not None and task.minimum_id == mid
    finally:
        db.dispose()


def test_create_run_seeds_its_first_minimum_and_queues_its_strings(token_client):
    from hydra_db.params import HSMParams
    from hydra_db.systems import get_system

    client, url = token_client
    auth = {"Authorization": f"Bearer {TOKEN}"}
    n_before = len(client.get("/runs").json())
    r = client.post("/runs", headers=auth, json=NEW_RUN)
    assert r.status_code == 201, r.text
    run = r.json()
    assert run["system"] == "muller-brown" and run["parameters"]["n_strings"] == 4 and run["max_minima"] == 2
    assert len(client.get("/runs").json()) == n_before + 1
    status = client.get(f"/runs/{run['id']}/status").json()
    assert status["minima"] == {"total": 1, "unexplored": 0, "in_progress": 1, "explored": 0}
    assert status["tasks"]["todo"] == 4
    first = client.get(f"/runs/{run['id']}/minima").json()["items"][0]
    # Mueller-Brown's minimum nearest its start: the descent lands on a stationary point of the surface
    potential = get_system("muller-brown").potential
    detail = client.get(f"/runs/{run['id']}/minima/{first['id']}").json()
    assert np.max(np.abs(potential.gradient(np.array(detail["coords"])))) < 1e-6
    assert HSMParams.from_dict(run["parameters"]).n_strings == 4


@pytest.mark.parametrize("body,where", [
    ({"system": "mystery"}, "system"),
    ({"system": "disks", "system_options": {"colour": "red"}}, "colour"),
    ({"system": "paper2d", "parameters": {"nu": 0.5}}, "nu"),
    ({"system": "paper2d", "max_energy": "nan"}, "max_energy"),
])
def test_create_run_rejects_bad_input_naming_it(token_client, body, where):
    client, url = token_client
    before = snapshot(url)
    r = client.post("/runs", headers={"Authorization": f"Bearer {TOKEN}"}, json=body)
    assert r.status_code == 422
    assert where in r.text
    assert snapshot(url) == before


def test_writable_service_documents_its_actions_and_the_bearer_scheme(token_client):
    client, _ = token_client
    spec = client.get("/openapi.json").json()
    assert "/runs/{run}/pause" in spec["paths"]
    assert spec["components"]["securitySchemes"]["HTTPBearer"]["scheme"] == "bearer"
    assert client.get("/health").json()["writable"] is True


def test_settings_validate_and_never_show_the_token(db_url):
    s = ServiceSettings(db_url=db_url, token=TOKEN)
    assert TOKEN not in repr(s)
    for bad in (dict(token="short"), dict(threads=0), dict(db_url="hydra.db"), dict(busy_timeout_ms=-1), dict(worker_stale_s=0)):
        with pytest.raises(HydraInputError):
            ServiceSettings(**{"db_url": db_url, **bad})
    env = ServiceSettings.from_env({"HYDRA_DB_URL": db_url, "HYDRA_SERVICE_TOKEN": TOKEN, "HYDRA_SERVICE_THREADS": "8"})
    assert env.token == TOKEN and env.threads == 8
    with pytest.raises(HydraInputError, match="HYDRA_SERVICE_THREADS"):
        ServiceSettings.from_env({"HYDRA_DB_URL": db_url, "HYDRA_SERVICE_THREADS": "many"})

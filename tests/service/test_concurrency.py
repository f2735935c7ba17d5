"""Reads never block the workers: a held write transaction does not stall the API, a thread pool larger than
the request rate does not deadlock, and a graph stream holds no snapshot between pages (the WAL checkpoints)."""

from __future__ import annotations

import sqlite3
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
from fastapi.testclient import TestClient

from hydra_db.store import open_db
from hydra_db.store.arrays import to_bytes
from hydra_db.store.models import Minimum
from hydra_db_service import ServiceSettings, create_app
from hydra_db_service import export_stream
from svc_support import serve_in_thread


def a_minimum(run_id: int, key: int) -> Minimum:
    return Minimum(run_id=run_id, energy=10.0 + key, coords=to_bytes(np.array([4.0, float(key)])), n_particles=1, dim=2,
                   content_key=key, contact_hash="test")


def test_status_answers_while_a_writer_holds_the_lock(db_copy, runs):
    rid = runs["paper2d"]
    db = open_db(db_copy)
    with TestClient(create_app(ServiceSettings(db_url=db_copy, busy_timeout_ms=5000, status_refresh_s=0))) as client:
        before = client.get(f"/runs/{rid}/status").json()["minima"]["total"]
        with db.write_session() as s:  # BEGIN IMMEDIATE: the write lock is held until the block ends
            s.add(a_minimum(rid, 1))
            s.flush()
            t0 = time.perf_counter()
            during = client.get(f"/runs/{rid}/status")
            waited = time.perf_counter() - t0
            assert during.status_code == 200
            assert during.json()["minima"]["total"] == before  # the committed snapshot, not the pending row
            assert waited < 2.0  # WAL readers do not wait for the writer (busy_timeout would be 5 s)
        assert client.get(f"/runs/{rid}/status").json()["minima"]["total"] == before + 1
    db.dispose()


def test_status_snapshot_is_refreshed_in_the_background(db_copy, runs):
    rid = runs["paper2d"]
    app = create_app(ServiceSettings(db_url=db_copy, status_refresh_s=0.2))
    db = open_db(db_copy)
    try:
        with TestClient(app) as client:
            first = client.get(f"/runs/{rid}/status").json()
            assert first["age_s"] < 1.0 and first["compute_ms"] > 0
            db.write(lambda s: s.add(a_minimum(rid, 4)))
            deadline = time.time() + 10
            while client.get(f"/runs/{rid}/status").json()["minima"]["total"] != first["minima"]["total"] + 1:
                assert time.time() < deadline, "the snapshot was never refreshed"
                time.sleep(0.05)
            assert client.get(f"/runs/{rid}/status").json()["age_s"] < 2.0
            assert client.get("/runs/999/status").status_code == 404
        assert not app.state.status._thread.is_alive()  # stopped with the app
    finally:
        db.dispose()


def test_many_concurrent_requests_on_a_small_pool_all_finish(db_copy, runs):
    rid = runs["paper24"]
    app = create_app(ServiceSettings(db_url=db_copy, threads=3))
    paths = [f"/runs/{rid}/status", f"/runs/{rid}/minima?limit=5", f"/runs/{rid}/network", f"/runs/{rid}/disconnectivity",
             f"/runs/{rid}/graph?format=json", f"/runs/{rid}/route?source=1&target=1"]
    with serve_in_thread(app) as base, httpx.Client(base_url=base, timeout=30) as client:
        def get(i):
            return client.get(paths[i % len(paths)]).status_code

        with ThreadPoolExecutor(max_workers=24) as pool:
            codes = list(pool.map(get, range(96)))
    assert codes.count(200) + codes.count(404) == len(codes)  # route 1->1 is 404 when minimum 1 is another run's
    assert codes.count(200) >= 80


def test_graph_stream_holds_no_snapshot_between_pages(db_copy, runs, monkeypatch):
    """A long-lived reader pins the WAL: a checkpoint cannot complete. Between two pages of the stream a
    worker's commit must be checkpointable to the end."""
    monkeypatch.setattr(export_stream, "CHUNK_CHARS", 1)  # hand out every piece, so the generator stops between pages
    rid = runs["paper24"]
    db = open_db(db_copy)
    stream = export_stream.stream_graph(db, rid, "json", page=2)
    first = [next(stream) for _ in range(3)]  # header and the first nodes: page 1 has been read
    assert first[0].startswith(b'{"directed"')
    db.write(lambda s: s.add(a_minimum(rid, 2)))
    path = db_copy.removeprefix("sqlite:///")
    conn = sqlite3.connect(path)
    try:
        busy, log_frames, checkpointed = conn.execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchone()
    finally:
        conn.close()
    assert busy == 0 and log_frames == checkpointed
    rest = b"".join(stream)  # and the stream still completes
    assert rest.endswith(b"]}\n")
    db.dispose()


def test_a_reader_holding_a_snapshot_does_pin_the_wal(db_copy, runs):
    """The control for the test above: the checkpoint check can fail."""
    from sqlalchemy import text

    rid = runs["paper24"]
    db = open_db(db_copy)
    gate = threading.Event()
    done = threading.Event()

    def long_reader(session):
        session.execute(text("SELECT count(*) FROM minima")).scalar()
        gate.set()
        done.wait(10)

    t = threading.Thread(target=db.read, args=(long_reader,))
    t.start()
    gate.wait(10)
    db.write(lambda s: s.add(a_minimum(rid, 3)))
    conn = sqlite3.connect(db_copy.removeprefix("sqlite:///"), timeout=0.2)
    try:
        conn.execute("PRAGMA busy_timeout = 200")
        busy, _, _ = conn.execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchone()
    finally:
        conn.close()
        done.set()
        t.join()
        db.dispose()
    assert busy == 1

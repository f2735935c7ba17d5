"""Support of the service tests: row counts straight from the tables; uvicorn in a thread; headless Chromium.

(Not a package: tests/service/ is a folder of test modules, not an importable `service` package.)
"""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
import tempfile
import threading
import time
from typing import Iterator

from sqlalchemy import func, select

from hydra_db.params import HSMParams

def count(store_db, model, **where) -> int:
    def q(s):
        stmt = select(func.count()).select_from(model)
        for k, v in where.items():
            stmt = stmt.where(getattr(model, k) == v)
        return s.execute(stmt).scalar_one()
    return store_db.read(q)


def all_rows(store_db, model, run_id: int) -> list:
    return store_db.read(lambda s: s.execute(select(model).where(model.run_id == run_id).order_by(model.id)).scalars().all())


def stored_graph(store_db, run_id: int):
    """The run's minimum-saddle graph in the form hydra_db.analysis.disconnectivity takes, straight from the tables."""
    import networkx as nx

    from hydra_db.store.models import Edge, Minimum, Saddle

    g = nx.Graph()
    for m in all_rows(store_db, Minimum, run_id):
        g.add_node(("m", m.id), kind="minimum", energy=m.energy)
    for s in all_rows(store_db, Saddle, run_id):
        g.add_node(("s", s.id), kind="saddle", energy=s.energy)
    for e in all_rows(store_db, Edge, run_id):
        g.add_edge(("m", e.minimum_id), ("s", e.saddle_id))
    return g


CHROMIUM_CANDIDATES = ("/usr/bin/chromium", "/usr/bin/chromium-browser", "/usr/bin/google-chrome")
CHROMEDRIVER_CANDIDATES = ("/usr/bin/chromedriver", "/usr/lib/chromium/chromedriver")
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--disable-quic", "--no-first-run",
                  "--disable-dev-shm-usage", "--window-size=1400,1400")


def wait_for(predicate, timeout=20.0, what="condition"):
    """Poll ``predicate`` (a browser read) until it returns something truthy; a read of an element the dashboard
    redrew between find and read (StaleElementReference) counts as not yet."""
    from selenium.common.exceptions import StaleElementReferenceException

    deadline = time.time() + timeout
    while time.time() < deadline:
        try:
            value = predicate()
        except StaleElementReferenceException:
            value = None
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def find_chromium() -> tuple[str | None, str | None]:
    binary = next((p for p in CHROMIUM_CANDIDATES if os.path.exists(p)), shutil.which("chromium"))
    driver = next((p for p in CHROMEDRIVER_CANDIDATES if os.path.exists(p)), shutil.which("chromedriver"))
    return binary, driver


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def serve_in_thread(app) -> Iterator[str]:
    """Run ``app`` under uvicorn on 127.0.0.1:<free port> in a daemon thread; yields the base URL."""
    import uvicorn

    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", lifespan="on"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.time() + 20
    while not server.started:
        if time.time() > deadline or not thread.is_alive():
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.05)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout=10)


@contextlib.contextmanager
def chromium_driver() -> Iterator[object]:
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    binary, driver_path = find_chromium()
    profile = tempfile.mkdtemp(prefix="hydra-chromium-")
    options = webdriver.ChromeOptions()
    options.binary_location = binary
    for flag in CHROMIUM_FLAGS:
        options.add_argument(flag)
    options.add_argument(f"--user-data-dir={profile}")
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(executable_path=driver_path), options=options)
    try:
        yield driver
    finally:
        driver.quit()
        shutil.rmtree(profile, ignore_errors=True)


# paper2d: Table 1 except dist_ext; its basins are ~0.6 across, 0.3 keeps the first strings inside them.
PAPER2D_PARAMS = HSMParams(n_strings=12, dist_ext=0.3)
# paper24: Table 1 (dist_ext 0.16) with 6 strings from each of 2 minima: a few minima, seconds of work.
PAPER24_PARAMS = HSMParams(n_strings=6)


def explore_paper2d(url: str) -> int:
    from hydra_db.explore import explore
    from hydra_db.systems import get_system

    result = explore(url, get_system("paper2d"), PAPER2D_PARAMS, workers=1, seed=0, poll_s=0.05)
    assert result.finished, result
    return result.run_id


def add_paper24_run(url: str, max_minima: int = 2, seed: int = 1) -> int:
    from hydra_db.explore import first_minimum
    from hydra_db.store.db import open_db
    from hydra_db.store.dedup import energy_window
    from hydra_db.store.queue import open_next_minimum
    from hydra_db.store.runs import create_run
    from hydra_db.systems import get_system
    from hydra_db.worker import run_worker

    system, p = get_system("paper24"), PAPER24_PARAMS
    first = first_minimum(system, p)
    window = energy_window(system.potential, first.coords, first.energy, p.tol)
    db = open_db(url)
    try:
        run_id = db.write(lambda s: create_run(s, system=system, params=p, seed=seed, first=first, energy_window_min=window,
                                               energy_window_sad=window, max_minima=max_minima))
        db.write(open_next_minimum, run_id)
    finally:
        db.dispose()
    summary = run_worker(url, run_id, poll_s=0.01, idle_timeout_s=30)
    assert summary.stopped_by == "finished", summary
    return run_id

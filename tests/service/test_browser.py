"""The dashboard in real headless Chromium against uvicorn on a free localhost port."""

from __future__ import annotations

import time

import pytest

from svc_support import chromium_driver, count, find_chromium, serve_in_thread, wait_for

pytestmark = pytest.mark.browser

binary, driver_path = find_chromium()
if binary is None or driver_path is None:
    pytest.skip("headless Chromium tests need chromium and chromedriver (Debian: apt-get install chromium chromium-driver); "
                f"found chromium={binary}, chromedriver={driver_path}", allow_module_level=True)


def severe_logs(driver):
    return [e for e in driver.get_log("browser") if e["level"] in ("SEVERE", "ERROR")]


@pytest.fixture(scope="module")
def dashboard(app):
    with serve_in_thread(app) as base, chromium_driver() as driver:
        yield base, driver


def resources_outside(driver, base):
    """URLs the page fetched from anywhere but the service itself (a CDN, say)."""
    urls = driver.execute_script("return performance.getEntriesByType('resource').map(e => e.name)")
    return [u for u in urls if not u.startswith(base) and not u.startswith("data:")]


def click(driver, element):
    # SVG elements: dispatch the click the way a user's click arrives (a WebDriver click needs a visible box)
    driver.execute_script("arguments[0].dispatchEvent(new MouseEvent('click', {bubbles: true}))", element)


def click_first(driver, selector, attribute, what):
    """Click the first element matching ``selector`` and return its ``attribute``, found afresh on every try: the
    dashboard redraws its views on each refresh, which makes an element found earlier stale."""
    from selenium.webdriver.common.by import By

    def attempt():
        found = driver.find_elements(By.CSS_SELECTOR, selector)
        if not found:
            return None
        value = found[0].get_attribute(attribute)
        click(driver, found[0])
        return value

    return wait_for(attempt, what=what)


def test_dashboard_draws_the_network_and_a_disk_configuration(dashboard, runs, store_db, tmp_path):
    from selenium.webdriver.common.by import By

    from hydra_db.store.models import Minimum, Saddle

    base, d = dashboard
    rid = runs["paper24"]
    d.get(f"{base}/?run={rid}")
    n_minima = count(store_db, Minimum, run_id=rid)
    nodes = wait_for(lambda: d.find_elements(By.CSS_SELECTOR, "#network [data-minimum]"), what="network nodes")
    assert len(nodes) == n_minima
    # live counts: the cards show the database's numbers
    wait_for(lambda: d.find_element(By.ID, "c-minima").text == str(n_minima), what="minima count card")
    n_saddles = str(count(store_db, Saddle, run_id=rid))
    wait_for(lambda: d.find_element(By.ID, "c-saddles").text == n_saddles, what="saddles count card")
    # the disconnectivity graph has one leaf per minimum
    wait_for(lambda: len(d.find_elements(By.CSS_SELECTOR, "#dgraph [data-minimum]")) == n_minima, what="disconnectivity leaves")

    mid = int(click_first(d, "#network [data-minimum]", "data-minimum", "a minimum to click"))
    wait_for(lambda: d.find_element(By.ID, "detail-title").text == f"minimum {mid}".upper()
             or d.find_element(By.ID, "detail-title").text.lower() == f"minimum {mid}", what="detail title")
    # 24 disks, plus their periodic images where they cross the box edge
    def drawn_disks():
        disks = d.find_elements(By.CSS_SELECTOR, "#config circle.disk")
        return [(c.get_attribute("cx"), c.get_attribute("cy"), c.get_attribute("r")) for c in disks] or None

    disks = wait_for(drawn_disks, what="disks")
    assert len(disks) >= 24
    centres = {(cx, cy) for cx, cy, _ in disks}
    assert len(centres) == len(disks)
    radii = sorted({round(float(r), 4) for _, _, r in disks})
    assert radii == [0.0954, 0.1336]  # the paper's R_S and R_L (Sec. "Test System")
    detail = d.execute_script(f"return fetch('runs/{rid}/minima/{mid}').then(r => r.json())")
    lines = d.find_elements(By.CSS_SELECTOR, "#config line.contact")
    assert len(lines) >= len(detail["contacts"]) > 0  # one line per contact, two for one across the edge
    shot = tmp_path / "dashboard_paper24.png"
    d.save_screenshot(str(shot))
    assert shot.stat().st_size > 10_000
    assert severe_logs(d) == []
    assert resources_outside(d, base) == []


def test_clicking_an_edge_draws_the_mep_profile(dashboard, runs, tmp_path):
    from selenium.webdriver.common.by import By

    base, d = dashboard
    rid = runs["paper2d"]
    d.get(f"{base}/?run={rid}")
    wait_for(lambda: d.find_elements(By.CSS_SELECTOR, "#network path.edge"), what="edges on the 2-D surface")
    sid = int(click_first(d, "#network path.edge", "data-saddle", "an edge to click"))
    profile = wait_for(lambda: d.find_elements(By.CSS_SELECTOR, "#profile path"), what="profile")
    assert profile
    saddle = d.execute_script(f"return fetch('runs/{rid}/saddles/{sid}').then(r => r.json())")
    path = d.execute_script(f"return fetch('runs/{rid}/paths/{saddle['path_id']}').then(r => r.json())")
    assert len(d.find_elements(By.CSS_SELECTOR, "#profile circle:not(.cursor)")) == path["n_images"]
    # the surface is drawn behind the network, and the point moves with the slider
    assert len(d.find_elements(By.CSS_SELECTOR, "#network rect")) > 100
    point = d.find_element(By.CSS_SELECTOR, "#path-config circle.point")
    before = point.get_attribute("cx")
    d.execute_script("const s = document.querySelector('#detail input[type=range]'); s.value = 0; s.dispatchEvent(new Event('input'));")
    assert d.find_element(By.CSS_SELECTOR, "#path-config circle.point").get_attribute("cx") != before
    d.save_screenshot(str(tmp_path / "dashboard_paper2d.png"))
    assert severe_logs(d) == []


def test_counts_refresh_while_the_run_grows(dashboard, runs, db_copy):
    """A second service over a private copy: a minimum written by a 'worker' shows up without a reload."""
    import numpy as np
    from selenium.webdriver.common.by import By

    from hydra_db.store import open_db
    from hydra_db.store.arrays import to_bytes
    from hydra_db.store.models import Minimum
    from hydra_db_service import ServiceSettings, create_app

    base_unused, d = dashboard
    rid = runs["paper2d"]
    with serve_in_thread(create_app(ServiceSettings(db_url=db_copy))) as base:
        d.get(f"{base}/?run={rid}")
        card = d.find_element(By.ID, "c-minima")
        before = int(wait_for(lambda: card.text if card.text.isdigit() else None, what="first count"))
        db = open_db(db_copy)
        try:
            db.write(lambda s: s.add(Minimum(run_id=rid, energy=5.0, coords=to_bytes(np.array([3.0, 3.0])), n_particles=1,
                                             dim=2, content_key=12345, contact_hash="x")))
        finally:
            db.dispose()
        wait_for(lambda: card.text == str(before + 1), timeout=15, what="the count to refresh")
        wait_for(lambda: len(d.find_elements(By.CSS_SELECTOR, "#network [data-minimum]")) == before + 1, timeout=20,
                 what="the new minimum to be drawn")
        assert severe_logs(d) == []


def test_api_docs_page_works_offline(dashboard):
    from selenium.webdriver.common.by import By

    base, d = dashboard
    d.get(f"{base}/docs")
    ops = wait_for(lambda: d.find_elements(By.CSS_SELECTOR, ".opblock-summary-path"), what="Swagger UI operations")
    paths = {o.text.replace("\u200b", "") for o in ops}
    assert "/runs/{run}/status" in paths and "/runs/{run}/graph" in paths
    assert resources_outside(d, base) == []
    assert severe_logs(d) == []


def test_actions_with_the_token_from_the_dashboard(dashboard, runs, db_copy):
    from selenium.webdriver.common.by import By

    from hydra_db_service import ServiceSettings, create_app

    _, d = dashboard
    rid = runs["paper24"]
    token = "dashboard-token-123"
    with serve_in_thread(create_app(ServiceSettings(db_url=db_copy, token=token))) as base:  # status cache on
        d.get(f"{base}/?run={rid}")
        wait_for(lambda: d.find_element(By.ID, "actions").is_displayed(), what="the action buttons")
        d.find_element(By.ID, "token").send_keys(token)
        d.find_element(By.ID, "pause-run").click()
        wait_for(lambda: d.find_element(By.ID, "run-state").text.lower() == "paused", what="the paused badge")
        assert d.execute_script(f"return fetch('runs/{rid}').then(r => r.json())")["state"] == "paused"
        d.find_element(By.ID, "resume-run").click()
        wait_for(lambda: d.find_element(By.ID, "run-state").text.lower() == "running", what="the running badge")
        # an unexplored minimum: explore it next from its detail panel
        mid = int(click_first(d, "#network circle.node.new", "data-minimum", "an unexplored minimum"))
        wait_for(lambda: d.find_elements(By.ID, "enqueue"), what="the enqueue button")[0].click()
        wait_for(lambda: d.execute_script(f"return fetch('runs/{rid}/minima/{mid}').then(r => r.json())")["state"] == "exploring",
                 what="the minimum to be exploring")
        assert severe_logs(d) == []


def test_read_only_dashboard_shows_no_actions(dashboard, runs):
    from selenium.webdriver.common.by import By

    base, d = dashboard
    d.get(f"{base}/?run={runs['paper2d']}")
    wait_for(lambda: d.find_element(By.ID, "c-minima").text.isdigit(), what="counts")
    time.sleep(0.5)
    assert not d.find_element(By.ID, "actions").is_displayed()


def test_configuration_view_draws_a_sphere_packing(dashboard, tmp_path):
    """A 3-D run (spheres, N = 32): the configuration view projects it on x-y, far spheres first and darker."""
    from selenium.webdriver.common.by import By

    from hydra_db.explore import first_minimum
    from hydra_db.params import HSMParams
    from hydra_db.store import open_db
    from hydra_db.store.dedup import energy_window
    from hydra_db.store.runs import create_run
    from hydra_db.systems import get_system
    from hydra_db_service import ServiceSettings, create_app

    system, params = get_system("spheres", n=32, phi=0.7, seed=1), HSMParams()
    first = first_minimum(system, params)
    url = f"sqlite:///{tmp_path / 'spheres.db'}"
    db = open_db(url, create=True, write=True)
    try:
        window = energy_window(system.potential, first.coords, first.energy, params.tol)
        rid = db.write(lambda s: create_run(s, system=system, params=params, seed=0, first=first,
                                            energy_window_min=window, energy_window_sad=window))
    finally:
        db.dispose()
    _, d = dashboard
    with serve_in_thread(create_app(ServiceSettings(db_url=url))) as base:
        d.get(f"{base}/?run={rid}")
        mid = int(click_first(d, "#network [data-minimum]", "data-minimum", "the minimum"))
        spheres = wait_for(lambda: d.find_elements(By.CSS_SELECTOR, "#config circle.sphere"), what="spheres")
        assert len(spheres) >= 32  # every sphere, plus periodic images across the x and y edges
        assert not d.find_elements(By.CSS_SELECTOR, "#config circle.disk")
        radii = sorted({round(float(c.get_attribute("r")), 6) for c in spheres})
        assert radii == sorted({round(float(r), 6) for r in system.potential.radii})  # to scale
        depth = [float(c.get_attribute("data-depth")) for c in spheres]
        assert depth == sorted(depth) and depth[0] < depth[-1]  # painted far (low z) to near
        same_size = [c for c in spheres if c.get_attribute("r") == spheres[0].get_attribute("r")]
        assert len({c.get_attribute("fill") for c in same_size}) > 1  # shaded by depth
        detail = d.execute_script(f"return fetch('runs/{rid}/minima/{mid}').then(r => r.json())")
        lines = d.find_elements(By.CSS_SELECTOR, "#config line.contact")
        assert len(lines) >= len(detail["contacts"]) > 0
        shot = tmp_path / "dashboard_spheres.png"
        d.save_screenshot(str(shot))
        assert shot.stat().st_size > 10_000
        assert severe_logs(d) == []


def test_saturation_barriers_and_downloads_of_every_view(dashboard, runs, client, store_db):
    """The paper's questions on the dashboard: the saturation curve, the barrier histogram, energies in ε, and a
    CSV (and SVG) download of every view whose content is the data the API serves."""
    import csv
    import io

    from selenium.webdriver.common.by import By

    from hydra_db.store.models import Edge

    base, d = dashboard
    rid = runs["paper2d"]
    d.get(f"{base}/?run={rid}")
    wait_for(lambda: d.find_elements(By.CSS_SELECTOR, "#saturation path.run-curve"), what="saturation curve")
    sat = client.get(f"/runs/{rid}/saturation").json()
    hist = client.get(f"/runs/{rid}/barriers").json()
    bars = d.find_elements(By.CSS_SELECTOR, "#barriers rect.hist-bar")
    assert [int(b.get_attribute("data-count")) for b in bars] == hist["counts"]
    assert sum(hist["counts"]) == count(store_db, Edge, run_id=rid)
    labels = " ".join(t.text for t in d.find_elements(By.CSS_SELECTOR, "#barriers .axis text, #dgraph .axis text"))
    assert "barrier E_saddle − E_minimum (ε)" in labels and "energy (ε)" in labels

    rows = list(csv.DictReader(io.StringIO(d.execute_script("return hydraDownloads.csv('saturation')"))))
    run_rows = [r for r in rows if r["curve"] == "run"]
    assert [int(r["distinct_saddles"]) for r in run_rows] == [int(v) for v in sat["run"]["saddles"]]
    assert {int(r["minimum_id"]) for r in rows if r["curve"] == "minimum"} == {c["minimum_id"] for c in sat["minima"]}
    barrier_rows = list(csv.DictReader(io.StringIO(d.execute_script("return hydraDownloads.csv('barriers')"))))
    assert [int(r["edges"]) for r in barrier_rows] == hist["counts"]

    # per minimum: one curve per minimum, the mean, and the diagonal
    d.find_element(By.CSS_SELECTOR, "#sat-choice button[data-sat=minimum]").click()
    curves = wait_for(lambda: d.find_elements(By.CSS_SELECTOR, "#saturation path.minimum-curve"), what="per-minimum curves")
    assert len(curves) == len(sat["minima"]) and d.find_elements(By.CSS_SELECTOR, "#saturation path.mean-curve")

    # every view has its buttons, and each one's content can be produced (the profile after a saddle is clicked)
    edges = wait_for(lambda: d.find_elements(By.CSS_SELECTOR, "#network path.edge"), what="edges")
    click(d, edges[0])
    wait_for(lambda: d.find_elements(By.CSS_SELECTOR, "#profile path"), what="profile")
    views = d.execute_script("return hydraDownloads.views")
    assert len(d.find_elements(By.CSS_SELECTOR, ".downloads [data-download=csv]")) == len(views) == 7
    assert len(d.find_elements(By.CSS_SELECTOR, ".downloads [data-download=png]")) == len(views) - 1  # not the table
    for view in views:
        text = d.execute_script(f"return hydraDownloads.csv('{view}')")
        assert len(text.splitlines()) >= 2, view
    for view in views:
        if view == "outcomes":
            continue  # a table: CSV only
        svg = d.execute_script(f"return hydraDownloads.svg('{view}')")
        assert svg.startswith("<svg") and 'xmlns="http://www.w3.org/2000/svg"' in svg, view
        png = d.execute_async_script(f"const done = arguments[0]; hydraDownloads.png('{view}').then(b => b.arrayBuffer())"
                                     ".then(a => done(Array.from(new Uint8Array(a).slice(0, 8))), e => done(String(e)))")
        assert png == [137, 80, 78, 71, 13, 10, 26, 10], (view, png)  # the PNG signature
    d.find_element(By.CSS_SELECTOR, ".downloads[data-view=barriers] [data-download=svg]").click()
    assert d.find_element(By.ID, "error").get_attribute("hidden") is not None
    # the driver is shared: a page of an earlier test may have logged failed polls of its own, stopped service
    assert [e for e in severe_logs(d) if "127.0.0.1:" not in e["message"] or base in e["message"]] == []

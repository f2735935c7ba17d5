"""Exploration with the real engine on the paper's Figure 2 surface (paper2d): exact critical points,
stop rules, exports, resume after the whole daemon is killed, CLI bad input."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import networkx as nx
import numpy as np
import pytest
from scipy.optimize import brentq
from sqlalchemy import func, select

from hydra_db.params import HSMParams
from hydra_db.store import open_db
from hydra_db.store.models import Minimum, Saddle, StringAttempt, Task
from hydra_db.store.read import page_edges, page_minima, page_saddles
from hydra_db.systems import get_system

PARAMS = HSMParams()
HYDRA = [sys.executable, "-m", "hydra_db"]


# -- the analytic critical points of E = x^2 + y^2 + sin(pi x) + cos(pi y) ------------------------
def _roots(f, lo=-3.0, hi=3.0, n=6001):
    """All roots of f on [lo, hi] (brentq on sign changes of a fine grid, exact grid zeros kept)."""
    xs = np.linspace(lo, hi, n)
    v = f(xs)
    out = [float(xs[i]) for i in range(n) if v[i] == 0.0]
    out += [brentq(f, xs[i], xs[i + 1], xtol=1e-14) for i in range(n - 1) if v[i] * v[i + 1] < 0]
    return sorted(out)


def analytic_critical_points():
    """The separable surface: dE/dx = 2x + pi cos(pi x) = 0 and dE/dy = 2y - pi sin(pi y) = 0; the Hessian is
    diag(2 - pi^2 sin(pi x), 2 - pi^2 cos(pi y)). Returns (minima, index-1 saddles) as (k, 2) arrays."""
    xr = _roots(lambda x: 2 * x + np.pi * np.cos(np.pi * x))
    yr = _roots(lambda y: 2 * y - np.pi * np.sin(np.pi * y))
    minima, saddles = [], []
    for x in xr:
        for y in yr:
            n_neg = int(2 - np.pi**2 * np.sin(np.pi * x) < 0) + int(2 - np.pi**2 * np.cos(np.pi * y) < 0)
            (minima if n_neg == 0 else saddles if n_neg == 1 else []).append((x, y))
    return np.array(minima), np.array(saddles)


def energy(p):
    x, y = p
    return x * x + y * y + np.sin(np.pi * x) + np.cos(np.pi * y)


def _coords(rows):
    return np.array([np.ravel(r["coords"]) for r in rows])


def _match(found: np.ndarray, expected: np.ndarray, tol=1e-6):
    """Each found point within tol of a distinct expected point."""
    assert len(found) == len(expected), (found, expected)
    d = np.linalg.norm(found[:, None, :] - expected[None, :, :], axis=2)
    assign = d.argmin(axis=1)
    assert sorted(assign) == list(range(len(expected))), d
    assert d.min(axis=1).max() <= tol, d.min(axis=1)
    return assign


def test_analytic_reference_is_what_we_think():
    minima, saddles = analytic_critical_points()
    assert len(minima) == 4 and len(saddles) == 4  # 3 x-roots (min, max, min) times 3 y-roots (min, 0, min)
    start = np.array(get_system("paper2d").start)
    assert np.min(np.linalg.norm(minima - start, axis=1)) < 1e-9


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    """paper2d explored to completion (the surface has finitely many critical points) with 2 workers."""
    from hydra_db.explore import explore

    url = f"sqlite:///{tmp_path_factory.mktemp('full') / 'hydra.db'}"
    result = explore(url, get_system("paper2d"), PARAMS, workers=2, lease_s=20.0)
    return url, result


def test_full_exploration_finds_exactly_the_analytic_points(full_run):
    url, result = full_run
    assert result.finished
    minima, saddles = analytic_critical_points()
    db = open_db(url, write=False)
    mins = page_minima(db, result.run_id, 0, 100, with_coords=True)
    sads = page_saddles(db, result.run_id, 0, 100, with_coords=True)
    _match(_coords(mins), minima)
    s_assign = _match(_coords(sads), saddles)
    assert all(m["n_negative"] == 0 and m["explore_state"] == "explored" for m in mins)
    assert all(s["n_negative"] == 1 and s["grad_max"] <= 1e-8 and s["descent_state"] == "done" for s in sads)
    for row in mins + sads:
        assert row["energy"] == pytest.approx(energy(np.ravel(row["coords"])), abs=1e-12)
    # every analytic saddle joins the two minima on either side of it along its unstable axis
    edges = page_edges(db, result.run_id, 0, 100)
    by_id = {m["id"]: np.ravel(m["coords"]) for m in mins}
    for s, k in zip(sads, s_assign):
        linked = sorted(tuple(np.round(by_id[e["minimum_id"]], 6)) for e in edges if e["saddle_id"] == s["id"])
        sx, sy = saddles[k]
        xs_min = [m for m in minima if abs(m[1] - sy) < 1e-9] if abs(sy) > 1e-6 else [m for m in minima if abs(m[0] - sx) < 1e-9]
        assert linked == sorted(tuple(np.round(m, 6)) for m in xs_min)
        for e in edges:
            if e["saddle_id"] == s["id"]:
                assert e["barrier"] == pytest.approx(s["energy"] - energy(by_id[e["minimum_id"]]), abs=1e-9)
    # one attempt per (minimum, string), every task done
    counts = db.read(lambda q: q.execute(select(StringAttempt.minimum_id, func.count()).group_by(StringAttempt.minimum_id)).all())
    assert sorted(n for _, n in counts) == [PARAMS.n_strings] * 4
    assert result.status["tasks"] == {"todo": 0, "running": 0, "done": 4 * PARAMS.n_strings + 4, "failed": 0}
    db.dispose()


def test_climbs_heading_into_a_stored_saddle_stop_early_as_duplicates(full_run):
    """24 strings per minimum and only 2 saddles per basin: most strings rediscover a saddle that an earlier
    string stored, and the worker hands those to the engine (known_saddles), which stops them early."""
    from hydra_db.store.models import Edge

    url, result = full_run
    db = open_db(url, write=False)
    rows = db.read(lambda q: q.execute(select(StringAttempt.minimum_id, StringAttempt.status, StringAttempt.outcome,
                                              StringAttempt.saddle_id, StringAttempt.grad_calls)
                                       .where(StringAttempt.run_id == result.run_id)).all())
    edges = set(db.read(lambda q: q.execute(select(Edge.minimum_id, Edge.saddle_id)).all()))
    db.dispose()
    early = [r for r in rows if r.status == "known_saddle"]
    full = [r for r in rows if r.outcome == "new_saddle"]
    assert early, "no climb stopped early although most strings are duplicates"
    for r in early:
        assert r.outcome == "duplicate" and (r.minimum_id, r.saddle_id) in edges
    # stopping early is cheaper than the climbs that found the saddles
    assert np.median([r.grad_calls for r in early]) < np.median([r.grad_calls for r in full])


def test_json_export_round_trips_through_networkx(full_run, tmp_path):
    from hydra_db.store.export import export_graph

    url, result = full_run
    db = open_db(url, write=False)
    out = tmp_path / "g.json"
    info = export_graph(db, result.run_id, "json", str(out))
    g = nx.node_link_graph(json.loads(out.read_text()), edges="edges")
    assert g.number_of_nodes() == 8 == info["nodes"] and g.number_of_edges() == 8 == info["edges"]
    for n, a in g.nodes(data=True):
        assert a["kind"] in ("minimum", "saddle") and np.shape(a["coords"]) == (1, 2)
    for u, v, a in g.edges(data=True):
        assert g.nodes[u]["kind"] == "minimum" and g.nodes[v]["kind"] == "saddle"
        path = np.array(a["path"])
        np.testing.assert_allclose(path[0], np.ravel(g.nodes[u]["coords"]), atol=1e-9)
        np.testing.assert_allclose(path[-1], np.ravel(g.nodes[v]["coords"]), atol=1e-9)
        assert a["barrier"] == pytest.approx(g.nodes[v]["energy"] - g.nodes[u]["energy"])
        assert len(a["path_energies"]) == len(path) == PARAMS.mep_images
    for fmt, reader in (("graphml", nx.read_graphml), ("gexf", nx.read_gexf)):
        path = tmp_path / f"g.{fmt}"
        export_graph(db, result.run_id, fmt, str(path))
        h = reader(str(path))
        assert h.number_of_nodes() == 8 and h.number_of_edges() == 8
        node = next(iter(h.nodes(data=True)))[1]
        assert np.shape(json.loads(node["coords"])) == (1, 2)
    files = export_graph(db, result.run_id, "csv", str(tmp_path / "g.csv"))["files"]
    assert [sum(1 for _ in open(f)) for f in files] == [9, 9]  # header + 8 rows each
    db.dispose()


def test_max_energy_stops_exploration(tmp_path):
    """max_energy = 0 explores only the two global minima (E = -0.964); their saddles lead to the two upper
    minima (E = 0.679), stored but not explored; the saddle between the upper minima is never reached."""
    from hydra_db.explore import explore

    url = f"sqlite:///{tmp_path / 'h.db'}"
    result = explore(url, get_system("paper2d"), PARAMS, workers=2, max_energy=0.0, lease_s=20.0)
    minima, saddles = analytic_critical_points()
    db = open_db(url, write=False)
    mins = page_minima(db, result.run_id, 0, 100, with_coords=True)
    sads = page_saddles(db, result.run_id, 0, 100, with_coords=True)
    _match(_coords(mins), minima)
    expected_saddles = np.array([s for s in saddles if not (s[0] > 1.0 and abs(s[1]) < 1e-6)])
    _match(_coords(sads), expected_saddles)
    explored = sorted(m["energy"] for m in mins if m["explore_state"] == "explored")
    assert len(explored) == 2 and max(explored) < 0
    assert result.finished and result.status["state"] == "done"
    db.dispose()


# -- resume after the whole daemon is killed ------------------------------------------------------
def _cli(*args, **kw):
    return subprocess.run(HYDRA + list(args), capture_output=True, text=True, timeout=600, **kw)


def test_resume_after_daemon_killed(tmp_path, full_run):
    url = f"sqlite:///{tmp_path / 'r.db'}"
    # one task per claim, so commits come one string at a time: a warm engine explores all of paper2d in well
    # under a second, and batched claims could commit the last strings before the poll below sees 20
    cmd = HYDRA + ["explore", "--db", url, "--system", "paper2d", "--workers", "2", "--quiet", "--lease", "300",
                   "--batch-seconds", "0"]
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    db = open_db(url, create=True)
    # kill the whole process group (explore + its workers) once some climbs are committed
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        n = db.read(lambda s: s.execute(select(func.count()).select_from(StringAttempt)).scalar())
        if n >= 20:
            break
        time.sleep(0.002)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    before = db.read(lambda s: s.execute(select(func.count()).select_from(StringAttempt)).scalar())
    running = db.read(lambda s: s.execute(select(func.count()).where(Task.state == "running")).scalar())
    assert 20 <= before < 4 * PARAMS.n_strings
    # run again: dead local workers' leases are released at once, the run continues to the end
    t0 = time.monotonic()
    done = _cli("explore", "--db", url, "--workers", "2", "--quiet")
    assert done.returncode == 0, done.stderr
    assert "finished" in done.stdout
    # did not wait out the 300 s leases (the resumed run itself takes 10-30 s here, depending on the load)
    assert time.monotonic() - t0 < 150
    full_url, full = full_run
    ref = open_db(full_url, write=False)
    for model in (Minimum, Saddle):
        a = db.read(lambda s: sorted(np.frombuffer(c).round(6).tolist() for c in s.execute(select(model.coords)).scalars()))
        b = ref.read(lambda s: sorted(np.frombuffer(c).round(6).tolist() for c in s.execute(select(model.coords)).scalars()))
        assert a == b  # the same states as the uninterrupted run (seeds do not depend on the schedule)
    attempts = db.read(lambda s: s.execute(select(StringAttempt.minimum_id, StringAttempt.string_index)).all())
    assert len(attempts) == len(set(attempts)) == 4 * PARAMS.n_strings  # nothing repeated, nothing lost
    tasks = db.read(lambda s: s.execute(select(Task.state, func.count()).group_by(Task.state)).all())
    assert dict(tasks) == {"done": 4 * PARAMS.n_strings + 4}
    print(f"\nresume: killed with {before} strings committed and {running} tasks running; resumed to the end")
    ref.dispose()
    db.dispose()


# -- CLI bad input --------------------------------------------------------------------------------
def test_cli_refuses_changed_system_or_params_and_writes_nothing(full_run, tmp_path):
    import shutil

    url, _ = full_run
    path = url[len("sqlite:///"):]
    copy = tmp_path / "copy.db"
    shutil.copy(path, copy)
    digest = open(copy, "rb").read()
    curl = f"sqlite:///{copy}"
    r = _cli("explore", "--db", curl, "--n-strings", "8", "--quiet")
    assert r.returncode == 2 and "n_strings: stored 24, given 8" in r.stderr
    r = _cli("explore", "--db", curl, "--system", "muller-brown", "--quiet")
    assert r.returncode == 2 and "differs" in r.stderr
    r = _cli("explore", "--db", curl, "--seed", "5", "--quiet")
    assert r.returncode == 2 and "seed" in r.stderr
    r = _cli("worker", "--db", curl, "--tol", "0.5")
    assert r.returncode == 2 and "tol" in r.stderr
    assert open(copy, "rb").read() == digest
    r = _cli("status", "--db", "postgresql+psycopg://nobody@127.0.0.1:1/x")
    assert r.returncode == 1 and "cannot open database" in r.stderr
    r = _cli("explore", "--db", curl, "--max-minima", "-3")
    assert r.returncode == 2 and "max-minima" in r.stderr
    r = _cli("worker", "--db", curl, "--batch-seconds", "-1")
    assert r.returncode == 2 and "--batch-seconds must be between 0 and a quarter of the lease" in r.stderr
    assert open(copy, "rb").read() == digest
    fresh = tmp_path / "never.db"
    r = _cli("explore", "--db", f"sqlite:///{fresh}", "--batch-seconds", "100", "--quiet")
    assert r.returncode == 2 and "--batch-seconds" in r.stderr and not fresh.exists()  # refused before creating it
    r = _cli("status", "--db", curl, "--json")
    assert r.returncode == 0 and json.loads(r.stdout)[0]["minima"]["total"] == 4

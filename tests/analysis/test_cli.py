"""`hydra-db analyze ...`, `hydra-db tune`, `hydra-db plot ...` end to end on a stored paper2d run."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hydra_db.analysis.dbread import load_run
from hydra_db.cli import main
from hydra_db.params import HSMParams

from .conftest import build_run


def run_cli(*argv) -> int:
    return main([str(a) for a in argv])


def read(path):
    with open(path) as fh:
        return json.load(fh)


def test_analyze_pairwise_from_the_store(paper2d_db, tmp_path, capsys):
    assert run_cli("analyze", "pairwise", "--db", paper2d_db, "--out", tmp_path, "--no-progress") == 0
    data = read(tmp_path / "pairwise.json")
    assert (tmp_path / "pairwise.png").stat().st_size > 5000
    run = load_run(paper2d_db)
    sets = {s["kind"]: s for s in data["sets"]}
    assert sets["minima"]["n_points"] == len(run.minima) and sets["saddles"]["n_points"] == len(run.saddles)
    n = len(run.minima)
    assert sets["minima"]["n_pairs"] == n * (n - 1) // 2 == sum(sets["minima"]["histogram"]["counts"])
    # the stored minima are distinct under the run's tol, so the suggestion must keep them apart
    assert data["suggested"]["tol_min"] < 10 ** min(sets["minima"]["log10_distances"]) == 10 ** sets["minima"]["log10_min"]
    assert data["suggested"]["tol"] == min(data["suggested"]["tol_min"], data["suggested"]["tol_sad"])
    assert "suggested" in capsys.readouterr().out


def test_analyze_basin_radius_from_the_store(paper2d_db, tmp_path):
    assert run_cli("analyze", "basin-radius", "--db", paper2d_db, "--out", tmp_path, "--deltas", "0.1:1.2:12",
                   "--n-directions", "8", "--processes", "1", "--no-progress") == 0
    data = read(tmp_path / "basin-radius.json")
    assert (tmp_path / "basin-radius.png").exists()
    f = np.array(data["fraction"])
    assert f.shape == (len(load_run(paper2d_db).minima), 12)
    assert np.allclose(data["mean_fraction"], f.mean(axis=0))
    assert data["suggested"]["dist_ext"] in data["deltas"]
    assert f[:, 0].min() == 1.0  # a 0.1 kick stays inside every paper2d basin (nearest saddles are >= 0.58 away)


def test_analyze_saddles_uses_the_stored_attempts(paper2d_db, tmp_path, capsys):
    assert run_cli("analyze", "saddles", "--db", paper2d_db, "--out", tmp_path, "--grid", "4,8,12", "--no-progress") == 0
    data = read(tmp_path / "saddles.json")
    for name in ("saddles.png", "saddles-histograms.png", "saddles-efficiency.png", "saddles-barrier.png"):
        assert (tmp_path / name).exists()
    assert "no strings recomputed" in data["source"]
    run = load_run(paper2d_db)
    # recompute n_unique at K=12 directly from the stored attempt rows
    for mid, counts in zip(data["minima"], data["n_unique"]):
        stored = {sid for _, sid, _ in run.attempts[mid][:12] if sid is not None}
        assert counts[-1] == len(stored)
    K = np.array(data["K"])
    n_unique = np.array([[len({sid for _, sid, _ in run.attempts[m][:k] if sid is not None}) for k in K]
                         for m in data["minima"]])
    assert np.allclose(data["efficiency"], (n_unique / K).mean(axis=0))
    assert data["suggested"]["n_strings"] >= 1


def test_plots_of_the_store(paper2d_db, tmp_path):
    assert run_cli("plot", "disconnectivity", "--db", paper2d_db, "--out", tmp_path, "--levels", "10") == 0
    tree = read(tmp_path / "disconnectivity.json")
    run = load_run(paper2d_db, states=False)
    assert tree["n_minima"] == len(run.minima)
    leaves = [n for n in tree["nodes"] if n["leaf"]]
    assert sorted(n["minima"][0] for n in leaves) == sorted(m.id for m in run.minima)
    assert run_cli("plot", "network", "--db", paper2d_db, "--out", tmp_path) == 0
    net = read(tmp_path / "network.json")
    assert {n["id"] for n in net["nodes"]} == {m.id for m in run.minima}
    assert run_cli("plot", "path", "1", "--db", paper2d_db, "--out", tmp_path) == 0
    path = read(tmp_path / "path.json")
    assert path["s"][0] == 0.0 and path["s"][-1] == pytest.approx(1.0)
    assert np.all(np.diff(path["s"]) >= 0)
    saddle = next(s for s in run.saddles if s.id == path["saddle_id"])
    assert max(path["energy"]) == pytest.approx(saddle.energy, abs=1e-9)


def test_tune_writes_a_parameter_file_explore_accepts(tmp_path, capsys):
    out = tmp_path / "tune"
    assert run_cli("tune", "--system", "paper2d", "--dist-ext", "0.3", "--n-minima", "2", "--grid", "4,8",
                   "--deltas", "0.1:1.2:12", "--n-directions", "6", "--processes", "1", "--out", out,
                   "--no-progress") == 0
    p = HSMParams.from_file(str(out / "params.json"))
    t = read(out / "tune.json")
    assert t["suggested"]["dist_ext"] == p.dist_ext == read(out / "basin-radius.json")["suggested"]["dist_ext"]
    assert t["suggested"]["n_strings"] == p.n_strings == read(out / "saddles.json")["suggested"]["n_strings"]
    assert p.tol <= read(out / "pairwise.json")["suggested"]["tol"]  # rounded down to one significant digit
    assert "explore --params" in capsys.readouterr().out
    # and explore runs with it
    url = f"sqlite:///{tmp_path / 'tuned.db'}"
    assert run_cli("explore", "--db", url, "--system", "paper2d", "--params", out / "params.json", "--max-minima", "1",
                   "--workers", "1", "--quiet") == 0
    stored = load_run(url, states=False, attempts=True)
    assert stored.params.dist_ext == p.dist_ext and stored.params.n_strings == p.n_strings
    assert len(stored.attempts[stored.minima[0].id]) == p.n_strings


# ------------------------------------------------------------------ bad input
def test_unknown_run_is_a_clear_error(paper2d_db, tmp_path, capsys):
    assert run_cli("analyze", "pairwise", "--db", paper2d_db, "--run", "99", "--out", tmp_path) == 2
    assert "no run 99" in capsys.readouterr().err


@pytest.mark.parametrize("grid, message", [("", "at least 1"), ("8,4", "strictly increasing"), ("4,x", "cannot read"),
                                           ("0.5,2", "integers")])
def test_bad_string_grid_is_a_clear_error(paper2d_db, tmp_path, capsys, grid, message):
    assert run_cli("analyze", "saddles", "--db", paper2d_db, "--grid", grid, "--out", tmp_path) == 2
    assert message in capsys.readouterr().err


def test_bad_delta_grid_is_a_clear_error(paper2d_db, tmp_path, capsys):
    assert run_cli("analyze", "basin-radius", "--db", paper2d_db, "--deltas", "0.3,0.2,0.1", "--out", tmp_path) == 2
    assert "strictly increasing" in capsys.readouterr().err


def test_too_few_minima_says_how_many_are_needed(tmp_path, capsys):
    url = f"sqlite:///{tmp_path / 'one.db'}"
    build_run(url, max_minima=1, n_strings=6)
    assert run_cli("analyze", "saddles", "--db", url, "--grid", "3,6", "--stored-only", "--out", tmp_path) == 2
    err = capsys.readouterr().err
    assert "at least 2 minima with 6 stored string attempts" in err
    # One explored paper2d minimum has 2 saddles on its basin boundary, so the run holds at most 3 minima
    # and 2 saddles: too few for a pairwise histogram.
    run = load_run(url)
    assert len(run.minima) <= 3 and len(run.saddles) <= 2
    assert run_cli("analyze", "pairwise", "--db", url, "--out", tmp_path) == 2
    assert "needs at least 4 minima or 4 saddles" in capsys.readouterr().err


def test_analyze_saddles_climbs_fresh_strings_when_the_run_has_too_few(paper2d_db, tmp_path, capsys):
    # the stored run sent 12 strings per minimum; a grid up to 16 needs fresh climbs from the stored minima
    assert run_cli("analyze", "saddles", "--db", paper2d_db, "--grid", "8,16", "--processes", "1", "--out", tmp_path,
                   "--no-progress") == 0
    data = read(tmp_path / "saddles.json")
    assert "16 fresh strings" in data["source"] and "climbing 16 fresh strings" in capsys.readouterr().err
    assert len(data["minima"]) == len(load_run(paper2d_db).minima)
    # a paper2d basin is a rectangle with at most 4 saddles on its boundary
    assert np.all(np.array(data["n_unique"]) <= 4) and np.all(np.diff(data["n_unique"], axis=1) >= 0)


def test_analyze_from_scratch_on_paper2d(tmp_path):
    out = tmp_path / "scratch"
    assert run_cli("analyze", "pairwise", "--system", "paper2d", "--dist-ext", "0.3", "--n-minima", "3", "--strings",
                   "8", "--processes", "1", "--out", out, "--no-progress") == 0
    data = read(out / "pairwise.json")
    sad = next(s for s in data["sets"] if s["kind"] == "saddles")
    # every converged string's saddle is kept, so copies of a saddle form the lower population
    assert sad["n_points"] > 4 and sad["suggestion"]["gap"] is not None
    gap = sad["suggestion"]["gap"]
    assert gap["lower"] < -6 and gap["upper"] > -1
    assert run_cli("analyze", "saddles", "--system", "paper2d", "--dist-ext", "0.3", "--n-minima", "2", "--grid",
                   "4,8", "--processes", "1", "--out", out, "--no-progress") == 0
    assert "8 fresh strings from each of 2 minima" in read(out / "saddles.json")["source"]


def test_plot_path_by_saddle_id(paper2d_db, tmp_path):
    run = load_run(paper2d_db, states=False)
    sid = run.saddles[0].id
    assert run_cli("plot", "path", sid, "--saddle", "--db", paper2d_db, "--out", tmp_path) == 0
    data = read(tmp_path / "path.json")
    assert data["saddle_id"] == sid and len(data["path_ids"]) == 2  # both halves: minimum -> saddle -> minimum
    assert data["energy"][data["saddle_index"]] == pytest.approx(run.saddles[0].energy, abs=1e-9)
    assert run_cli("plot", "path", 10**6, "--saddle", "--db", paper2d_db, "--out", tmp_path) == 2


@pytest.mark.parametrize("argv, message", [
    (["analyze", "basin-radius", "--seed", "-1"], "--seed: must be an integer >= 0"),
    (["analyze", "basin-radius", "--n-directions", "0"], "--n-directions: must be an integer >= 1"),
    (["analyze", "pairwise", "--max-points", "1"], "--max-points: must be an integer >= 2"),
    (["tune", "--n-minima", "1"], "--n-minima: must be an integer >= 2"),
    (["plot", "disconnectivity", "--levels", "0"], "--levels: must be an integer >= 1"),
])
def test_bad_counts_are_refused_by_the_parser(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        run_cli(*argv)
    assert exc.value.code == 2 and message in capsys.readouterr().err


def test_the_analyses_read_the_network_through_the_store_reader(paper2d_db):
    """load_run goes through store.read.iter_graph: the same minima, saddles (ids, energies, coordinates) and
    edges as the tables hold, and a graph with the export's node ids ("m<id>" / "s<id>")."""
    import networkx as nx
    from sqlalchemy import select

    from hydra_db.store.arrays import from_bytes
    from hydra_db.store.db import open_db
    from hydra_db.store.models import Edge, Minimum, Saddle
    from hydra_db.store.read import read_graph

    run = load_run(paper2d_db, attempts=False)
    db = open_db(paper2d_db, write=False)
    try:
        tables = db.read(lambda s: {
            "minima": [(r.id, r.energy, from_bytes(r.coords)) for r in
                       s.execute(select(Minimum).where(Minimum.run_id == run.run_id).order_by(Minimum.id)).scalars()],
            "saddles": [(r.id, r.energy, from_bytes(r.coords)) for r in
                        s.execute(select(Saddle).where(Saddle.run_id == run.run_id).order_by(Saddle.id)).scalars()],
            "edges": [(r.minimum_id, r.saddle_id) for r in
                      s.execute(select(Edge).where(Edge.run_id == run.run_id).order_by(Edge.id)).scalars()]})
        exported = read_graph(db, run.run_id, coords=False, paths=False, directed=False)
    finally:
        db.dispose()
    assert len(tables["minima"]) >= 2 and tables["edges"]  # a real network to compare
    for rows, stored in ((run.minima, tables["minima"]), (run.saddles, tables["saddles"])):
        assert [(r.id, r.energy) for r in rows] == [(i, e) for i, e, _ in stored]
        for r, (_, _, x) in zip(rows, stored):
            np.testing.assert_array_equal(r.coords, x)
    assert run.edges == tables["edges"]
    g = run.graph()
    assert set(g.nodes) == set(exported.nodes) == ({f"m{i}" for i, _, _ in tables["minima"]}
                                                   | {f"s{i}" for i, _, _ in tables["saddles"]})
    assert {frozenset(e) for e in g.edges} == {frozenset(e) for e in exported.edges} == {
        frozenset((f"m{m}", f"s{s}")) for m, s in tables["edges"]}
    for n, d in g.nodes(data=True):
        assert (d["kind"], d["energy"], d["db_id"]) == tuple(exported.nodes[n][k] for k in ("kind", "energy", "db_id"))
    assert not isinstance(g, nx.DiGraph)  # the analyses walk neighbours both ways


def test_the_short_exploration_is_the_stored_exploration_loop(tmp_path):
    """explore_minima runs the loop `hydra-db explore` runs (prepare_run + a queue worker): on the same system,
    parameters and seed it finds the same minima, saddles and edges as a stored run, and its minima are
    pairwise distinct under the identity distance."""
    from hydra_db.analysis.sampling import explore_minima
    from hydra_db.identity import identity_distance
    from hydra_db.systems import get_system

    from .conftest import PAPER2D_PARAMS

    system, params = get_system("paper2d"), HSMParams(**PAPER2D_PARAMS)
    ex = explore_minima(system, params, 2, seed=5)
    url = f"sqlite:///{tmp_path / 'stored.db'}"
    stored = load_run(url, build_run(url, max_minima=2, seed=5), attempts=True)
    assert len(ex.minima) >= 2 and ex.n_steps == 2 == len(stored.attempts)
    assert ex.energies == [m.energy for m in stored.minima]
    assert ex.saddle_energies == [s.energy for s in stored.saddles]
    ids_m = [m.id for m in stored.minima]
    ids_s = [s.id for s in stored.saddles]
    assert ex.edges == [(ids_m.index(m), ids_s.index(s)) for m, s in stored.edges]
    for i in range(len(ex.minima)):
        for j in range(i + 1, len(ex.minima)):
            assert identity_distance(system.potential, ex.minima[i], ex.minima[j]) > params.tol_min

"""The JSON API over a database filled by a real exploration: every figure is checked against the store,
the potential, or an independent computation."""

from __future__ import annotations

import io
import json
import math

import networkx as nx
import numpy as np
import pytest

from hydra_db.store.models import Edge, Minimum, Path, Saddle, StringAttempt, Task
from hydra_db.systems import get_system
from svc_support import all_rows, count, stored_graph


def test_health_reports_database_and_mode(client):
    body = client.get("/health").json()
    assert body["status"] == "ok" and body["database"] == "ok"
    assert body["writable"] is False


def test_runs_list_matches_the_store(client, runs, store_db):
    from hydra_db.store.read import list_runs

    api = {r["id"]: r for r in client.get("/runs").json()}
    stored = {r["id"]: r for r in list_runs(store_db)}
    assert set(api) == set(stored) == set(runs.values())
    for rid, r in stored.items():
        assert api[rid]["system"] == r["system_name"]
        assert api[rid]["parameters"] == r["params"]
        assert api[rid]["method"] == r["method"] and api[rid]["state"] == r["state"]
    assert api[runs["paper2d"]]["ndof"] == 2
    assert api[runs["paper24"]]["ndof"] == 48
    assert api[runs["paper24"]]["system_spec"]["kind"] == "soft_disks"
    assert "positions" not in api[runs["paper24"]]["system_spec"]


def test_cli_status_json_is_the_service_status(client, runs, db_url, capsys):
    """`hydra-db status --json` prints the /runs/{run}/status schema (store.status.StatusOut), one object per
    run, with the same counts (the clock-dependent fields aside)."""
    from hydra_db.cli import main

    assert main(["status", "--db", db_url, "--json"]) == 0
    printed = {st["run_id"]: st for st in json.loads(capsys.readouterr().out)}
    assert set(printed) == set(runs.values())
    clocked = {"generated_at", "age_s", "compute_ms", "throughput", "workers"}
    for rid in runs.values():
        served = client.get(f"/runs/{rid}/status").json()
        assert set(printed[rid]) == set(served)
        assert {k: v for k, v in printed[rid].items() if k not in clocked} == \
            {k: v for k, v in served.items() if k not in clocked}
        assert printed[rid]["lowest_energy"] == pytest.approx(min(m["energy"] for m in client.get(
            f"/runs/{rid}/minima", params={"sort": "energy", "limit": 1}).json()["items"]))


@pytest.mark.parametrize("system", ["paper2d", "paper24"])
def test_status_counts_equal_the_tables(client, runs, store_db, system):
    rid = runs[system]
    s = client.get(f"/runs/{rid}/status").json()
    m = s["minima"]
    assert m["total"] == count(store_db, Minimum, run_id=rid) > 0
    assert m["explored"] == count(store_db, Minimum, run_id=rid, explore_state="explored")
    assert m["unexplored"] == count(store_db, Minimum, run_id=rid, explore_state="new")
    assert m["in_progress"] == count(store_db, Minimum, run_id=rid, explore_state="exploring")
    assert m["total"] == m["explored"] + m["unexplored"] + m["in_progress"]
    assert s["saddles"] == count(store_db, Saddle, run_id=rid) > 0
    assert s["edges"] == count(store_db, Edge, run_id=rid)
    # connections: saddles with two edges, counted here the slow, obvious way
    per_saddle = {}
    for e in all_rows(store_db, Edge, rid):
        per_saddle.setdefault(e.saddle_id, set()).add(e.minimum_id)
    assert s["connections"] == sum(len(v) == 2 for v in per_saddle.values())
    assert sum(s["tasks"].values()) == count(store_db, Task, run_id=rid)
    assert s["tasks"]["done"] == count(store_db, Task, run_id=rid, state="done")
    attempts = all_rows(store_db, StringAttempt, rid)
    assert s["strings"]["total"] == len(attempts)
    for outcome in {a.outcome for a in attempts}:
        assert s["strings"]["outcomes"][outcome] == sum(a.outcome == outcome for a in attempts)
    reached = sum(a.outcome in ("new_saddle", "duplicate") for a in attempts)
    assert s["strings"]["saddle_rate"] == pytest.approx(reached / len(attempts))
    # the exploration just ran: its minima were all found within the throughput window
    assert sum(b["minima"] for b in s["throughput"]["minutes"]) == m["total"]
    assert s["workers_alive"] == 0 and all(w["state"] == "stopped" for w in s["workers"])  # the worker has exited
    assert len(s["workers"]) >= 1


def walk(client, path, **params):
    items, after, pages = [], None, 0
    while True:
        query = dict(params, **({"after": after} if after else {}))
        page = client.get(path, params=query).json()
        items += page["items"]
        pages += 1
        after = page["next_after"]
        if after is None:
            return items, pages


@pytest.mark.parametrize("sort", ["energy", "id"])
def test_minima_keyset_pages_cover_every_minimum_once(client, runs, store_db, sort):
    rid = runs["paper24"]
    stored = all_rows(store_db, Minimum, rid)
    items, pages = walk(client, f"/runs/{rid}/minima", limit=3, sort=sort)
    assert [i["id"] for i in items] == [m.id for m in sorted(stored, key=(lambda m: (m.energy, m.id)) if sort == "energy" else (lambda m: m.id))]
    assert pages == math.ceil(len(stored) / 3) + (len(stored) % 3 == 0)  # a full last page is followed by an empty one at most
    energies = [i["energy"] for i in items]
    if sort == "energy":
        assert energies == sorted(energies)


def test_minima_filters_by_energy_and_state(client, runs, store_db):
    rid = runs["paper24"]
    stored = all_rows(store_db, Minimum, rid)
    energies = sorted(m.energy for m in stored)
    lo, hi = energies[1], energies[-2]
    items, _ = walk(client, f"/runs/{rid}/minima", limit=1000, emin=lo, emax=hi)
    assert {i["id"] for i in items} == {m.id for m in stored if lo <= m.energy <= hi}
    items, _ = walk(client, f"/runs/{rid}/minima", state="explored")
    assert {i["id"] for i in items} == {m.id for m in stored if m.explore_state == "explored"}


def test_saddle_pages_cover_every_saddle(client, runs, store_db):
    rid = runs["paper24"]
    stored = all_rows(store_db, Saddle, rid)
    items, _ = walk(client, f"/runs/{rid}/saddles", limit=2)
    assert [i["id"] for i in items] == [s.id for s in sorted(stored, key=lambda s: (s.energy, s.id))]


@pytest.mark.parametrize("system", ["paper2d", "paper24"])
def test_minimum_detail_is_a_verified_minimum_of_the_potential(client, runs, store_db, system):
    rid = runs[system]
    potential = get_system(system).potential
    for m in all_rows(store_db, Minimum, rid):
        d = client.get(f"/runs/{rid}/minima/{m.id}").json()
        x = np.array(d["coords"])
        assert x.size == potential.ndof
        assert d["energy"] == pytest.approx(potential.energy(x), rel=1e-12, abs=1e-12)
        assert np.max(np.abs(potential.gradient(x))) < 1e-6  # a refined minimum
        lowest = np.linalg.eigvalsh(potential.hessian(x))[:len(d["eigenvalues"])]
        assert np.allclose(d["eigenvalues"], lowest, rtol=1e-6, atol=1e-8)
        assert d["n_negative"] == 0
        assert sorted(map(tuple, d["contacts"])) == sorted(map(tuple, potential.contact_pairs(x).tolist()))
        assert d["rattlers"] == np.flatnonzero(potential.rattler_mask(x)).tolist()
        for nb in d["neighbours"]:
            saddle = client.get(f"/runs/{rid}/saddles/{nb['saddle_id']}").json()
            assert nb["barrier"] == pytest.approx(saddle["energy"] - d["energy"])
            if nb["minimum_id"] is not None and nb["minimum_id"] != m.id:
                other = client.get(f"/runs/{rid}/minima/{nb['minimum_id']}").json()
                assert nb["barrier_back"] == pytest.approx(saddle["energy"] - other["energy"])
                assert set(saddle["minima"]) == {m.id, nb["minimum_id"]}


def test_every_stored_saddle_is_index_one(client, runs, store_db):
    rid = runs["paper24"]
    potential = get_system("paper24").potential
    for s in all_rows(store_db, Saddle, rid):
        d = client.get(f"/runs/{rid}/saddles/{s.id}").json()
        x = np.array(d["coords"])
        ev = np.linalg.eigvalsh(potential.hessian(x))
        assert d["n_negative"] == 1 == int(np.sum(ev < -1e-8))
        assert d["eigenvalues"][0] < 0 < d["eigenvalues"][1]
        minima = {mid: client.get(f"/runs/{rid}/minima/{mid}").json()["energy"] for mid in d["minima"]}
        assert d["barriers"] == pytest.approx([d["energy"] - minima[mid] for mid in d["minima"]])
        assert d["minima"][0] == s.found_from_minimum_id


def test_path_runs_minimum_saddle_minimum_on_the_normalised_arclength(client, runs, store_db):
    rid = runs["paper24"]
    potential = get_system("paper24").potential
    paths = all_rows(store_db, Path, rid)
    assert paths
    for path in paths:
        p = client.get(f"/runs/{rid}/paths/{path.id}").json()
        s, e, images = np.array(p["s"]), np.array(p["energies"]), np.array(p["images"])
        assert s[0] == 0.0 and s[-1] == pytest.approx(1.0) and np.all(np.diff(s) > 0)
        # arclength by minimum image, recomputed here
        steps = [np.linalg.norm(potential.displacement(images[i], images[i + 1])) for i in range(len(images) - 1)]
        assert p["arclength"] == pytest.approx(sum(steps))
        assert np.allclose(e, potential.energy_batch(images), atol=1e-9)
        saddle = client.get(f"/runs/{rid}/saddles/{path.saddle_id}").json()
        assert e[p["saddle_index"]] == pytest.approx(saddle["energy"], abs=1e-8)
        start = client.get(f"/runs/{rid}/minima/{path.minimum_id}").json()
        assert e[0] == pytest.approx(start["energy"], abs=1e-8)
        assert p["minima"][0] == path.minimum_id
        if len(p["minima"]) == 2:
            end = client.get(f"/runs/{rid}/minima/{p['minima'][1]}").json()
            assert e[-1] == pytest.approx(end["energy"], abs=1e-8)
            assert p["half_ids"] == sorted(p["half_ids"], key=lambda h: h != path.id)


def test_graph_json_is_byte_identical_to_the_file_export(client, runs, store_db, tmp_path):
    from hydra_db.store.export import export_graph

    for rid in runs.values():
        export_graph(store_db, rid, "json", str(tmp_path / "g.json"))
        r = client.get(f"/runs/{rid}/graph", params={"format": "json"})
        assert r.status_code == 200 and r.headers["content-type"].startswith("application/json")
        assert r.content == (tmp_path / "g.json").read_bytes()


@pytest.mark.parametrize("fmt,reader", [("graphml", nx.read_graphml), ("gexf", nx.read_gexf)])
def test_graph_xml_is_the_file_export_and_holds_the_graph_networkx_writes(client, runs, store_db, tmp_path, fmt,
                                                                           reader):
    """The download is byte for byte the streamed file export, and both hold the graph networkx writes from
    the in-memory read_graph(flat=True) (what `hydra-db export` wrote before it streamed)."""
    from hydra_db.store.export import export_graph
    from hydra_db.store.read import read_graph

    rid = runs["paper24"]
    info = export_graph(store_db, rid, fmt, str(tmp_path / f"g.{fmt}"))
    body = client.get(f"/runs/{rid}/graph", params={"format": fmt}).content
    assert body == (tmp_path / f"g.{fmt}").read_bytes()
    in_memory = read_graph(store_db, rid, flat=True)
    (nx.write_graphml if fmt == "graphml" else nx.write_gexf)(in_memory, str(tmp_path / f"nx.{fmt}"))
    streamed = reader(io.BytesIO(body))
    written = reader(str(tmp_path / f"nx.{fmt}"))
    assert dict(streamed.nodes(data=True)) == dict(written.nodes(data=True))
    strip = lambda g: sorted((u, v, {k: w for k, w in d.items() if k != "id"}) for u, v, d in g.edges(data=True))
    assert strip(streamed) == strip(written)  # GEXF edge ids are positional in networkx, database ids here
    assert streamed.graph == written.graph
    assert streamed.number_of_nodes() == count(store_db, Minimum, run_id=rid) + count(store_db, Saddle, run_id=rid)
    assert (info["nodes"], info["edges"]) == (in_memory.number_of_nodes(), in_memory.number_of_edges())


def test_route_is_the_minimax_path(client, runs, store_db):
    from hydra_db.analysis.disconnectivity import merge_energies

    rid = runs["paper24"]
    minima = all_rows(store_db, Minimum, rid)
    merged = merge_energies(stored_graph(store_db, rid))  # the analysis module's own union-find: the minimax saddle energy per pair
    checked = 0
    for a in minima:
        for b in minima:
            if a.id >= b.id:
                continue
            r = client.get(f"/runs/{rid}/route", params={"source": a.id, "target": b.id})
            key = frozenset((("m", a.id), ("m", b.id)))
            if key not in merged:
                assert r.status_code == 404
                continue
            body = r.json()
            assert body["highest_saddle_energy"] == pytest.approx(merged[key])
            assert body["minima"][0] == a.id and body["minima"][-1] == b.id
            assert len(body["steps"]) == len(body["minima"]) - 1
            for step in body["steps"]:
                sad = client.get(f"/runs/{rid}/saddles/{step['saddle_id']}").json()
                assert {step["from_minimum"], step["to_minimum"]} == set(sad["minima"])
            checked += 1
    assert checked >= 3


def test_route_to_itself_and_to_unknown_minima(client, runs):
    rid = runs["paper2d"]
    first = client.get(f"/runs/{rid}/minima", params={"limit": 1}).json()["items"][0]["id"]
    same = client.get(f"/runs/{rid}/route", params={"source": first, "target": first}).json()
    assert same["minima"] == [first] and same["steps"] == []
    r = client.get(f"/runs/{rid}/route", params={"source": first, "target": 10**9})
    assert r.status_code == 404 and "target" in r.json()["detail"]


def test_network_and_disconnectivity_cover_every_minimum(client, runs, store_db):
    for system, rid in runs.items():
        net = client.get(f"/runs/{rid}/network").json()
        n_min = count(store_db, Minimum, run_id=rid)
        assert len(net["minima"]) == net["total_minima"] == n_min and not net["truncated"]
        assert all(len(s["minima"]) >= 1 for s in net["saddles"])
        assert (net["minima"][0]["xy"] is not None) == (system == "paper2d")
        dg = client.get(f"/runs/{rid}/disconnectivity").json()
        leaves = [n for n in dg["nodes"] if n["level"] == -1]
        assert sorted(n["minimum_id"] for n in leaves) == sorted(m["id"] for m in net["minima"])
        assert all(n["energy"] == pytest.approx(next(m["energy"] for m in net["minima"] if m["id"] == n["minimum_id"])) for n in leaves)
    for component in ("lowest", "all"):
        dg = client.get(f"/runs/{runs['paper24']}/disconnectivity", params={"max_minima": 3, "component": component}).json()
        assert dg["truncated"] and dg["n_minima"] + dg["left_out"] == 3
        assert dg["left_out"] == 0 if component == "all" else dg["left_out"] >= 0
    truncated = client.get(f"/runs/{runs['paper24']}/network", params={"max_minima": 2, "select": "lowest"}).json()
    assert truncated["truncated"] and len(truncated["minima"]) == 2
    kept = {m["id"] for m in truncated["minima"]}
    assert all(set(s["minima"]) <= kept for s in truncated["saddles"])


def test_basin_selection_grows_from_the_lowest_minimum_over_the_lowest_saddles(client, runs, store_db):
    """Prim's order from the global minimum adds minima by increasing minimax saddle energy to it, which the
    analysis module's merge_energies computes independently."""
    from hydra_db.analysis.disconnectivity import merge_energies

    rid = runs["paper24"]
    minima = all_rows(store_db, Minimum, rid)
    lowest = min(minima, key=lambda m: m.energy).id
    merged = merge_energies(stored_graph(store_db, rid))
    barrier = {m.id: merged.get(frozenset((("m", lowest), ("m", m.id))), math.inf) for m in minima if m.id != lowest}
    for k in (2, 4):
        net = client.get(f"/runs/{rid}/network", params={"max_minima": k}).json()
        chosen = {m["id"] for m in net["minima"]}
        assert len(chosen) == k and lowest in chosen
        inside = max(barrier[i] for i in chosen - {lowest})
        outside = min(barrier[i] for i in set(barrier) - chosen)
        assert inside <= outside


def test_surface_grid_is_the_potential(client, runs):
    rid = runs["paper2d"]
    surf = client.get(f"/runs/{rid}/surface", params={"n": 12}).json()
    assert len(surf["x"]) == len(surf["y"]) == 12 and len(surf["energy"]) == 12
    potential = get_system("paper2d").potential
    assert surf["energy"][3][7] == pytest.approx(potential.energy(np.array([surf["x"][7], surf["y"][3]])))
    r = client.get(f"/runs/{runs['paper24']}/surface")
    assert r.status_code == 404 and "2-D" in r.text


def test_an_empty_energy_range_is_an_empty_page(client, runs):
    page = client.get(f"/runs/{runs['paper2d']}/minima", params={"emin": 2, "emax": 1}).json()
    assert page["items"] == [] and page["next_after"] is None


@pytest.mark.parametrize("path,param", [
    ("/runs/{rid}/minima?limit=0", "limit"), ("/runs/{rid}/minima?limit=1001", "limit"),
    ("/runs/{rid}/minima?sort=size", "sort"), ("/runs/{rid}/minima?after=nonsense", "after"),
    ("/runs/{rid}/minima?emin=nan", "emin"), ("/runs/{rid}/minima?emax=inf", "emax"),
    ("/runs/{rid}/minima?state=lost", "state"), ("/runs/{rid}/saddles?after=1:x", "after"),
    ("/runs/{rid}/minima?after=nan:3", "after"), ("/runs/{rid}/graph?format=pdf", "format"),
    ("/runs/{rid}/route?source=1", "target"), ("/runs/{rid}/minima/abc", "minimum"),
    ("/runs/0/status", "run"), ("/runs/{rid}/surface?n=3", "n"),
])
def test_bad_parameters_get_422_naming_the_parameter(client, runs, path, param):
    r = client.get(path.format(rid=runs["paper2d"]))
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert any(param in err["loc"] for err in detail), detail


@pytest.mark.parametrize("path", ["/runs/999/status", "/runs/999/minima", "/runs/{rid}/minima/999999", "/runs/{rid}/saddles/999999",
                                  "/runs/{rid}/paths/999999", "/runs/999/graph", "/runs/999/route?source=1&target=2"])
def test_unknown_ids_get_404(client, runs, path):
    r = client.get(path.format(rid=runs["paper2d"]))
    assert r.status_code == 404 and r.json()["detail"]


def test_an_id_of_another_run_is_404(client, runs, store_db):
    other = all_rows(store_db, Minimum, runs["paper24"])[0].id
    assert client.get(f"/runs/{runs['paper2d']}/minima/{other}").status_code == 404


def test_openapi_documents_the_read_endpoints(client):
    spec = client.get("/openapi.json").json()
    for p in ("/health", "/runs", "/runs/{run}/status", "/runs/{run}/minima", "/runs/{run}/minima/{minimum}",
              "/runs/{run}/saddles", "/runs/{run}/saddles/{saddle}", "/runs/{run}/paths/{path}", "/runs/{run}/graph",
              "/runs/{run}/route"):
        assert p in spec["paths"], p
    assert not any("pause" in p for p in spec["paths"])  # read-only service: no state-changing routes
    assert client.get("/docs").status_code == 200


def test_dropped_basins_lie_on_the_vertical_line_they_are_drawn_as(store_db, runs):
    """drop_pass_through keeps the picture: every dropped basin sits at its child's x, below the bend."""
    from hydra_db.analysis.disconnectivity import disconnectivity_tree
    from hydra_db_service.routes.runs import drop_pass_through

    for rid in runs.values():
        full = disconnectivity_tree(stored_graph(store_db, rid), levels=20).nodes
        kept = {n["id"]: n for n in drop_pass_through(full)}
        by_id = {n["id"]: n for n in full}
        assert len(kept) < len(full)
        for n in kept.values():
            pid, chain = by_id[n["id"]]["parent"], []
            while pid is not None and pid not in kept:
                chain.append(by_id[pid])
                pid = by_id[pid]["parent"]
            assert n["parent"] == pid
            assert all(c["x"] == pytest.approx(n["x"]) for c in chain)
            assert n["bend"] == (chain[-1]["energy"] if chain else None)
        assert sum(1 for n in kept.values() if n["leaf"]) == sum(1 for n in full if n["leaf"])

"""The Python API (hydra_db.open -> Network) on a stored paper2d run, checked against the export reader
(hydra_db.store.read), which is the independent source of the same rows."""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import numpy as np
import pytest

import hydra_db
from hydra_db.errors import HydraInputError, HydraRuntimeError
from hydra_db.store import open_db
from hydra_db.store.export import export_graph

DOC = Path(__file__).resolve().parents[2] / "docs" / "python-api.md"


@pytest.fixture()
def net(paper2d_db):
    with hydra_db.open(paper2d_db) as network:
        yield network


@pytest.fixture(scope="module")
def exported(paper2d_db, tmp_path_factory):
    """The run as `hydra-db export --format json` writes it (node-link data)."""
    path = tmp_path_factory.mktemp("export") / "network.json"
    db = open_db(paper2d_db, write=False)
    try:
        export_graph(db, 1, "json", str(path))
    finally:
        db.dispose()
    return json.loads(path.read_text())


def test_the_documented_example_runs(paper2d_db, monkeypatch, capsys):
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)
    assert len(blocks) == 1, "docs/python-api.md should hold one python example"
    monkeypatch.setenv("HYDRA_DB_URL", paper2d_db)
    exec(compile(blocks[0], str(DOC), "exec"), {"__name__": "docs_example"})
    out = capsys.readouterr().out
    assert "run 1: paper2d" in out and "nodes," in out


def test_runs(net):
    (run,) = net.runs()
    assert run.id == 1 and run.system_name == "paper2d" and run.params["n_strings"] == 12
    assert run.state in ("running", "done")


def test_minima_filter_sort_limit_match_the_export(net, exported):
    nodes = {n["id"]: n for n in exported["nodes"] if n["kind"] == "minimum"}
    everything = net.minima()
    assert {m.node for m in everything} == set(nodes)
    for m in everything:
        assert m.energy == nodes[m.node]["energy"] and m.depth == nodes[m.node]["depth"]
        assert m.coords.shape == (1, 2) and np.allclose(m.coords, nodes[m.node]["coords"])
    cut = float(np.median([n["energy"] for n in nodes.values()]))
    below = net.minima(where=f"energy<{cut!r}", order_by="-energy")
    assert [m.node for m in below] == [k for k, _ in sorted(((k, n["energy"]) for k, n in nodes.items() if n["energy"] < cut),
                                                            key=lambda kv: (-kv[1], int(kv[0][1:])))]
    both = net.minima(where=f"energy >= {cut!r} and depth<=1")
    assert {m.node for m in both} == {k for k, n in nodes.items() if n["energy"] >= cut and n["depth"] <= 1}
    assert [m.id for m in net.minima(order_by="energy", limit=2)] == [m.id for m in sorted(everything, key=lambda m: (m.energy, m.id))[:2]]
    assert net.minima(with_coords=False)[0].coords is None


def test_saddle_barrier_is_the_lowest_over_its_edges(net, exported):
    lowest: dict[str, float] = {}
    for e in exported["edges"]:
        lowest[e["target"]] = min(lowest.get(e["target"], np.inf), e["barrier"])
    saddles = net.saddles(order_by="barrier")
    assert {s.node: s.barrier for s in saddles if s.barrier is not None} == lowest
    linked = [s.barrier for s in saddles if s.barrier is not None]
    assert linked == sorted(linked)
    assert all(s.barrier == lowest[s.node] for s in net.saddles(where=f"barrier<{max(linked)!r}"))


def test_path_runs_minimum_saddle_minimum(net, exported):
    edges = [e for e in exported["edges"] if e["path"]]
    saddle = int(edges[0]["target"][1:])
    mep = net.path(saddle)
    assert mep.saddle_id == saddle and mep.images.shape[1:] == (1, 2)
    assert mep.s[0] == 0.0 and mep.s[-1] == 1.0 and np.all(np.diff(mep.s) >= 0)
    halves = {int(e["source"][1:]): e for e in edges if e["target"] == f"s{saddle}"}
    first = halves[mep.minimum_ids[0]]
    assert np.allclose(mep.energies[: len(first["path_energies"])], first["path_energies"])
    assert mep.barriers[0] == pytest.approx(first["barrier"])


def test_graph_has_the_export_ids_and_attributes(net, exported):
    g = net.graph()
    assert set(g.nodes) == {n["id"] for n in exported["nodes"]}
    assert set(g.edges) == {(e["source"], e["target"]) for e in exported["edges"]}
    for n in exported["nodes"]:
        attrs = dict(g.nodes[n["id"]])
        assert attrs == {k: v for k, v in n.items() if k != "id"}


def test_to_pandas_and_without_pandas(net, monkeypatch):
    pd = pytest.importorskip("pandas", reason="pandas is in the test extra; this case covers the installed path")
    frame = net.saddles().to_pandas()
    assert isinstance(frame, pd.DataFrame) and list(frame["node"]) == [s.node for s in net.saddles()]
    tables = net.to_pandas()
    assert list(tables["minima"]["node"]) == [m.node for m in net.minima()] and len(tables["runs"]) == 1
    assert tables["saddles"]["coords"].isna().all()  # with_coords=False by default: a table of scalars
    monkeypatch.setitem(sys.modules, "pandas", None)  # import pandas now raises ImportError
    with pytest.raises(ImportError, match="pip install pandas"):
        net.runs().to_pandas()
    with pytest.raises(ImportError, match="pip install pandas"):
        net.to_pandas()


@pytest.mark.parametrize("kwargs, message", [
    (dict(where="energy<0.4; DROP TABLE minima"), "cannot read 'energy<0.4; DROP TABLE minima'"),
    (dict(where="energy<0.4;DROP"), "compares energy with '0.4;DROP', which is not a number"),
    (dict(where="coords<1"), "unknown column 'coords' for minima; allowed: id, energy"),
    (dict(where="energy ~ 1"), "cannot read"),
    (dict(where="energy<nan"), "must be finite"),
    (dict(where="energy<1,"), "cannot read ''"),
    (dict(where=3), "must be a string"),
    (dict(order_by="barrier"), "--sort: unknown column 'barrier' for minima"),
    (dict(order_by="-"), "unknown column ''"),
    (dict(limit=0), "limit must be an integer >= 1 or None (every row), got 0"),
    (dict(limit="5"), "got '5'"),
    (dict(run=0), "run must be an integer >= 1, got 0"),
    (dict(run=7), "no run 7"),
    (dict(with_coords="yes"), "with_coords must be True or False"),
])
def test_bad_listing_arguments_are_refused_by_name(net, kwargs, message):
    with pytest.raises(HydraInputError, match=re.escape(message)):
        net.minima(**kwargs)


def test_bad_path_graph_and_url(net, tmp_path, monkeypatch):
    with pytest.raises(HydraInputError, match="saddle_id must be an integer >= 1, got -1"):
        net.path(-1)
    with pytest.raises(HydraInputError, match="no stored path through saddle 999999"):
        net.path(999999)
    with pytest.raises(HydraInputError, match="no run 5"):
        net.graph(5)
    with pytest.raises(HydraInputError, match="url must be a SQLAlchemy URL .* got 'hydra.db'"):
        hydra_db.open("hydra.db")
    monkeypatch.delenv("HYDRA_DB_URL", raising=False)
    with pytest.raises(HydraInputError, match="HYDRA_DB_URL"):
        hydra_db.open()


def test_a_database_without_runs_is_a_runtime_error(tmp_path):
    url = f"sqlite:///{tmp_path / 'empty.db'}"
    open_db(url, create=True).dispose()
    with hydra_db.open(url) as empty:
        assert empty.runs() == []
        with pytest.raises(HydraRuntimeError, match="holds no run yet"):
            empty.minima()

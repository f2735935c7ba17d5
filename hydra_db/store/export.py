"""The run's graph written as text: node-link JSON, GraphML, GEXF or CSV, streamed in bounded memory.

Everything is written from the one graph reader, :func:`hydra_db.store.read.iter_graph` (one short read
transaction per page), as it comes: ``hydra-db export`` writes these pieces to a file, the service's
``/runs/{run}/graph`` sends the same pieces over HTTP (service/export_stream.py), so the two are byte for byte
the same (a test checks it).

* JSON is networkx node-link (``edges="edges"``): ``networkx.node_link_graph`` reads it back.
* GraphML / GEXF hold the graph :func:`~hydra_db.store.read.read_graph` builds with ``flat=True`` (list
  attributes JSON-encoded, None dropped): ``networkx.read_graphml`` / ``read_gexf`` give the same nodes, edges
  and attributes (a test checks it). Both formats need the attribute keys up front: they are the store's known
  fields (:data:`KNOWN_TYPES`; add a new node or edge field there) plus whatever a first sample of rows carries.
  GEXF edge ids are the edges' database ids (networkx numbers edges in its adjacency order, which a stream
  cannot know in advance).
* CSV is two files, ``<stem>_nodes.csv`` and ``<stem>_edges.csv``.
"""

from __future__ import annotations

import csv
import json
import logging
import os
from typing import Any, Iterator
from xml.sax.saxutils import escape, quoteattr

from ..errors import HydraInputError
from . import read as store_read

log = logging.getLogger("hydra_db.export")

EXPORT_FORMATS = ("json", "graphml", "gexf", "csv")
STREAM_FORMATS = ("json", "graphml", "gexf")  # the formats one text stream holds (CSV is two files)
PAGE = 500  # rows per read transaction of a file export

# Attribute types of the fields iter_graph yields (after flattening), for fields a sample may miss because
# their value is None on the first rows.
KNOWN_TYPES: dict[tuple[str, str], type] = {
    **{("node", k): int for k in ("db_id", "n_particles", "dim", "n_rattlers", "n_negative", "n_zero", "depth",
                                   "found_by_saddle_id", "found_from_minimum_id", "descent_minimum_id")},
    **{("node", k): float for k in ("energy", "grad_max", "ln_prod_eig", "unstable_eig")},
    **{("node", k): str for k in ("kind", "contact_hash", "eigenvalues", "coords", "explore_state", "descent_state")},
    ("edge", "db_id"): int, ("edge", "barrier"): float,
    **{("edge", k): str for k in ("path", "path_energies", "half")},
}
XML_TYPES = {bool: "boolean", int: "long", float: "double", str: "string"}  # networkx's names, in both formats


def flat(attrs: dict[str, Any]) -> dict[str, Any]:
    """The flattening GraphML and GEXF need (``read_graph(flat=True)`` applies the same): lists/dicts as JSON
    strings, None dropped."""
    return {k: (json.dumps(v) if isinstance(v, (list, dict)) else v) for k, v in attrs.items() if v is not None}


def _records(db, run_id: int, page: int, counts: dict[str, int] | None) -> Iterator[tuple[str, dict[str, Any]]]:
    """iter_graph's records, counted into ``counts`` (``{"nodes": n, "edges": m}``) when given."""
    for what, attrs in store_read.iter_graph(db, run_id, page=page):
        if counts is not None:
            counts["nodes" if what == "node" else "edges"] += 1
        yield what, attrs


def graph_pieces(db, run_id: int, fmt: str, page: int = PAGE, counts: dict[str, int] | None = None) -> Iterator[str]:
    """The run's graph as text pieces in ``fmt`` (one of :data:`STREAM_FORMATS`); an unknown run raises
    HydraInputError before the first piece. ``counts`` (a dict with "nodes" and "edges") is incremented as the
    records go by."""
    if fmt not in STREAM_FORMATS:
        raise HydraInputError(f"format must be one of {', '.join(STREAM_FORMATS)}; got {fmt!r}")
    store_read.graph_header(db, run_id)  # an unknown run raises here, before any piece is handed out
    return {"json": _json_pieces, "graphml": _graphml_pieces, "gexf": _gexf_pieces}[fmt](db, run_id, page, counts)


def _json_pieces(db, run_id: int, page: int, counts) -> Iterator[str]:
    header = {"directed": True, "multigraph": False, "graph": store_read.graph_header(db, run_id)}
    yield json.dumps(header)[:-1] + ', "nodes": ['
    section, written = "nodes", {"nodes": 0, "edges": 0}
    for what, attrs in _records(db, run_id, page, counts):
        if what == "edge" and section == "nodes":
            yield '], "edges": ['
            section = "edges"
        kind = "nodes" if what == "node" else "edges"
        yield ("," if written[kind] else "") + json.dumps(attrs)
        written[kind] += 1
    if section == "nodes":
        yield '], "edges": ['
    yield "]}\n"


def _attribute_types(db, run_id: int) -> dict[tuple[str, str], type]:
    """Known field types, completed by the fields a first page of minima, saddles and edges carries."""
    types = dict(KNOWN_TYPES)
    sample = [("node", d) for d in store_read.page_minima(db, run_id, 0, 20, True) + store_read.page_saddles(db, run_id, 0, 20, True)]
    sample += [("edge", d) for d in store_read.page_edges(db, run_id, 0, 20, with_paths=True)]
    for scope, d in sample:
        d = dict(d)
        if scope == "node":
            d["db_id"] = d.pop("id")
        else:
            d.pop("minimum_id", None)
            d.pop("saddle_id", None)
            d["db_id"] = d.pop("id")
        for k, v in flat(d).items():
            types.setdefault((scope, k), type(v))
    return types


def _xml_value(v: Any) -> str:
    return str(v).lower() if isinstance(v, bool) else str(v)


class _Undeclared:
    """Logs (once per name) an attribute the header did not declare; it is left out of the XML."""

    def __init__(self) -> None:
        self.seen: set[tuple[str, str]] = set()

    def __call__(self, scope: str, name: str) -> None:
        if (scope, name) not in self.seen:
            self.seen.add((scope, name))
            log.warning("graph stream: %s attribute %r was not declared in the header; left out", scope, name)


def _graphml_pieces(db, run_id: int, page: int, counts) -> Iterator[str]:
    header = store_read.graph_header(db, run_id)  # raises for an unknown run before anything is sent
    types = _attribute_types(db, run_id)
    keys: dict[tuple[str, str], str] = {}
    yield ('<?xml version=\'1.0\' encoding=\'utf-8\'?>\n<graphml xmlns="http://graphml.graphdrawing.org/xmlns" '
           'xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:schemaLocation="http://graphml.graphdrawing.org/xmlns '
           'http://graphml.graphdrawing.org/xmlns/1.0/graphml.xsd">\n')
    declared = [("graph", k, type(v)) for k, v in header.items()] + [(scope, k, t) for (scope, k), t in sorted(types.items())]
    for scope, name, typ in declared:
        kid = f"d{len(keys)}"
        keys[(scope, name)] = kid
        yield f'  <key id="{kid}" for="{scope}" attr.name={quoteattr(name)} attr.type="{XML_TYPES[typ]}" />\n'
    yield '  <graph edgedefault="directed">\n'
    for k, v in header.items():
        yield f'    <data key="{keys[("graph", k)]}">{escape(_xml_value(v))}</data>\n'
    undeclared = _Undeclared()

    def data(scope: str, attrs: dict[str, Any]) -> str:
        out = []
        for k, v in attrs.items():
            kid = keys.get((scope, k))
            if kid is None:
                undeclared(scope, k)
                continue
            out.append(f'      <data key="{kid}">{escape(_xml_value(v))}</data>\n')
        return "".join(out)

    for what, attrs in _records(db, run_id, page, counts):
        attrs = flat(attrs)
        if what == "node":
            nid = attrs.pop("id")
            yield f"    <node id={quoteattr(str(nid))}>\n{data('node', attrs)}    </node>\n"
        else:
            src, dst = attrs.pop("source"), attrs.pop("target")
            yield f"    <edge source={quoteattr(str(src))} target={quoteattr(str(dst))}>\n{data('edge', attrs)}    </edge>\n"
    yield "  </graph>\n</graphml>\n"


def _gexf_pieces(db, run_id: int, page: int, counts) -> Iterator[str]:
    import time

    import networkx as nx

    store_read.graph_header(db, run_id)  # unknown run: raise before anything is sent (GEXF keeps no graph data)
    types = _attribute_types(db, run_id)
    ids: dict[tuple[str, str], str] = {}
    yield ('<?xml version=\'1.0\' encoding=\'utf-8\'?>\n<gexf xmlns="http://www.gexf.net/1.2draft" '
           'xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:schemaLocation="http://www.gexf.net/1.2draft '
           'http://www.gexf.net/1.2draft/gexf.xsd" version="1.2">\n'
           f'  <meta lastmodifieddate="{time.strftime("%Y-%m-%d")}">\n    <creator>NetworkX {nx.__version__}</creator>\n  </meta>\n'
           '  <graph defaultedgetype="directed" mode="static" name="">\n')
    for scope in ("edge", "node"):
        yield f'    <attributes mode="static" class="{scope}">\n'
        for (s, name), typ in sorted(types.items()):
            if s != scope:
                continue
            aid = str(len(ids))
            ids[(scope, name)] = aid
            yield f'      <attribute id="{aid}" title={quoteattr(name)} type="{XML_TYPES[typ]}" />\n'
        yield "    </attributes>\n"
    undeclared = _Undeclared()

    def attvalues(scope: str, attrs: dict[str, Any]) -> str:
        out = []
        for k, v in attrs.items():
            aid = ids.get((scope, k))
            if aid is None:
                undeclared(scope, k)
                continue
            value = _xml_value(v)
            if isinstance(v, float):
                value = {"inf": "INF", "-inf": "-INF", "nan": "NaN"}.get(value, value)
            out.append(f'          <attvalue for="{aid}" value={quoteattr(value)} />\n')
        return f"        <attvalues>\n{''.join(out)}        </attvalues>\n" if out else ""

    section = "nodes"
    yield "    <nodes>\n"
    for what, attrs in _records(db, run_id, page, counts):
        attrs = flat(attrs)
        if what == "node":
            nid = quoteattr(str(attrs.pop("id")))
            yield f"      <node id={nid} label={nid}>\n{attvalues('node', attrs)}      </node>\n"
            continue
        if section == "nodes":
            yield "    </nodes>\n    <edges>\n"
            section = "edges"
        src, dst = quoteattr(str(attrs.pop("source"))), quoteattr(str(attrs.pop("target")))
        # GEXF needs an edge id; networkx numbers edges in its adjacency order, which a stream cannot know
        # in advance, so the database id is used (also kept as the db_id attribute)
        yield f'      <edge source={src} target={dst} id="{attrs["db_id"]}">\n{attvalues("edge", attrs)}      </edge>\n'
    yield "    </nodes>\n    <edges>\n" if section == "nodes" else ""
    yield "    </edges>\n  </graph>\n</gexf>\n"


def _write_csv(db, run_id: int, path: str) -> tuple[list[str], dict[str, int]]:
    stem = path[:-4] if path.endswith(".csv") else path
    nodes_path, edges_path = f"{stem}_nodes.csv", f"{stem}_edges.csv"
    counts = {"nodes": 0, "edges": 0}
    node_cols = ["id", "kind", "energy", "n_negative", "n_zero", "grad_max", "depth", "n_rattlers", "coords",
                 "ln_prod_eig", "unstable_eig"]
    edge_cols = ["source", "target", "barrier", "half", "path_energies", "path"]
    with open(nodes_path, "w", newline="") as fn, open(edges_path, "w", newline="") as fe:
        wn, we = csv.writer(fn), csv.writer(fe)
        wn.writerow(node_cols)
        we.writerow(edge_cols)
        for what, a in store_read.iter_graph(db, run_id, page=PAGE):
            if what == "node":
                wn.writerow([a.get("id"), a.get("kind"), repr(a.get("energy")), a.get("n_negative"), a.get("n_zero"),
                             a.get("grad_max"), a.get("depth", ""), a.get("n_rattlers"), json.dumps(a.get("coords")),
                             _csv_float(a.get("ln_prod_eig")), _csv_float(a.get("unstable_eig"))])
                counts["nodes"] += 1
            else:
                we.writerow([a["source"], a["target"], repr(a["barrier"]), a["half"], json.dumps(a["path_energies"]),
                             json.dumps(a["path"])])
                counts["edges"] += 1
    return [nodes_path, edges_path], counts


def _csv_float(value) -> str:
    """A float column of the CSV export: repr (exact round trip), empty when not computed."""
    return "" if value is None else repr(value)


def export_graph(db, run_id: int, fmt: str, path: str) -> dict[str, Any]:
    """Write the run's graph to ``path`` as json (networkx node-link, edges="edges"), graphml, gexf (streamed:
    the same bytes as the service's ``/runs/{run}/graph``) or csv (two files: ``<stem>_nodes.csv`` and
    ``<stem>_edges.csv``), in bounded memory. Returns the files written and the counts."""
    if fmt not in EXPORT_FORMATS:
        raise HydraInputError(f"--format must be one of {', '.join(EXPORT_FORMATS)}; got {fmt!r}")
    directory = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(directory):
        raise HydraInputError(f"-o: directory {directory!r} does not exist")
    if fmt == "csv":
        files, counts = _write_csv(db, run_id, path)
        return {"files": files, **counts}
    counts = {"nodes": 0, "edges": 0}
    pieces = graph_pieces(db, run_id, fmt, PAGE, counts)  # (raises for an unknown run before the file is opened)
    with open(path, "w") as fh:
        fh.writelines(pieces)
    return {"files": [path], **counts}

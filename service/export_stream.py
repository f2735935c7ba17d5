"""The run's graph as streamed text: JSON (node-link), GraphML or GEXF, in bounded memory.

The content comes from the store's generator ``hydra_db.store.read.iter_graph`` (one short read transaction
per page), the one source ``hydra-db export`` also writes from:

* JSON is byte for byte what ``export_graph(..., "json", path)`` writes (a test checks it).
* GraphML / GEXF hold the graph ``build_graph(..., flat=True)`` builds for the file export (list attributes
  JSON-encoded, None dropped), so ``networkx.read_graphml`` / ``read_gexf`` give the same nodes, edges and
  attributes from either (a test checks it). The file export builds the graph in memory and lets networkx
  write it; here elements are written as they come, because GraphML and GEXF only need the attribute keys
  up front. The keys are the store's known fields plus whatever a first sample of rows carries.
  GEXF edge ids are the only difference: networkx numbers edges in its adjacency order, which a stream
  cannot know in advance, so the stream uses the edge's database id.
"""

from __future__ import annotations

import json
import logging
from typing import Any, Iterator
from xml.sax.saxutils import escape, quoteattr

from hydra_db.store import read as store_read

log = logging.getLogger("hydra_db.service")

MEDIA_TYPES = {"json": "application/json", "graphml": "application/graphml+xml", "gexf": "application/gexf+xml"}
STREAM_FORMATS = tuple(MEDIA_TYPES)
CHUNK_CHARS = 1 << 16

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
    """The same flattening as ``build_graph(flat=True)``: lists/dicts as JSON strings, None dropped."""
    return {k: (json.dumps(v) if isinstance(v, (list, dict)) else v) for k, v in attrs.items() if v is not None}


def _buffered(pieces: Iterator[str]) -> Iterator[bytes]:
    """Join small pieces into ~64 kB chunks: fewer, larger writes to the socket."""
    buf: list[str] = []
    size = 0
    for piece in pieces:
        buf.append(piece)
        size += len(piece)
        if size >= CHUNK_CHARS:
            yield "".join(buf).encode()
            buf, size = [], 0
    if buf:
        yield "".join(buf).encode()


def stream_graph(db, run_id: int, fmt: str, page: int) -> Iterator[bytes]:
    if fmt == "json":
        return _buffered(_json_pieces(db, run_id, page))
    if fmt == "graphml":
        return _buffered(_graphml_pieces(db, run_id, page))
    if fmt == "gexf":
        return _buffered(_gexf_pieces(db, run_id, page))
    raise ValueError(f"format must be one of {STREAM_FORMATS}")


def _json_pieces(db, run_id: int, page: int) -> Iterator[str]:
    header = {"directed": True, "multigraph": False, "graph": store_read._graph_header(db, run_id)}
    yield json.dumps(header)[:-1] + ', "nodes": ['
    section, counts = "nodes", {"nodes": 0, "edges": 0}
    for what, attrs in store_read.iter_graph(db, run_id, page=page):
        if what == "edge" and section == "nodes":
            yield '], "edges": ['
            section = "edges"
        kind = "nodes" if what == "node" else "edges"
        yield ("," if counts[kind] else "") + json.dumps(attrs)
        counts[kind] += 1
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


def _graphml_pieces(db, run_id: int, page: int) -> Iterator[str]:
    header = store_read._graph_header(db, run_id)  # raises for an unknown run before anything is sent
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

    for what, attrs in store_read.iter_graph(db, run_id, page=page):
        attrs = flat(attrs)
        if what == "node":
            nid = attrs.pop("id")
            yield f"    <node id={quoteattr(str(nid))}>\n{data('node', attrs)}    </node>\n"
        else:
            src, dst = attrs.pop("source"), attrs.pop("target")
            yield f"    <edge source={quoteattr(str(src))} target={quoteattr(str(dst))}>\n{data('edge', attrs)}    </edge>\n"
    yield "  </graph>\n</graphml>\n"


def _gexf_pieces(db, run_id: int, page: int) -> Iterator[str]:
    import time

    import networkx as nx

    store_read._graph_header(db, run_id)  # unknown run: raise before anything is sent (GEXF keeps no graph data)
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
    for what, attrs in store_read.iter_graph(db, run_id, page=page):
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

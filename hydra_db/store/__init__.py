"""Persistent exploration storage: schema (models), database setup (db), dedup, work queue, results, reads.

Public entry points::

    from hydra_db.store import open_db, SCHEMA_VERSION
    db = open_db("sqlite:///hydra.db", create=True)
    from hydra_db.store.read import list_runs, page_minima, page_saddles, page_edges
    from hydra_db.store.status import run_status              # the one status schema (StatusOut)
    from hydra_db.store.read import iter_graph, read_graph   # the one graph reader ("m<id>" / "s<id>" nodes)
    from hydra_db.store.export import export_graph           # json / graphml / gexf / csv, streamed
"""

from .db import Database, DatabaseNotCreated, HydraSchemaError, open_db
from .models import SCHEMA_VERSION

__all__ = ["Database", "DatabaseNotCreated", "HydraSchemaError", "open_db", "SCHEMA_VERSION"]

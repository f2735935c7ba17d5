"""Persistent exploration storage: schema (models), database setup (db), dedup, work queue, results, reads.

Public entry points::

    from hydra_db.store import open_db, SCHEMA_VERSION
    db = open_db("sqlite:///hydra.db", create=True)
    from hydra_db.store.read import list_runs, run_status, page_minima, page_saddles, page_edges, iter_graph
"""

from .db import Database, DatabaseNotCreated, HydraSchemaError, open_db
from .models import SCHEMA_VERSION

__all__ = ["Database", "DatabaseNotCreated", "HydraSchemaError", "open_db", "SCHEMA_VERSION"]

"""Alembic environment. hydra-db passes its own connection (``config.attributes["connection"]``) with a
transaction already open, so a whole upgrade commits or rolls back as one. Run by hand (developers
writing a migration, with an ini file whose script_location is this directory), it connects to
``-x db=URL``."""

from __future__ import annotations

from alembic import context
from sqlalchemy import create_engine

from hydra_db.store.models import Base

config = context.config


def _migrate(connection) -> None:
    context.configure(connection=connection, target_metadata=Base.metadata, render_as_batch=True)
    with context.begin_transaction():
        context.run_migrations()


connection = config.attributes.get("connection")
if connection is not None:
    _migrate(connection)
else:
    url = context.get_x_argument(as_dictionary=True).get("db")
    if not url:
        raise SystemExit("give the database as: alembic -x db=URL ...")
    with create_engine(url).begin() as conn:
        _migrate(conn)

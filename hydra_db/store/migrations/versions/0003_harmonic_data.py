"""Harmonic data for rates (issue 13): ln_prod_eig on minima and saddles, unstable_eig on saddles.

Revision ID: 0003
Revises: 0002

Nullable columns only: existing states get NULL (no harmonic data yet), nothing else changes.
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

from hydra_db.store.migrations import set_schema_version

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None

def upgrade() -> None:
    op.add_column("minima", sa.Column("ln_prod_eig", sa.Float(), nullable=True))
    op.add_column("saddles", sa.Column("ln_prod_eig", sa.Float(), nullable=True))
    op.add_column("saddles", sa.Column("unstable_eig", sa.Float(), nullable=True))
    set_schema_version(3)


def downgrade() -> None:
    # plain ALTER TABLE ... DROP COLUMN (SQLite >= 3.35, which hydra-db requires): no table rebuild
    op.drop_column("saddles", "unstable_eig")
    op.drop_column("saddles", "ln_prod_eig")
    op.drop_column("minima", "ln_prod_eig")
    set_schema_version(2)

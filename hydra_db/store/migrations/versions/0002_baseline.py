"""Baseline: the schema of version 2 (dedup_key on minima and saddles), the last one before migrations.

Revision ID: 0002
Revises: none

Databases of that version were created by ``Base.metadata.create_all`` and carry
``meta.schema_version = 2``; this revision changes nothing, it names their state.
"""

from __future__ import annotations

revision = "0002"
down_revision = None
branch_labels = None
depends_on = None


def upgrade() -> None:
    pass


def downgrade() -> None:
    pass

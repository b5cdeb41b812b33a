"""bridges.bridge_start_m: a known bridge start (NULL: estimated from the baseline)

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-14 09:00:00

A nullable column added in place (``ALTER TABLE … ADD COLUMN`` on SQLite and PostgreSQL): no
table is rebuilt, every existing row is kept and reads NULL, which is the old behaviour (the
engine estimates the bridge ends). The downgrade drops the column in place too
(``ALTER TABLE … DROP COLUMN``, SQLite 3.35 or newer): a batch table rebuild would drop the
``bridges`` table, which with foreign keys on cascades into every event of every bridge.
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.add_column("bridges", sa.Column("bridge_start_m", sa.Float(), nullable=True))


def downgrade() -> None:
    op.drop_column("bridges", "bridge_start_m")

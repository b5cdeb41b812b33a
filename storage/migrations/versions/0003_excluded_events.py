"""excluded_events: processed events that entered no batch (speed outside the baseline's)

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-21 06:00:00

The detection engine 1.2 leaves trains slower or faster than every baseline train out of the
batches (``out_of_range_speeds`` "exclude", its default; docs/algorithms.md §7). This revision

* creates the table ``excluded_events``: each such event with its speed and the engine's
  reason, so that the status can say how many there are (the rows are derived: processing the
  events again gives them);
* keeps every bridge that already has results (its baseline's events all processed: the
  processed sequences less the lost ones at least ``baseline_events``) on the engine it was
  analysed with: its ``engine_config`` gets ``"out_of_range_speeds": "include"`` (every train
  taken in, which the 1.2 engine computes exactly as 1.1 did), unless it names the setting
  already. Its
  stored baseline, limits, S.I. points and alarms stay true of what it goes on doing. Bridges
  still collecting their baseline take the new default. Register a new bridge id to monitor an
  old bridge with the new policy.

Every other row is kept. The downgrade drops the table and removes the setting from every
``engine_config`` (the older engine does not know it); ``storage.migrate.downgrade_losses``
refuses it, unless told to discard, while a bridge has results computed with "exclude".
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None

SETTING = "out_of_range_speeds"

BRIDGES = sa.table(
    "bridges",
    sa.column("id", sa.String),
    sa.column("baseline_events", sa.Integer),
    sa.column("engine_config", sa.JSON),
)
PROCESSING = sa.table(
    "bridge_processing",
    sa.column("bridge_id", sa.String),
    sa.column("processed_through_sequence", sa.Integer),
)
LOST = sa.table(
    "lost_sequences", sa.column("bridge_id", sa.String), sa.column("sequence", sa.Integer)
)


def upgrade() -> None:
    op.create_table(
        "excluded_events",
        sa.Column("bridge_id", sa.String(length=64), nullable=False),
        sa.Column("sequence", sa.Integer(), nullable=False),
        sa.Column("speed_m_s", sa.Float(), nullable=False),
        sa.Column("reason", sa.Text(), nullable=False),
        sa.ForeignKeyConstraint(["bridge_id"], ["bridges.id"], ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("bridge_id", "sequence"),
    )
    conn = op.get_bind()
    lost = (
        sa.select(sa.func.count())
        .select_from(LOST)
        .where(
            LOST.c.bridge_id == BRIDGES.c.id,
            LOST.c.sequence <= PROCESSING.c.processed_through_sequence,
        )
        .scalar_subquery()
    )
    analysed = conn.execute(
        sa.select(BRIDGES.c.id, BRIDGES.c.engine_config)
        .select_from(BRIDGES.join(PROCESSING, PROCESSING.c.bridge_id == BRIDGES.c.id))
        .where(PROCESSING.c.processed_through_sequence - lost >= BRIDGES.c.baseline_events)
    ).all()
    for bridge_id, config in analysed:
        config = dict(config or {})
        if SETTING not in config:
            config[SETTING] = "include"
            conn.execute(
                sa.update(BRIDGES).where(BRIDGES.c.id == bridge_id).values(engine_config=config)
            )


def downgrade() -> None:
    conn = op.get_bind()
    for bridge_id, config in conn.execute(sa.select(BRIDGES.c.id, BRIDGES.c.engine_config)).all():
        config = dict(config or {})
        if SETTING in config:
            del config[SETTING]
            conn.execute(
                sa.update(BRIDGES).where(BRIDGES.c.id == bridge_id).values(engine_config=config)
            )
    op.drop_table("excluded_events")

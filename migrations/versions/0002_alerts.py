"""Alerts: one row per alert, with at most one open alert per (device, kind, sensors).

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-14
"""

from typing import Sequence, Union

import sqlalchemy as sa
from alembic import op

revision: str = "0002"
down_revision: Union[str, Sequence[str], None] = "0001"
branch_labels: Union[str, Sequence[str], None] = None
depends_on: Union[str, Sequence[str], None] = None

UTC_DATETIME = sa.DateTime(timezone=True)
# Copied, not imported from app/alerts/models.py: a migration must keep meaning what it
# meant when it was written.
OPEN_PREDICATE = "state IN ('pending', 'firing')"


def upgrade() -> None:
    op.create_table(
        "alerts",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("device_id", sa.Integer(), nullable=False),
        sa.Column("kind", sa.String(length=16), nullable=False),
        sa.Column("severity", sa.String(length=16), nullable=False),
        sa.Column("state", sa.String(length=16), nullable=False),
        sa.Column("sensors", sa.JSON(), nullable=False),
        sa.Column("sensors_key", sa.String(length=600), nullable=False),
        sa.Column("statistic", sa.Double(), nullable=False),
        sa.Column("threshold", sa.Double(), nullable=False),
        sa.Column("p_value", sa.Double(), nullable=True),
        sa.Column("baseline_version", sa.Integer(), nullable=True),
        sa.Column("started_t", sa.Double(), nullable=False),
        sa.Column("last_seen_t", sa.Double(), nullable=False),
        sa.Column("resolved_t", sa.Double(), nullable=True),
        sa.Column("started_at", UTC_DATETIME, nullable=False),
        sa.Column("last_seen_at", UTC_DATETIME, nullable=False),
        sa.Column("fired_at", UTC_DATETIME, nullable=True),
        sa.Column("resolved_at", UTC_DATETIME, nullable=True),
        sa.Column("acknowledged_at", UTC_DATETIME, nullable=True),
        sa.Column("summary", sa.String(length=500), nullable=False),
        sa.CheckConstraint("kind IN ('rising', 'falling', 'no_data')", name=op.f("ck_alerts_kind")),
        sa.CheckConstraint("severity IN ('warning', 'critical')", name=op.f("ck_alerts_severity")),
        sa.CheckConstraint("state IN ('pending', 'firing', 'resolved')", name=op.f("ck_alerts_state")),
        sa.ForeignKeyConstraint(["device_id"], ["devices.id"], name="fk_alerts_device_id_devices",
                                ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id", name="pk_alerts"),
    )
    op.create_index("uq_alerts_open_device_id_kind_sensors_key", "alerts", ["device_id", "kind", "sensors_key"],
                    unique=True, sqlite_where=sa.text(OPEN_PREDICATE), postgresql_where=sa.text(OPEN_PREDICATE))
    op.create_index("ix_alerts_device_id_started_at", "alerts", ["device_id", "started_at"])
    op.create_index("ix_alerts_state_started_at", "alerts", ["state", "started_at"])


def downgrade() -> None:
    op.drop_index("ix_alerts_state_started_at", table_name="alerts")
    op.drop_index("ix_alerts_device_id_started_at", table_name="alerts")
    op.drop_index("uq_alerts_open_device_id_kind_sensors_key", table_name="alerts")
    op.drop_table("alerts")

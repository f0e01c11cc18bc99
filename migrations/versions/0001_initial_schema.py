"""Initial schema: devices, the readings log, checkpoints, predictions, step-size snapshots.

Revision ID: 0001
Revises:
Create Date: 2026-12-13
"""

from typing import Sequence, Union

import sqlalchemy as sa
from alembic import op

revision: str = "0001"
down_revision: Union[str, Sequence[str], None] = None
branch_labels: Union[str, Sequence[str], None] = None
depends_on: Union[str, Sequence[str], None] = None

UTC_DATETIME = sa.DateTime(timezone=True)


def _device_fk(table: str) -> sa.ForeignKeyConstraint:
    return sa.ForeignKeyConstraint(["device_id"], ["devices.id"], name=f"fk_{table}_device_id_devices",
                                   ondelete="CASCADE")


def _per_reading_columns() -> list[sa.Column]:
    """(device_id, seq) and the reading's device time and float64 vector."""
    return [
        sa.Column("device_id", sa.Integer(), nullable=False),
        sa.Column("seq", sa.BigInteger(), autoincrement=False, nullable=False),
        sa.Column("t", sa.Double(), nullable=False),
        sa.Column("values", sa.LargeBinary(), nullable=False),
    ]


def upgrade() -> None:
    op.create_table(
        "devices",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("sensor_spec_name", sa.String(length=64), nullable=False),
        sa.Column("sensors", sa.JSON(), nullable=False),
        sa.Column("engine_profile", sa.JSON(), nullable=False),
        sa.Column("ingest_token_sha256", sa.String(length=64), nullable=False),
        sa.Column("created_at", UTC_DATETIME, nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_devices"),
        sa.UniqueConstraint("ingest_token_sha256", name="uq_devices_ingest_token_sha256"),
        sa.UniqueConstraint("name", name="uq_devices_name"),
    )
    op.create_table(
        "readings",
        *_per_reading_columns(),
        sa.Column("received_at", UTC_DATETIME, nullable=False),
        _device_fk("readings"),
        sa.PrimaryKeyConstraint("device_id", "seq", name="pk_readings"),
    )
    op.create_index("ix_readings_device_id_t", "readings", ["device_id", "t"])
    op.create_table(
        "checkpoints",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("device_id", sa.Integer(), nullable=False),
        sa.Column("seq", sa.BigInteger(), nullable=False),
        sa.Column("steps", sa.BigInteger(), nullable=False),
        sa.Column("state", sa.LargeBinary(), nullable=False),
        sa.Column("state_sha256", sa.String(length=64), nullable=False),
        sa.Column("created_at", UTC_DATETIME, nullable=False),
        _device_fk("checkpoints"),
        sa.PrimaryKeyConstraint("id", name="pk_checkpoints"),
    )
    op.create_index("ix_checkpoints_device_id_seq", "checkpoints", ["device_id", "seq"])
    op.create_table(
        "predictions",
        *_per_reading_columns(),
        _device_fk("predictions"),
        sa.PrimaryKeyConstraint("device_id", "seq", name="pk_predictions"),
    )
    op.create_index("ix_predictions_device_id_t", "predictions", ["device_id", "t"])
    op.create_table(
        "step_size_snapshots",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("device_id", sa.Integer(), nullable=False),
        sa.Column("step", sa.BigInteger(), nullable=False),
        sa.Column("seq", sa.BigInteger(), nullable=False),
        sa.Column("t", sa.Double(), nullable=False),
        sa.Column("created_at", UTC_DATETIME, nullable=False),
        sa.Column("log10_min", sa.Double(), nullable=False),
        sa.Column("log10_max", sa.Double(), nullable=False),
        sa.Column("n_bins", sa.Integer(), nullable=False),
        sa.Column("never_updated", sa.Integer(), nullable=False),
        sa.Column("counts", sa.LargeBinary(), nullable=False),
        _device_fk("step_size_snapshots"),
        sa.PrimaryKeyConstraint("id", name="pk_step_size_snapshots"),
        sa.UniqueConstraint("device_id", "step", name="uq_step_size_snapshots_device_id_step"),
    )
    op.create_index("ix_step_size_snapshots_device_id_t", "step_size_snapshots", ["device_id", "t"])


def downgrade() -> None:
    op.drop_index("ix_step_size_snapshots_device_id_t", table_name="step_size_snapshots")
    op.drop_table("step_size_snapshots")
    op.drop_index("ix_predictions_device_id_t", table_name="predictions")
    op.drop_table("predictions")
    op.drop_index("ix_checkpoints_device_id_seq", table_name="checkpoints")
    op.drop_table("checkpoints")
    op.drop_index("ix_readings_device_id_t", table_name="readings")
    op.drop_table("readings")
    op.drop_table("devices")

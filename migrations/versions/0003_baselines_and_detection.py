"""Detection: baselines, the detector's statistics on each step-size snapshot, its state in checkpoints.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-13
"""

from typing import Sequence, Union

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: Union[str, Sequence[str], None] = "0002"
branch_labels: Union[str, Sequence[str], None] = None
depends_on: Union[str, Sequence[str], None] = None

UTC_DATETIME = sa.DateTime(timezone=True)
SNAPSHOT_COLUMNS = [
    ("log_step_size_means", sa.LargeBinary()),
    ("divergence", sa.LargeBinary()),
    ("device_statistic", sa.Double()),
    ("threshold", sa.Double()),
    ("baseline_version", sa.Integer()),
]


def upgrade() -> None:
    op.create_table(
        "baselines",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("device_id", sa.Integer(), nullable=False),
        sa.Column("version", sa.Integer(), nullable=False),
        sa.Column("reason", sa.String(length=20), nullable=False),
        sa.Column("step_from", sa.BigInteger(), nullable=False),
        sa.Column("step_to", sa.BigInteger(), nullable=False),
        sa.Column("t_from", sa.Double(), nullable=False),
        sa.Column("t_to", sa.Double(), nullable=False),
        sa.Column("seq", sa.BigInteger(), nullable=False),
        sa.Column("n_snapshots", sa.Integer(), nullable=False),
        sa.Column("detector", sa.JSON(), nullable=False),
        sa.Column("log10_min", sa.Double(), nullable=False),
        sa.Column("log10_max", sa.Double(), nullable=False),
        sa.Column("n_bins", sa.Integer(), nullable=False),
        sa.Column("counts", sa.LargeBinary(), nullable=False),
        sa.Column("created_at", UTC_DATETIME, nullable=False),
        sa.Column("retired_at", UTC_DATETIME, nullable=True),
        sa.ForeignKeyConstraint(["device_id"], ["devices.id"], name="fk_baselines_device_id_devices",
                                ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id", name="pk_baselines"),
        sa.UniqueConstraint("device_id", "version", name="uq_baselines_device_id_version"),
    )
    # batch mode: SQLite cannot drop a column in place, and the downgrade must run there too.
    with op.batch_alter_table("step_size_snapshots") as batch:
        for name, column_type in SNAPSHOT_COLUMNS:
            batch.add_column(sa.Column(name, column_type, nullable=True))
    with op.batch_alter_table("checkpoints") as batch:
        batch.add_column(sa.Column("detector_state", sa.JSON(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("checkpoints") as batch:
        batch.drop_column("detector_state")
    with op.batch_alter_table("step_size_snapshots") as batch:
        for name, _ in reversed(SNAPSHOT_COLUMNS):
            batch.drop_column(name)
    op.drop_table("baselines")

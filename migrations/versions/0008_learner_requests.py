"""Fleet: requests that need a device's live learner (a checkpoint now, a baseline capture or
reset), handed by a server to the worker holding the device's lease.

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-16
"""

from typing import Sequence, Union

import sqlalchemy as sa
from alembic import op

revision: str = "0008"
down_revision: Union[str, Sequence[str], None] = "0007"
branch_labels: Union[str, Sequence[str], None] = None
depends_on: Union[str, Sequence[str], None] = None

UTC_DATETIME = sa.DateTime(timezone=True)

# Spelled out here, not imported from app.fleet.models: a migration is the schema of its revision.
ACTIONS = ("checkpoint", "capture_baseline", "reset_baseline")
STATES = ("pending", "running", "done", "failed", "expired")


def _one_of(column: str, values: tuple[str, ...]) -> str:
    return f"{column} IN ({', '.join(repr(value) for value in values)})"


def upgrade() -> None:
    op.create_table(
        "learner_requests",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("device_id", sa.Integer(), nullable=False),
        sa.Column("action", sa.String(length=16), nullable=False),
        sa.Column("state", sa.String(length=8), nullable=False),
        sa.Column("created_at", UTC_DATETIME, nullable=False),
        sa.Column("expires_at", UTC_DATETIME, nullable=False),
        sa.Column("worker_id", sa.String(length=100), nullable=True),
        sa.Column("result", sa.JSON(), nullable=True),
        sa.Column("error", sa.Text(), nullable=True),
        sa.Column("finished_at", UTC_DATETIME, nullable=True),
        sa.CheckConstraint(_one_of("action", ACTIONS), name=op.f("ck_learner_requests_action")),
        sa.CheckConstraint(_one_of("state", STATES), name=op.f("ck_learner_requests_state")),
        sa.ForeignKeyConstraint(["device_id"], ["devices.id"], name="fk_learner_requests_device_id_devices",
                                ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id", name="pk_learner_requests"),
    )
    op.create_index("ix_learner_requests_state_device_id", "learner_requests", ["state", "device_id"])


def downgrade() -> None:
    # Requests are coordination only (their effects, checkpoints and baselines, are in their own
    # tables): below 0008 a server with external learners answers them 409 again.
    op.drop_index("ix_learner_requests_state_device_id", table_name="learner_requests")
    op.drop_table("learner_requests")

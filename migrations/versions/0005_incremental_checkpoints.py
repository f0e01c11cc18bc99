"""Incremental checkpoints: a checkpoint is full or a delta on a base checkpoint.

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-16
"""

from typing import Sequence, Union

import sqlalchemy as sa
from alembic import op

revision: str = "0005"
down_revision: Union[str, Sequence[str], None] = "0004"
branch_labels: Union[str, Sequence[str], None] = None
depends_on: Union[str, Sequence[str], None] = None


def upgrade() -> None:
    # Every checkpoint written before this revision holds the whole state: 'full', no base.
    # batch mode: SQLite cannot add a check constraint (or drop a column) in place.
    with op.batch_alter_table("checkpoints") as batch:
        batch.add_column(sa.Column("kind", sa.String(length=8), nullable=False, server_default="full"))
        batch.add_column(sa.Column("base_id", sa.Integer(), nullable=True))
        batch.create_check_constraint(op.f("ck_checkpoints_kind"), "kind IN ('full', 'delta')")
        batch.create_check_constraint(
            op.f("ck_checkpoints_delta_has_base"),
            "(kind = 'full' AND base_id IS NULL) OR (kind = 'delta' AND base_id IS NOT NULL)")


def downgrade() -> None:
    # A delta cannot be read without its chain, and the schema below has no chains: the
    # deltas go, the full checkpoints stay (a learner restarts from the newest full one and
    # replays; readings were pruned only up to the oldest restorable, which a full covers).
    op.execute("DELETE FROM checkpoints WHERE kind = 'delta'")
    with op.batch_alter_table("checkpoints") as batch:
        batch.drop_constraint(op.f("ck_checkpoints_delta_has_base"), type_="check")
        batch.drop_constraint(op.f("ck_checkpoints_kind"), type_="check")
        batch.drop_column("base_id")
        batch.drop_column("kind")

"""Alerts say why: an ``evidence`` text per alert, and the reading-level and residual kinds.

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-16
"""

from typing import Sequence, Union

import sqlalchemy as sa
from alembic import op

revision: str = "0007"
down_revision: Union[str, Sequence[str], None] = "0006"
branch_labels: Union[str, Sequence[str], None] = None
depends_on: Union[str, Sequence[str], None] = None

# Spelled out here, not imported from engine.alerting: a migration is the schema of its
# revision, whatever the code's kinds become later.
OLD_KINDS = ("rising", "falling", "no_data")
NEW_KINDS = ("rising", "falling", "biased", "noisy", "flat", "stuck", "missing", "out_of_range", "no_data")


def _one_of(values: tuple[str, ...]) -> str:
    return f"kind IN ({', '.join(repr(value) for value in values)})"


def upgrade() -> None:
    # batch mode: SQLite cannot change a check constraint in place (it copies the table).
    with op.batch_alter_table("alerts") as batch:
        batch.add_column(sa.Column("evidence", sa.Text(), nullable=True))
        batch.drop_constraint(op.f("ck_alerts_kind"), type_="check")
        batch.create_check_constraint(op.f("ck_alerts_kind"), _one_of(NEW_KINDS))


def downgrade() -> None:
    # The schema below knows only the step-size kinds and no_data: alerts of the newer kinds
    # (residual and reading-check detectors) cannot be kept there and go; the others stay,
    # without their evidence.
    kept = ", ".join(repr(kind) for kind in OLD_KINDS)
    op.execute(f"DELETE FROM alerts WHERE kind NOT IN ({kept})")
    with op.batch_alter_table("alerts") as batch:
        batch.drop_constraint(op.f("ck_alerts_kind"), type_="check")
        batch.create_check_constraint(op.f("ck_alerts_kind"), _one_of(OLD_KINDS))
        batch.drop_column("evidence")

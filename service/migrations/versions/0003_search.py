"""Hyperparameter search: a sweep's search spec and its Tune objects' state; a run's
configuration index, its values of the search axes and why early stopping ended it.

Revision ID: 0003
Revises: 0002
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.add_column("sweeps", sa.Column("search", sa.JSON(none_as_null=True), nullable=True))
    op.add_column("sweeps", sa.Column("searcher_state", sa.LargeBinary(), nullable=True))
    op.add_column("sweeps", sa.Column("stopper_state", sa.LargeBinary(), nullable=True))
    op.add_column("runs", sa.Column("config_index", sa.Integer(), nullable=True))
    op.add_column("runs", sa.Column("params", sa.JSON(none_as_null=True), nullable=True))
    op.add_column("runs", sa.Column("stop_reason", sa.Text(), nullable=True))
    op.create_index("ix_runs_config_index", "runs", ["config_index"])


def downgrade() -> None:
    op.drop_index("ix_runs_config_index", "runs")
    with op.batch_alter_table("runs") as batch:
        for column in ("stop_reason", "params", "config_index"):
            batch.drop_column(column)
    with op.batch_alter_table("sweeps") as batch:
        for column in ("stopper_state", "searcher_state", "search"):
            batch.drop_column(column)

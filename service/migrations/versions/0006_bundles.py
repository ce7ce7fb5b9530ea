"""Results bundles: the bundles imported from other instances, their sweeps, their runs'
metric histories, and runs.origin (where an imported run ran).

Revision ID: 0006
Revises: 0005
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "bundles",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("name", sa.String(200), nullable=False),
        sa.Column("sha256", sa.String(64), nullable=False),
        sa.Column("format_version", sa.Integer(), nullable=False),
        sa.Column("source_instance", sa.String(64), nullable=False),
        sa.Column("exported_at", sa.DateTime(), nullable=False),
        sa.Column("imported_at", sa.DateTime(), nullable=False),
        sa.Column("size", sa.Integer(), nullable=False),
        sa.Column("summary", sa.JSON(), nullable=False))
    op.create_table(
        "bundle_sweeps",
        sa.Column("sweep_id", sa.Integer(), sa.ForeignKey("sweeps.id"), primary_key=True),
        sa.Column("bundle_id", sa.Integer(), sa.ForeignKey("bundles.id"), nullable=False),
        sa.Column("source_instance", sa.String(64), nullable=False),
        sa.Column("source_sweep_id", sa.Integer(), nullable=False),
        sa.Column("origin", sa.JSON(), nullable=False),
        sa.UniqueConstraint("source_instance", "source_sweep_id", name="uq_bundle_sweeps_source"))
    op.create_index("ix_bundle_sweeps_bundle_id", "bundle_sweeps", ["bundle_id"])
    op.create_table(
        "bundle_metrics",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("run_id", sa.Integer(), sa.ForeignKey("runs.id"), nullable=False),
        sa.Column("name", sa.String(250), nullable=False),
        sa.Column("points", sa.JSON(), nullable=False),
        sa.UniqueConstraint("run_id", "name", name="uq_bundle_metrics_run_name"))
    op.add_column("runs", sa.Column("origin", sa.JSON(none_as_null=True), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("runs") as batch:
        batch.drop_column("origin")
    op.drop_table("bundle_metrics")
    op.drop_index("ix_bundle_sweeps_bundle_id", "bundle_sweeps")
    op.drop_table("bundle_sweeps")
    op.drop_table("bundles")

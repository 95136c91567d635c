"""calibrations: T_base_cam fitted from samples a client collected on its own robot

Revision ID: 0003
Revises: 0002
Create Date: 2025-03-01

A new table only: existing jobs, models and artifacts are untouched. model_id is nullable (a client
may calibrate without naming the model it collected with) and refers to models.id.
"""

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "calibrations",
        sa.Column("id", sa.String(32), primary_key=True),
        sa.Column(
            "model_id",
            sa.String(32),
            sa.ForeignKey("models.id", name="fk_calibrations_model_id"),
            nullable=True,
        ),
        sa.Column("t_base_cam", sa.JSON(), nullable=False),
        sa.Column("position_m", sa.JSON(), nullable=False),
        sa.Column("quaternion_wxyz", sa.JSON(), nullable=False),
        sa.Column("residual_rms_mm", sa.Float(), nullable=False),
        sa.Column("residual_max_mm", sa.Float(), nullable=False),
        sa.Column("residuals_mm", sa.JSON(), nullable=False),
        sa.Column("n_samples", sa.Integer(), nullable=False),
        sa.Column("n_inliers", sa.Integer(), nullable=False),
        sa.Column("inlier_mask", sa.JSON(), nullable=False),
        sa.Column("rotation_sigma_deg", sa.Float(), nullable=True),
        sa.Column("translation_sigma_mm", sa.Float(), nullable=True),
        sa.Column("sigma_method", sa.String(32), nullable=False),
        sa.Column("bootstrap_resamples", sa.Integer(), nullable=True),
        sa.Column("tool_offset_m", sa.JSON(), nullable=False),
        sa.Column("samples", sa.JSON(), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
    )
    op.create_index("ix_calibrations_model_id", "calibrations", ["model_id"])
    op.create_index("ix_calibrations_created_at", "calibrations", ["created_at"])


def downgrade() -> None:
    op.drop_index("ix_calibrations_created_at", table_name="calibrations")
    op.drop_index("ix_calibrations_model_id", table_name="calibrations")
    op.drop_table("calibrations")

"""calibrations: the arm the joints were of, the kinematics the fit used, the kinematic sigmas

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-20

Existing calibrations were fitted on the UR10's nominal DH without an allowance: robot 'ur10',
kinematics NULL, kinematic sigmas 0 (what they were).
"""

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("calibrations") as batch:
        batch.add_column(sa.Column("robot", sa.String(16), nullable=False, server_default="ur10"))
        batch.add_column(sa.Column("kinematics", sa.JSON(), nullable=True))
        batch.add_column(
            sa.Column("kinematic_rotation_sigma_deg", sa.Float(), nullable=False, server_default="0")
        )
        batch.add_column(
            sa.Column("kinematic_translation_sigma_mm", sa.Float(), nullable=False, server_default="0")
        )


def downgrade() -> None:
    with op.batch_alter_table("calibrations") as batch:
        batch.drop_column("kinematic_translation_sigma_mm")
        batch.drop_column("kinematic_rotation_sigma_deg")
        batch.drop_column("kinematics")
        batch.drop_column("robot")

"""models.calibration: the T_base_cam fitted after training, stored with the model

Revision ID: 0002
Revises: 0001
Create Date: 2025-02-01

Nullable: models registered before this revision keep their rows and have no calibration (the API
says so); re-training one stores it.
"""

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("models") as batch:
        batch.add_column(sa.Column("calibration", sa.JSON(), nullable=True))


def downgrade() -> None:
    # On SQLite a dropped column is a table copy; batch mode carries the constraints across.
    with op.batch_alter_table("models") as batch:
        batch.drop_column("calibration")

"""experiment_figures: a finished experiment's figures as drawn, served instead of drawn again

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-25

A new table only; an experiment finished before this revision has its figures drawn when first
asked for, as every experiment does.
"""

import sqlalchemy as sa
from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "experiment_figures",
        sa.Column(
            "experiment_id",
            sa.String(32),
            sa.ForeignKey("experiments.id", name="fk_experiment_figures_experiment_id"),
            primary_key=True,
        ),
        sa.Column("name", sa.String(64), primary_key=True),
        sa.Column("runs_sha256", sa.String(64), nullable=False),
        sa.Column("png", sa.LargeBinary(), nullable=False),
        sa.Column("drawn_at", sa.DateTime(), nullable=False),
    )


def downgrade() -> None:
    op.drop_table("experiment_figures")

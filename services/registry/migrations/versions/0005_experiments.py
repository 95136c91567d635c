"""experiments: a grid of training runs submitted through the queue, and its cells' jobs

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-20

New tables only: jobs, models and artifacts are untouched (a cell's job is an ordinary job; the
experiment -> job mapping is the link table experiment_jobs).
"""

import sqlalchemy as sa
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "experiments",
        sa.Column("id", sa.String(32), primary_key=True),
        sa.Column("grid", sa.JSON(), nullable=False),
        sa.Column("grid_sha256", sa.String(64), nullable=False),
        sa.Column("idempotency_key", sa.String(255), nullable=True),
        sa.Column("cells", sa.Integer(), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.UniqueConstraint("idempotency_key", name="uq_experiments_idempotency_key"),
    )
    op.create_index("ix_experiments_created_at", "experiments", ["created_at"])
    op.create_table(
        "experiment_jobs",
        sa.Column(
            "experiment_id",
            sa.String(32),
            sa.ForeignKey("experiments.id", name="fk_experiment_jobs_experiment_id"),
            primary_key=True,
        ),
        sa.Column("position", sa.Integer(), primary_key=True),
        sa.Column(
            "job_id",
            sa.String(32),
            sa.ForeignKey("jobs.id", name="fk_experiment_jobs_job_id"),
            nullable=False,
        ),
        sa.Column("cell", sa.JSON(), nullable=False),
    )
    op.create_index("ix_experiment_jobs_job_id", "experiment_jobs", ["job_id"])


def downgrade() -> None:
    op.drop_index("ix_experiment_jobs_job_id", table_name="experiment_jobs")
    op.drop_table("experiment_jobs")
    op.drop_index("ix_experiments_created_at", table_name="experiments")
    op.drop_table("experiments")

"""The first schema (fa 0.1: jobs, metrics, checkpoints and a schema_version table).

A database made before fa used Alembic is stamped with this revision and then
upgraded. Creating it from scratch is for tests that need a version-1 database.

Revision ID: 0001
Revises:
"""

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None


def _now(dialect: str) -> sa.TextClause:
    if dialect == "sqlite":
        return sa.text("((julianday('now') - 2440587.5) * 86400.0)")
    return sa.text("extract(epoch from clock_timestamp())::float8")


def upgrade() -> None:
    now = _now(op.get_bind().dialect.name)
    op.create_table(
        "schema_version",
        sa.Column("version", sa.Integer, primary_key=True),
        sa.Column("applied_at", sa.Float, nullable=False, server_default=now),
    )
    op.create_table(
        "jobs",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("key", sa.String(32), nullable=False, unique=True),
        sa.Column("phase", sa.String(128), nullable=False),
        sa.Column("env_id", sa.String(128), nullable=False),
        sa.Column("arch", sa.String(64), nullable=False),
        sa.Column("condition", sa.String(256), nullable=False),
        sa.Column("seed", sa.Integer, nullable=False),
        sa.Column("config", sa.JSON, nullable=False),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("priority", sa.Integer, nullable=False),
        sa.Column("timesteps", sa.Integer, nullable=False),
        sa.Column("steps_done", sa.Integer, nullable=False),
        sa.Column("checkpoint_step", sa.Integer),
        sa.Column("attempts", sa.Integer, nullable=False),
        sa.Column("max_attempts", sa.Integer, nullable=False),
        sa.Column("lease_owner", sa.String(128)),
        sa.Column("lease_expires_at", sa.Float),
        sa.Column("heartbeat_at", sa.Float),
        sa.Column("created_at", sa.Float, nullable=False, server_default=now),
        sa.Column("started_at", sa.Float),
        sa.Column("finished_at", sa.Float),
        sa.Column("cancel_requested", sa.Boolean, nullable=False),
        sa.Column("error", sa.Text),
        sa.Column("noisy_positions", sa.JSON),
        sa.Column("steps_per_second", sa.Float),
        sa.Column("last_eval_return", sa.Float),
    )
    op.create_index("ix_jobs_claim", "jobs", ["status", "priority", "id"])
    op.create_table(
        "metrics",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("job_id", sa.Integer, sa.ForeignKey("jobs.id", ondelete="CASCADE"), nullable=False),
        sa.Column("kind", sa.String(16), nullable=False),
        sa.Column("timestep", sa.Integer, nullable=False),
        sa.Column("value", sa.Float, nullable=False),
        sa.Column("data", sa.JSON),
        sa.Column("attempt", sa.Integer, nullable=False),
    )
    op.create_index("ix_metrics_job_kind_step", "metrics", ["job_id", "kind", "timestep"])
    op.create_table(
        "checkpoints",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("job_id", sa.Integer, sa.ForeignKey("jobs.id", ondelete="CASCADE"), nullable=False),
        sa.Column("timestep", sa.Integer, nullable=False),
        sa.Column("attempt", sa.Integer, nullable=False),
        sa.Column("final", sa.Boolean, nullable=False),
        sa.Column("size", sa.Integer, nullable=False),
        sa.Column("sha256", sa.String(64), nullable=False),
        sa.Column("created_at", sa.Float, nullable=False, server_default=now),
        sa.Column("blob", sa.LargeBinary, nullable=False),
        sa.UniqueConstraint("job_id", "timestep", name="uq_checkpoint_job_step"),
    )
    op.execute("INSERT INTO schema_version (version) VALUES (1)")

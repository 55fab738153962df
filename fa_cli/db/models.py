"""The database's tables and its clock: what fa stores, for SQLite and PostgreSQL alike.

Opening a database is :mod:`fa_cli.db.engine`'s; creating and upgrading its schema is
:mod:`fa_cli.db.migrations`' (whose scripts are the history of these tables).
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import (
    JSON,
    Boolean,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.ext.compiler import compiles
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column
from sqlalchemy.sql.expression import FunctionElement

from fa_cli.config import DEFAULT_MAX_ATTEMPTS
from fa_cli.states import JobStatus

# The Alembic revision this fa writes; tests check it is the scripts' head.
SCHEMA_REVISION = "0003"
# Revisions this fa can upgrade from. "0001" is also what a database with the
# pre-Alembic ``schema_version`` table (version 1) is.
KNOWN_REVISIONS = ("0001", "0002", "0003")


# --- the database's clock -------------------------------------------------------------


class db_epoch(FunctionElement):
    """Seconds since the Unix epoch by the database server's clock, as a float."""

    type = Float()
    inherit_cache = True


@compiles(db_epoch, "sqlite")
def _db_epoch_sqlite(element: Any, compiler: Any, **kw: Any) -> str:
    return "((julianday('now') - 2440587.5) * 86400.0)"


@compiles(db_epoch, "postgresql")
def _db_epoch_pg(element: Any, compiler: Any, **kw: Any) -> str:
    return "extract(epoch from clock_timestamp())::float8"


# --- models -----------------------------------------------------------------------------


class Base(DeclarativeBase):
    pass


class Job(Base):
    """One training run. ``config`` is the :class:`~fa_cli.config.JobConfig` as JSON."""

    __tablename__ = "jobs"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    key: Mapped[str] = mapped_column(String(32), unique=True)
    phase: Mapped[str] = mapped_column(String(128))
    env_id: Mapped[str] = mapped_column(String(128))
    arch: Mapped[str] = mapped_column(String(64))
    condition: Mapped[str] = mapped_column(String(256))
    seed: Mapped[int] = mapped_column(Integer)
    config: Mapped[dict[str, Any]] = mapped_column(JSON)
    status: Mapped[str] = mapped_column(String(16), default=JobStatus.QUEUED)
    priority: Mapped[int] = mapped_column(Integer, default=0)
    timesteps: Mapped[int] = mapped_column(Integer)
    steps_done: Mapped[int] = mapped_column(Integer, default=0)
    checkpoint_step: Mapped[int | None] = mapped_column(Integer)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    max_attempts: Mapped[int] = mapped_column(Integer, default=DEFAULT_MAX_ATTEMPTS)
    lease_owner: Mapped[str | None] = mapped_column(String(128))
    lease_expires_at: Mapped[float | None] = mapped_column(Float)
    heartbeat_at: Mapped[float | None] = mapped_column(Float)
    created_at: Mapped[float] = mapped_column(Float, server_default=db_epoch())
    started_at: Mapped[float | None] = mapped_column(Float)
    finished_at: Mapped[float | None] = mapped_column(Float)
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    error: Mapped[str | None] = mapped_column(Text)
    noisy_positions: Mapped[list[int] | None] = mapped_column(JSON)
    steps_per_second: Mapped[float | None] = mapped_column(Float)
    last_eval_return: Mapped[float | None] = mapped_column(Float)
    # Copies of config fields that filters and reports select on, so SQL can do it (revision 0002).
    frame_stack: Mapped[int] = mapped_column(Integer)
    noise_type: Mapped[str] = mapped_column(String(16))
    noise_dims: Mapped[int] = mapped_column(Integer)
    noise_mode: Mapped[str] = mapped_column(String(16))

    __table_args__ = (Index("ix_jobs_claim", "status", "priority", "id"),)


class Attempt(Base):
    """One worker's go at a job, from claim to its end: where it ran, on what software,
    how far it got and how it ended. A released attempt (signal) is recorded too,
    although it does not count against ``max_attempts``.

    ``provenance`` holds fa's version and git commit, the versions of Python and the
    libraries that decide a result, the host and its CPU (:mod:`fa_cli.host`);
    ``log`` the worker's lines about this attempt and, when it failed, the traceback.
    """

    __tablename__ = "attempts"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    job_id: Mapped[int] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"))
    attempt: Mapped[int] = mapped_column(Integer)
    owner: Mapped[str] = mapped_column(String(256))
    started_at: Mapped[float] = mapped_column(Float, server_default=db_epoch())
    ended_at: Mapped[float | None] = mapped_column(Float)
    start_step: Mapped[int] = mapped_column(Integer, default=0)
    end_step: Mapped[int | None] = mapped_column(Integer)
    outcome: Mapped[str | None] = mapped_column(String(32))
    provenance: Mapped[dict[str, Any]] = mapped_column(JSON)
    log: Mapped[str | None] = mapped_column(Text)

    __table_args__ = (Index("ix_attempts_job", "job_id", "attempt"),)


class Metric(Base):
    """Measured points; ``kind`` says which (the row formats are in :mod:`fa_cli.records`):
    ``eval`` (one row per evaluation: mean return in ``value``; episodes, behaviour and
    attention in ``data``), ``episodes`` (the training episodes of one stretch of training,
    as columns in ``data``) and ``ppo`` (PPO's diagnostics of every update in that stretch)."""

    __tablename__ = "metrics"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    job_id: Mapped[int] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"))
    kind: Mapped[str] = mapped_column(String(16))
    timestep: Mapped[int] = mapped_column(Integer)
    value: Mapped[float] = mapped_column(Float)
    data: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    attempt: Mapped[int] = mapped_column(Integer)

    __table_args__ = (Index("ix_metrics_job_kind_step", "job_id", "kind", "timestep"),)


class Checkpoint(Base):
    """A resumable snapshot (model, optimizer, normalization, RNG, progress) as a zip blob."""

    __tablename__ = "checkpoints"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    job_id: Mapped[int] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"))
    timestep: Mapped[int] = mapped_column(Integer)
    attempt: Mapped[int] = mapped_column(Integer)
    final: Mapped[bool] = mapped_column(Boolean, default=False)
    size: Mapped[int] = mapped_column(Integer)
    sha256: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[float] = mapped_column(Float, server_default=db_epoch())
    blob: Mapped[bytes] = mapped_column(LargeBinary)

    __table_args__ = (UniqueConstraint("job_id", "timestep", name="uq_checkpoint_job_step"),)

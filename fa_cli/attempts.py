"""Attempts: who ran a job, on what, from which step to which, and how it ended.

A worker opens an attempt when it starts a job and closes it when the job ends, fails, is
released or cancelled. A worker that dies cannot close its own: the next claim of the job
closes it as ``lost``, at the job's last heartbeat, so that the time a dead worker is charged
is the time it ran, not the time its job waited to be found.
"""

from __future__ import annotations

from typing import Any, Protocol

from sqlalchemy import case, func, insert, select, update

from fa_cli.db.engine import Store
from fa_cli.db.models import Attempt, Job, db_epoch
from fa_cli.states import JobStatus, Outcome


class AttemptedJob(Protocol):
    """What an attempt records of the claimed job it belongs to."""

    id: int
    attempt: int
    owner: str
    checkpoint_step: int | None


def close_lost_attempts(conn: Any, now: float) -> None:
    """End the open attempts of running jobs whose leases expired before ``now`` (their workers
    died): ``lost``, at the job's last heartbeat (never before the attempt began), at the job's
    last recorded step. Call it in the claim's transaction, before the claim renews the heartbeat."""
    expired = select(Job.id).where(Job.status == JobStatus.RUNNING, Job.lease_expires_at < now)
    heartbeat = select(Job.heartbeat_at).where(Job.id == Attempt.job_id).scalar_subquery()
    step = select(Job.steps_done).where(Job.id == Attempt.job_id).scalar_subquery()
    last_seen = func.coalesce(heartbeat, Attempt.started_at)
    conn.execute(
        update(Attempt)
        .where(Attempt.ended_at.is_(None), Attempt.job_id.in_(expired))
        .values(ended_at=case((last_seen > Attempt.started_at, last_seen), else_=Attempt.started_at),
                outcome=Outcome.LOST, end_step=step)
    )


def start_attempt(store: Store, job: AttemptedJob, provenance: dict[str, Any]) -> int:
    """Record that this worker now runs ``job`` (its provenance included); returns the record's id.

    An earlier attempt still open here (one the claim could not close) ends ``lost`` now.
    """
    with store.write() as conn:
        conn.execute(
            update(Attempt)
            .where(Attempt.job_id == job.id, Attempt.ended_at.is_(None))
            .values(ended_at=db_epoch(), outcome=Outcome.LOST)
        )
        return conn.execute(
            insert(Attempt)
            .values(
                job_id=job.id,
                attempt=job.attempt,
                owner=job.owner,
                start_step=job.checkpoint_step or 0,
                provenance=provenance,
            )
            .returning(Attempt.id)
        ).scalar_one()


def end_attempt(store: Store, attempt_id: int, *, outcome: str, log: str | None = None) -> None:
    """Close an attempt record: how it ended, the job's durable step then, and its log."""
    with store.write() as conn:
        job_id = select(Attempt.job_id).where(Attempt.id == attempt_id).scalar_subquery()
        step = select(Job.steps_done).where(Job.id == job_id).scalar_subquery()
        conn.execute(
            update(Attempt).where(Attempt.id == attempt_id).values(ended_at=db_epoch(), outcome=outcome, end_step=step, log=log)
        )

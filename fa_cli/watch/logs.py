"""``fa logs JOB``: every attempt at a job, from the database, readable on any machine.

Each attempt (``attempts`` table, written by the worker) carries its outcome, the
worker's lines about it, the traceback when it failed, the host and software it
ran on (``provenance``) and, under Slurm, the job, array task, node and the Slurm
log file's path (``provenance["slurm"]``, :func:`fa_cli.workers.slurm.slurm_environment`).
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import select

from fa_cli.db.engine import Store
from fa_cli.db.models import Attempt, Job
from fa_cli.errors import LogsError


def collect_logs(store: Store, job_id: int, *, attempt: int | None = None) -> dict[str, Any]:
    """A JSON-able account of job ``job_id`` and its attempts (only attempt number ``attempt`` if given)."""
    with store.read() as conn:
        job = conn.execute(
            select(Job.id, Job.condition, Job.seed, Job.phase, Job.status, Job.attempts, Job.max_attempts,
                   Job.steps_done, Job.timesteps, Job.error, Job.lease_owner).where(Job.id == job_id)
        ).first()
        if job is None:
            raise LogsError(f"no job with id {job_id}; `fa status` lists the jobs")
        query = select(Attempt.__table__).where(Attempt.job_id == job_id).order_by(Attempt.id)
        rows = conn.execute(query).all()
    attempts = []
    for row in rows:
        provenance = row.provenance or {}
        attempts.append({
            "record": row.id,
            "attempt": row.attempt,
            "owner": row.owner,
            "host": provenance.get("host"),
            "slurm": provenance.get("slurm"),
            "started_at": row.started_at,
            "ended_at": row.ended_at,
            "start_step": row.start_step,
            "end_step": row.end_step,
            "outcome": row.outcome or ("running" if row.ended_at is None else None),
            "git_commit": provenance.get("git_commit"),
            "attention_core": provenance.get("attention_core"),  # the C kernel or torch ops (fa_cli.nets.native)
            "log": row.log,
        })
    if attempt is not None:
        chosen = [a for a in attempts if a["attempt"] == attempt]
        if not chosen:
            numbers = ", ".join(str(a["attempt"]) for a in attempts) or "none yet"
            raise LogsError(f"job {job_id} has no attempt {attempt} (attempts: {numbers})")
        attempts = chosen
    return {
        "job": {
            "id": job.id, "phase": job.phase, "condition": job.condition, "seed": job.seed, "status": job.status,
            "attempts": job.attempts, "max_attempts": job.max_attempts, "steps": job.steps_done, "budget": job.timesteps,
            "error": job.error, "lease_owner": job.lease_owner,
        },
        "attempts": attempts,
    }

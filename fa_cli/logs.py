"""``fa logs JOB``: every attempt at a job, from the database, readable on any machine.

Each attempt (``attempts`` table, written by the worker) carries its outcome, the
worker's lines about it, the traceback when it failed, the host and software it
ran on (``provenance``) and, under Slurm, the job, array task, node and the Slurm
log file's path (``provenance["slurm"]``, :func:`fa_cli.launch.slurm_environment`).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from rich.console import Console
from sqlalchemy import select

from fa_cli.config import FaError
from fa_cli.store import Attempt, Job, Store
from fa_cli.untrusted import shown


class LogsError(FaError, LookupError):
    """No such job or attempt; the message says what exists."""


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
            "attention_core": provenance.get("attention_core"),  # the C kernel or torch ops (fa_cli.native)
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


def _when(epoch: float | None) -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(epoch)) if epoch is not None else "-"


def _span(start: float | None, end: float | None) -> str:
    if start is None or end is None:
        return ""
    seconds = int(end - start)
    hours, rest = divmod(seconds, 3600)
    minutes, secs = divmod(rest, 60)
    return f" ({hours}h{minutes:02d}m)" if hours else f" ({minutes}m{secs:02d}s)"


def print_logs(report: dict[str, Any], console: Console) -> None:
    """Render :func:`collect_logs`' account: a header, then each attempt and its log."""
    from fa_cli.status import short_condition

    job = report["job"]
    console.print(
        f"[bold]job {job['id']}[/] ({shown(short_condition(job['condition']))} seed {job['seed']}, phase {shown(job['phase'])}): "
        f"{shown(job['status'])}, {job['steps']:,}/{job['budget']:,} steps, attempt {job['attempts']} of {job['max_attempts']}",
        highlight=False,
    )
    if not report["attempts"]:
        console.print("no attempt yet" + (f"; held by {shown(job['lease_owner'])}" if job["lease_owner"] else ""), highlight=False)
    for a in report["attempts"]:
        where = a["host"] or a["owner"].split("/")[0]
        slurm = a.get("slurm") or None
        if slurm:
            task = (f"{slurm['array_job_id']}_{slurm['array_task_id']}" if slurm.get("array_job_id") else slurm.get("job_id"))
            where += f", Slurm job {task}" + (f" (restart {slurm['restart_count']})" if slurm.get("restart_count") else "")
        steps = f"steps {a['start_step']:,} -> {a['end_step']:,}" if a["end_step"] is not None else f"from step {a['start_step']:,}"
        console.print(
            f"\n[bold]── attempt {a['attempt']}: {shown(a['outcome'] or '?')}[/] on {shown(where)}, {_when(a['started_at'])}"
            f"{_span(a['started_at'], a['ended_at'])}, {steps}",
            highlight=False, soft_wrap=True,
        )
        core = f"; attention: {a['attention_core']}" if a.get("attention_core") else ""
        console.print(f"worker {shown(a['owner'])}{shown(core)}", highlight=False)
        if slurm and slurm.get("log"):
            here = "" if Path(slurm["log"]).exists() else " (not on this machine)"
            console.print(f"Slurm log: {shown(slurm['log'])}{here}", highlight=False)
        if a["log"]:
            console.print(shown(a["log"], limit=None, one_line=False), highlight=False, soft_wrap=True)
        elif a["outcome"] == "lost":
            console.print("no log: the worker was killed or lost its lease before it could write one"
                          + (" (see the Slurm log)" if slurm and slurm.get("log") else ""), highlight=False)
        elif a["ended_at"] is None:
            console.print("still running: the log is written when the attempt ends", highlight=False)
    if job["status"] == "failed" and job["error"] and not any("Traceback" in (a["log"] or "") for a in report["attempts"]):
        console.print("\n[bold]── the job's last error[/]", highlight=False)
        console.print(shown(job["error"], limit=None, one_line=False), highlight=False, soft_wrap=True)

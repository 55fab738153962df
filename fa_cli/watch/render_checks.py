"""The checks of ``fa render-policy``'s input, torch-free: the jobs, their checkpoints and the output.

:mod:`fa_cli.watch.render` imports torch, SB3 and gymnasium (seconds); these checks run first,
so that a bad job id, checkpoint step or output path is one line in about a second.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sqlalchemy import select

from fa_cli.checkpoints import storage
from fa_cli.db.engine import Store, unsound_jobs
from fa_cli.db.models import Job
from fa_cli.errors import RenderError


@dataclass(frozen=True)
class JobInfo:
    """The columns of a job row that rendering needs."""

    id: int
    env_id: str
    status: str
    steps_done: int
    timesteps: int
    config: dict[str, Any]


def check_render(store: Store, out: Path, job_id: int, *, episodes: int, checkpoint: int | None, seed: int | None,
                 side_by_side: int | None, max_steps: int | None) -> tuple[list[JobInfo], list[int], list[str]]:
    """Check everything that can be checked before a frame is produced (:func:`~fa_cli.watch.render.render_policy`'s
    arguments), without torch, SB3 or gymnasium: a bad job, step or output fails in about a second.

    :returns: the jobs (the second one side by side), the step of each one's checkpoint, and the
        notices about unfinished jobs
    """
    if episodes < 1:
        raise RenderError(f"episodes must be >= 1 (got {episodes})")
    if max_steps is not None and max_steps < 1:
        raise RenderError(f"max_steps must be >= 1 (got {max_steps})")
    if seed is not None and seed < 0:
        raise RenderError(f"seed must be >= 0 (got {seed})")
    check_output(out)
    jobs = [_find_job(store, job_id)]
    if side_by_side is not None:
        jobs.append(_find_job(store, side_by_side))
        if jobs[1].env_id != jobs[0].env_id:
            raise RenderError(
                f"job {job_id} is {jobs[0].env_id} but job {side_by_side} is {jobs[1].env_id}; "
                "side by side needs two jobs of the same env"
            )
    steps = [_choose_step(store, jobs[0], checkpoint)] + [_choose_step(store, job, None) for job in jobs[1:]]
    notices = [_unfinished_notice(job, step) for job, step in zip(jobs, steps) if job.status != "done"]
    return jobs, steps, notices


# --- checks before anything is rendered ------------------------------------------------------


def check_output(out: Path) -> None:
    """The output must be an ``.mp4`` in an existing, writable folder."""
    if out.is_dir():
        raise RenderError(f"cannot write {out}: it is a folder; name a file such as {out / 'policy.mp4'}")
    if out.suffix.lower() != ".mp4":
        raise RenderError(f"output {out} must end in .mp4 (render-policy writes H.264 MP4 video)")
    parent = out.parent
    if not parent.exists():
        raise RenderError(f"cannot write {out}: folder {parent} does not exist (create it first)")
    if not parent.is_dir():
        raise RenderError(f"cannot write {out}: {parent} is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise RenderError(f"cannot write {out}: folder {parent} is not writable")


def _find_job(store: Store, job_id: int) -> JobInfo:
    with store.read() as conn:
        row = conn.execute(
            select(Job.id, Job.env_id, Job.status, Job.steps_done, Job.timesteps, Job.config).where(Job.id == job_id)
        ).first()
    if row is None:
        raise RenderError(f"no job with id {job_id}; `fa status` lists the jobs")
    bad = [name for name in unsound_jobs(store) if name.startswith(f"job {job_id}: ")]
    if bad:
        raise RenderError(f"{bad[0]}: the row is not one fa wrote (a hand edit?); fix it or render another job")
    return JobInfo(row.id, row.env_id, row.status, int(row.steps_done or 0), row.timesteps, row.config)


def _choose_step(store: Store, job: JobInfo, checkpoint: int | None) -> int:
    """The newest stored checkpoint step, or ``checkpoint`` if it was saved."""
    saved = storage.checkpoint_steps(store, job.id)
    if not saved:
        raise RenderError(f"job {job.id} has no checkpoint yet: run fa work first")
    if checkpoint is None:
        return saved[0]
    if checkpoint not in saved:
        listed = ", ".join(str(s) for s in saved)
        raise RenderError(f"job {job.id} has no checkpoint at step {checkpoint}; saved steps: {listed}")
    return checkpoint


def _unfinished_notice(job: JobInfo, step: int) -> str:
    return (
        f"job {job.id} is {job.status} ({job.steps_done:,} of {job.timesteps:,} steps): "
        f"showing its checkpoint at step {step:,}, not a final policy"
    )

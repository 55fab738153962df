"""What ``fa status`` shows: counts by status and phase, and every running job's progress."""

from __future__ import annotations

from typing import Any

from sqlalchemy import func, select

from fa_cli.architectures import ARCH_SHORT
from fa_cli.db.engine import Store, sound_job, unsound_jobs
from fa_cli.db.models import Job, db_epoch
from fa_cli.holders import dead_holders
from fa_cli.host import parse_owner
from fa_cli.states import JOB_STATES, JobStatus
from fa_cli.watch.progress import queue_progress


def collect_status(store: Store) -> dict[str, Any]:
    """A JSON-able snapshot of the queue, timed by the database's clock."""
    with store.read() as conn:
        now = conn.execute(select(db_epoch())).scalar_one()
        sound = sound_job(store)
        counts = conn.execute(
            select(Job.phase, Job.status, func.count()).where(sound).group_by(Job.phase, Job.status)
        ).all()
        running = conn.execute(
            select(
                Job.id, Job.phase, Job.condition, Job.seed, Job.steps_done, Job.timesteps, Job.attempts,
                Job.max_attempts, Job.lease_owner, Job.heartbeat_at, Job.lease_expires_at,
                Job.steps_per_second, Job.last_eval_return, Job.cancel_requested,
            )
            .where(Job.status == JobStatus.RUNNING, sound)
            .order_by(Job.id)
        ).all()
        failed = conn.execute(
            select(Job.id, Job.condition, Job.seed, Job.attempts, Job.error).where(Job.status == JobStatus.FAILED, sound).order_by(Job.id)
        ).all()
    phases: dict[str, dict[str, int]] = {}
    for phase, state, count in counts:
        phases.setdefault(phase, {s: 0 for s in JOB_STATES})[state] = count
    totals = {s: sum(p[s] for p in phases.values()) for s in JOB_STATES}
    dead = dead_holders(r.lease_owner for r in running if r.lease_owner)

    return {
        "skipped": unsound_jobs(store),  # rows no reading command can show: named, not counted
        "totals": totals,
        "progress": queue_progress(store).to_dict(),
        "phases": phases,
        "running": [
            {
                "id": r.id,
                "phase": r.phase,
                "condition": r.condition,
                "seed": r.seed,
                "steps": r.steps_done,
                "budget": r.timesteps,
                "attempts": r.attempts,
                "max_attempts": r.max_attempts,
                "lease_owner": r.lease_owner,
                "slurm": _slurm_holder(r.lease_owner),
                "heartbeat_age_s": round(now - r.heartbeat_at, 1) if r.heartbeat_at else None,
                "lease_expired": bool(r.lease_expires_at is not None and r.lease_expires_at < now),
                "holder_dead": dead.get(r.lease_owner or ""),
                "steps_per_second": r.steps_per_second,
                "last_eval_return": r.last_eval_return,
                "cancel_requested": bool(r.cancel_requested),
            }
            for r in running
        ],
        "failed": [
            {"id": r.id, "condition": r.condition, "seed": r.seed, "attempts": r.attempts,
             "error": (r.error or "").splitlines()[0] if r.error else ""}
            for r in failed
        ],
    }


def _slurm_holder(owner: str | None) -> dict[str, Any] | None:
    """The Slurm job, array task and node of a lease holder started by ``fa launch slurm``; None otherwise."""
    parsed = parse_owner(owner)
    if parsed is None or parsed["slurm_job"] is None:
        return None
    return {"job": parsed["slurm_job"], "array_task": parsed["array_task"], "node": parsed["host"]}


def short_condition(condition: str) -> str:
    """``AntBulletEnv-v0|mlp|F4|clean`` -> ``Ant mlp F4 clean``: keeps the tables narrow."""
    env, _, rest = condition.partition("|")
    name = env.split("-")[0].replace("BulletEnv", "").replace("Continuous", "")
    return " ".join([name, *rest.split("|")])


# The envs' names in the terminal's compact tables (any other env: its name before the version).
ENV_SHORT = {"LunarLanderContinuous-v3": "LL", "AntBulletEnv-v0": "Ant"}


def compact_label(env_id: str, arch: str, frame_stack: int | str, noise: str, variant: str = "") -> str:
    """``LL F4 uniform-20 fa``: env, stack, noise, then arch (and variant), for tables under 100 columns."""
    env = ENV_SHORT.get(env_id, env_id.split("-")[0])
    stack = frame_stack if isinstance(frame_stack, str) else f"F{frame_stack}"
    return " ".join(part for part in (env, stack, noise, ARCH_SHORT.get(arch, arch), variant) if part)


def compact_condition(condition: str) -> str:
    """``LunarLanderContinuous-v3|frame_attention|F4|uniform-20`` -> ``LL F4 uniform-20 fa``."""
    env, arch, stack, noise, *variant = condition.split("|") + ["", "", ""][: max(0, 4 - condition.count("|") - 1)]
    return compact_label(env, arch, stack, noise, "|".join(variant))

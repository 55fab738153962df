"""What ``fa status`` shows: counts by status and phase, and every running job's progress."""

from __future__ import annotations

from typing import Any

from rich.console import Console
from rich.table import Table
from sqlalchemy import func, select

from fa_cli.holders import dead_holders
from fa_cli.states import JOB_STATES, JobStatus
from fa_cli.store import Job, Store, db_epoch, sound_job, unsound_jobs
from fa_cli.untrusted import shown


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
    from fa_cli.progress import queue_progress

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
    from fa_cli.launch import parse_owner

    parsed = parse_owner(owner)
    if parsed is None or parsed["slurm_job"] is None:
        return None
    return {"job": parsed["slurm_job"], "array_task": parsed["array_task"], "node": parsed["host"]}


def short_condition(condition: str) -> str:
    """``AntBulletEnv-v0|mlp|F4|clean`` -> ``Ant mlp F4 clean``: keeps the tables narrow."""
    env, _, rest = condition.partition("|")
    name = env.split("-")[0].replace("BulletEnv", "").replace("Continuous", "")
    return " ".join([name, *rest.split("|")])


def print_status(snapshot: dict[str, Any], console: Console) -> None:
    """Render a snapshot as rich tables."""
    if snapshot.get("skipped"):
        names = snapshot["skipped"]
        shown_names = ", ".join(names[:5]) + (f" and {len(names) - 5} more" if len(names) > 5 else "")
        console.print(f"[yellow]skipped {len(names)} bad job row(s):[/] {shown(shown_names, limit=None)} "
                      "(a hand edit or another program's write; `fa cancel JOB` or fix the row)", highlight=False,
                      soft_wrap=True)
    if not snapshot["phases"]:
        console.print("no jobs yet: `fa plan SPEC` adds some")
        return
    from fa_cli.progress import QueueProgress, progress_renderable

    console.print(progress_renderable(QueueProgress.from_dict(snapshot["progress"])))
    table = Table(title="jobs by phase")
    table.add_column("phase")
    for state in JOB_STATES:
        table.add_column(state, justify="right")
    for phase, states in snapshot["phases"].items():
        table.add_row(shown(phase), *(str(states[s]) for s in JOB_STATES))
    table.add_row("[bold]total", *(str(snapshot["totals"][s]) for s in JOB_STATES))
    console.print(table)
    if snapshot["running"]:
        running = Table(title="running")
        slurm = any(r.get("slurm") for r in snapshot["running"])
        for column in ("job", "run", "seed", "progress", "steps/s", "last eval", "attempt", "lease holder", "heartbeat",
                       *(("slurm job_task @ node",) if slurm else ())):
            running.add_column(column)
        for r in snapshot["running"]:
            beat = f"{r['heartbeat_age_s']:.0f}s ago" if r["heartbeat_age_s"] is not None else "-"
            if r["lease_expired"]:
                beat += " (lease expired: worker lost)"
            elif r.get("holder_dead"):
                beat += f" (presumed dead: {r['holder_dead']}; the next claim resumes it)"
            if r["cancel_requested"]:
                beat += " (cancelling)"
            running.add_row(
                str(r["id"]), shown(short_condition(r["condition"])), str(r["seed"]),
                f"{r['steps']:,}/{r['budget']:,} ({100 * r['steps'] / r['budget']:.0f}%)",
                f"{r['steps_per_second']:,.0f}" if r["steps_per_second"] else "-",
                f"{r['last_eval_return']:.1f}" if r["last_eval_return"] is not None else "-",
                f"{r['attempts']}/{r['max_attempts']}", shown(r["lease_owner"] or "-"), beat,
                *((shown(_slurm_cell(r.get("slurm"))),) if slurm else ()),
            )
        console.print(running)
    if snapshot["failed"]:
        failed = Table(title="failed (fa retry --failed queues them again)")
        for column in ("job", "run", "seed", "attempts", "error"):
            failed.add_column(column)
        for r in snapshot["failed"]:
            failed.add_row(str(r["id"]), shown(short_condition(r["condition"])), str(r["seed"]), str(r["attempts"]),
                           shown(r["error"]))
        console.print(failed)


def _slurm_cell(slurm: dict[str, Any] | None) -> str:
    if not slurm:
        return "-"
    task = f"{slurm['job']}_{slurm['array_task']}" if slurm["array_task"] is not None else slurm["job"]
    return f"{task} @ {slurm['node']}"

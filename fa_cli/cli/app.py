"""The ``fa`` command line: parse, call the library, print.

Every error is one line on stderr (:mod:`fa_cli.cli.base`): exit status 2 for bad input, 1 where
the database or an unforeseen exception is at fault. ``fa work`` exits 1 when a worker process crashed.
"""

from __future__ import annotations

import json
import sys
from enum import Enum
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.table import Table

import fa_cli
from fa_cli.cli.base import (
    STATE, DbOption, OneLineUsageErrors, ids_in_range, step_in_range, console, err_console, fail, guarded,
)
from fa_cli.cli.display import LiveDisplay, StageProgress, print_logs, print_report, print_skipped_rows, print_status
from fa_cli.config import (
    DEFAULT_FAULT_PATIENCE_SECONDS,
    DEFAULT_HEARTBEAT_SECONDS,
    DEFAULT_LEASE_SECONDS,
    DEFAULT_SIGNAL_SECONDS,
    MAX_DB_INT,
    MAX_WORKERS,
)
from fa_cli.db.backup import backup_sqlite, check_target
from fa_cli.db.engine import open_store, schema_revision
from fa_cli.db.models import SCHEMA_REVISION
from fa_cli.errors import FaError
from fa_cli.planning.estimate import group_text
from fa_cli.queue import cancel as cancel_jobs
from fa_cli.queue import prioritize as prioritize_jobs
from fa_cli.checkpoints.storage import prune_checkpoints
from fa_cli.queue import retry as retry_jobs
from fa_cli.watch.logs import collect_logs
from fa_cli.watch.progress import parse_duration
from fa_cli.watch.render_checks import check_render
from fa_cli.untrusted import shown
from fa_cli.watch.status import collect_status
from fa_cli.workers.slurm import (
    SlurmOptions,
    cancel_launch,
    launch_slurm,
    launch_status,
    launch_url,
    run_task,
)
from fa_cli.workers.slurm_script import setup_lines


app = typer.Typer(
    cls=OneLineUsageErrors,
    name="fa",
    help="Plan, train and report Frame Attention PPO experiments under observation noise.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
@app.callback()
def main_options(
    debug: Annotated[bool, typer.Option("--debug", help="Show tracebacks instead of one-line errors.")] = False,
) -> None:
    STATE["debug"] = debug


@app.command()
@guarded
def plan(
    spec: Annotated[Path | None, typer.Argument(help="Curriculum spec (TOML), e.g. jobs/smoke.toml.")] = None,
    db: DbOption = None,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Count and estimate only; write nothing.")] = False,
    only: Annotated[list[str] | None, typer.Option("--only", help="Keep jobs with KEY=VALUE (repeatable).")] = None,
    timesteps: Annotated[int | None, typer.Option(min=1, help="Override every phase's budget.")] = None,
    seeds: Annotated[int | None, typer.Option(min=1, help="Use seeds 0..N-1 in every phase.")] = None,
    rates_from: Annotated[
        str | None, typer.Option("--rates-from", help="Estimate CPU-hours from this database's finished attempts.")
    ] = None,
    resolve: Annotated[
        Path | None, typer.Option("--resolve", help="Instead of a spec: add the seeds each inconclusive claim of this claims file needs at 80% power.")
    ] = None,
    max_seeds: Annotated[int, typer.Option("--max-seeds", min=2, help="With --resolve: the most seeds a condition may get.")] = 10,
) -> None:
    """Expand a curriculum spec into the job table (idempotent), or with --resolve the seeds claims need."""
    if resolve is not None:
        from fa_cli.report.resolve import plan_command

        plan_command(resolve, db, max_seeds=max_seeds, dry_run=dry_run, console=console)
        return
    if spec is None:
        fail("missing argument SPEC: give a curriculum spec (e.g. jobs/smoke.toml), or --resolve CLAIMS (see fa plan --help)")
    # The trial build of each policy imports torch (~2 s): a dry run checks everything else.
    planned = fa_cli.plan(spec, db, dry_run=dry_run, only=only or (), timesteps=timesteps, seeds=seeds, rates_from=rates_from)
    result, target = planned.result, planned.target
    table = Table(title=shown(f"fa plan {spec} ({target})"))
    table.add_column("phase")
    table.add_column("would add" if dry_run else "added", justify="right")
    table.add_column("already planned", justify="right")
    table.add_column("CPU-hours", justify="right")
    digits = 1 if sum(result.cpu_hours.values()) >= 10 else 2  # a smoke plan is minutes: hundredths
    for phase in planned.phases:
        table.add_row(shown(phase), str(result.added[phase]), str(result.existing[phase]), f"{result.cpu_hours[phase]:.{digits}f}")
    table.add_row(
        "[bold]total", str(sum(result.added.values())), str(sum(result.existing.values())),
        f"{sum(result.cpu_hours.values()):.{digits}f}",
    )
    rest = ("plan-time estimates (steps/s per env in fa_cli/presets.py over each arch's cost at the frame's tokens in "
            "fa_cli/architectures.py; start-up, envs, evaluations and checkpoints in fa_cli/planning/estimate.py)")
    if result.measured:
        named = sorted(group_text(g) for g in result.measured)
        which = ", ".join(named) if len(named) <= 3 else f"{len(named)} groups (env, arch and noise width)"
        table.caption = (f"CPU-hours of {shown(which)} from measured rates (finished attempts, net of their fixed "
                         f"costs and evaluations); the rest from {rest}, scaled as the measured groups ran against theirs")
    else:
        table.caption = f"CPU-hours from {rest}"
    console.print(table)
    if dry_run:  # what the engine choice is worth (engine = "sb3" | "grouped" in the spec)
        console.print("CPU-hours with every job on engine " + "; ".join(
            f"{engine}: {sum(hours.values()):.{digits}f}" for engine, hours in result.by_engine.items()))


@app.command()
@guarded
def work(
    db: DbOption = None,
    workers: Annotated[
        int, typer.Option("--workers", "-w", min=1, max=MAX_WORKERS, help="Worker processes (one core each).")
    ] = 2,
    max_jobs: Annotated[int | None, typer.Option(min=1, help="Stop after claiming this many jobs in total.")] = None,
    exit_when_empty: Annotated[bool, typer.Option("--exit-when-empty", help="Exit when no job is claimable.")] = False,
    lease_seconds: Annotated[float, typer.Option(min=1.0, help="Lease length; a dead worker's job is resumed after it.")] = DEFAULT_LEASE_SECONDS,
    heartbeat_seconds: Annotated[float, typer.Option(min=0.1, help="Seconds between lease renewals.")] = DEFAULT_HEARTBEAT_SECONDS,
    checkpoint_minutes: Annotated[
        float | None, typer.Option(min=0.0, help="Also checkpoint after this long without one (default: at eval points only).")
    ] = None,
    no_wait: Annotated[
        bool, typer.Option("--no-wait", help="With --exit-when-empty, exit even while other workers' leases may still expire.")
    ] = False,
    fault_patience: Annotated[
        float, typer.Option(min=0.0, help="Seconds to keep retrying a full, read-only or unreachable database before stopping.")
    ] = DEFAULT_FAULT_PATIENCE_SECONDS,
    stop_after: Annotated[
        str | None, typer.Option(help="Stop by itself after this long (2h30m, 90m, 45s), as Ctrl-C does: checkpoint and release.")
    ] = None,
) -> None:
    """Train queued jobs with N worker processes; Ctrl-C checkpoints and releases them."""
    if heartbeat_seconds >= lease_seconds:
        fail(f"--heartbeat-seconds ({heartbeat_seconds}) must be shorter than --lease-seconds ({lease_seconds})")
    try:
        stop_seconds = None if stop_after is None else parse_duration(stop_after)
    except FaError as exc:
        fail(f"--stop-after: {exc}")
    raise typer.Exit(fa_cli.work(
        db, workers=workers, max_jobs=max_jobs, exit_when_empty=exit_when_empty, wait_for_leases=not no_wait,
        lease_seconds=lease_seconds, heartbeat_seconds=heartbeat_seconds, checkpoint_minutes=checkpoint_minutes,
        fault_patience=fault_patience, stop_after=stop_seconds, handle_signals=True,
        display=LiveDisplay(workers, console),
    ))


@app.command()
@guarded
def status(
    db: DbOption = None,
    as_json: Annotated[bool, typer.Option("--json", help="Machine-readable output.")] = False,
) -> None:
    """Counts by status and phase, and each running job with its progress."""
    snapshot = collect_status(open_store(db, create=False))
    if as_json:
        print(json.dumps(snapshot, indent=2))
    else:
        print_status(snapshot, console)


@app.command("tensorboard")
@guarded
def tensorboard_command(
    db: DbOption = None,
    out: Annotated[Path, typer.Option("--out", help="Folder for `tensorboard --logdir`.")] = Path("tensorboard"),
    follow: Annotated[bool, typer.Option("--follow", help="Keep appending as workers write (Ctrl-C stops).")] = False,
    only: Annotated[list[str] | None, typer.Option("--only", help="Export jobs with KEY=VALUE (repeatable).")] = None,
    interval: Annotated[float, typer.Option(min=0.1, help="Seconds between --follow passes.")] = 5.0,
) -> None:
    """Write TensorBoard event files from the database: one run per job (incremental; only reads the database)."""
    from fa_cli.watch.tensorboard import export
    from fa_cli.watch.tensorboard import follow as follow_export

    store = open_store(db, create=False)
    if not follow:
        with StageProgress(err_console, "tensorboard") as progress:
            result = export(store, out, only=only or [], progress=progress)
        rebuilt = f"; {len(result.rebuilt)} written again after a resume rewrote their rows" if result.rebuilt else ""
        console.print(
            f"{result.points:,} new point(s) in {len(result.runs)} of {result.jobs} job run(s){rebuilt} -> {out}"
            f"\nview with: tensorboard --logdir {out}", highlight=False, soft_wrap=True,
        )
        return

    def on_pass(result: Any) -> None:
        if result.points or result.rebuilt:
            rebuilt = f" ({len(result.rebuilt)} written again)" if result.rebuilt else ""
            console.print(f"{time.strftime('%H:%M:%S')} {result.points:,} new point(s) in {len(result.runs)} run(s){rebuilt}",
                          highlight=False, soft_wrap=True)
            sys.stdout.flush()

    import signal
    import time

    def on_term(_signum: int, _frame: Any) -> None:
        raise KeyboardInterrupt  # SIGTERM stops like Ctrl-C: writers closed, exit 0

    signal.signal(signal.SIGTERM, on_term)
    console.print(f"following {store.url} into {out} every {interval:g}s (Ctrl-C stops); "
                  f"view with: tensorboard --logdir {out}", highlight=False, soft_wrap=True)
    sys.stdout.flush()
    try:
        follow_export(store, out, only=only or [], interval=interval, on_pass=on_pass)
    except KeyboardInterrupt:
        console.print("stopped")


@app.command()
@guarded
def retry(
    jobs: Annotated[list[int] | None, typer.Argument(help="Job ids to queue again.", callback=ids_in_range)] = None,
    failed: Annotated[bool, typer.Option("--failed", help="Queue every failed job again.")] = False,
    from_scratch: Annotated[bool, typer.Option(
        "--from-scratch", help="Drop their checkpoints and metrics: they train again from step 0.")] = False,
    db: DbOption = None,
) -> None:
    """Queue failed or cancelled jobs again, with fresh attempts (they resume from their checkpoints)."""
    count = retry_jobs(open_store(db, create=False, upgrade=True), jobs or [], failed=failed, from_scratch=from_scratch)
    console.print(f"queued {count} job(s) again" + (", from step 0" if from_scratch and count else ""), soft_wrap=True)


@app.command()
@guarded
def cancel(
    jobs: Annotated[list[int] | None, typer.Argument(help="Job ids to cancel.", callback=ids_in_range)] = None,
    where: Annotated[list[str] | None, typer.Option("--where", help="Cancel jobs with KEY=VALUE (repeatable).")] = None,
    db: DbOption = None,
) -> None:
    """Cancel jobs: queued ones now, running ones at their next heartbeat (after a checkpoint)."""
    now, asked = cancel_jobs(open_store(db, create=False, upgrade=True), jobs or [], where=where or [])
    console.print(f"cancelled {now} queued job(s); asked {asked} running job(s) to stop", soft_wrap=True)


@app.command()
@guarded
def prioritize(
    priority: Annotated[
        int, typer.Option("--priority", min=-MAX_DB_INT, max=MAX_DB_INT, help="The new priority (higher runs first).")
    ],
    jobs: Annotated[list[int] | None, typer.Argument(help="Job ids to reorder.", callback=ids_in_range)] = None,
    where: Annotated[list[str] | None, typer.Option("--where", help="Reorder jobs with KEY=VALUE (repeatable).")] = None,
    db: DbOption = None,
) -> None:
    """Reorder the queue: give unfinished jobs a new priority (higher runs first) without planning again."""
    count = prioritize_jobs(open_store(db, create=False, upgrade=True), priority, jobs or [], where=where or [])
    console.print(f"set priority {priority} on {count} unfinished job(s)", soft_wrap=True)


@app.command()
@guarded
def upgrade(db: DbOption = None) -> None:
    """Upgrade the database's schema to this fa's (after a backup copy on SQLite); writing commands do it too."""
    with StageProgress(err_console, "upgrade") as progress:
        progress("upgrading the schema (after a backup copy on SQLite)")
        store = open_store(db, create=False, upgrade=True)
    console.print(f"{store.url} is at schema revision {schema_revision(store)} (this fa writes {SCHEMA_REVISION})", soft_wrap=True)


@app.command()
@guarded
def backup(
    dest: Annotated[Path, typer.Argument(help="The copy to write (a new file), e.g. /backups/runs-2026-01-31.sqlite.")],
    db: DbOption = None,
) -> None:
    """A consistent copy of a SQLite database, live or not, its WAL included (VACUUM INTO); `cp` is not safe while it is in use."""
    url = check_target(db, dest)  # PostgreSQL: the pg_dump line; an existing DEST is never overwritten
    store = open_store(url, create=False)  # only reads: works on a read-only database too
    with StageProgress(err_console, "backup") as progress:
        result = backup_sqlite(store, dest, progress=progress)
    console.print(
        f"backed up {store.url} to {result.dest} ({result.size / 1e6:.1f} MB, {result.jobs} jobs, "
        f"schema revision {result.revision}); use it with --db {result.dest}", highlight=False, soft_wrap=True,
    )


@app.command()
@guarded
def prune(
    keep_seeds: Annotated[
        list[int] | None, typer.Option("--keep-seed", help="Seeds whose final checkpoint stays (repeatable; default 0).")
    ] = None,
    keep_where: Annotated[
        list[str] | None,
        typer.Option("--keep-where", help="Keep the kept seeds' checkpoints only for jobs with KEY=VALUE (repeatable)."),
    ] = None,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Say what would go; change nothing.")] = False,
    db: DbOption = None,
) -> None:
    """Drop the final checkpoints of done jobs except the seeds kept for videos, and compact the file."""
    store = open_store(db, create=False, upgrade=not dry_run)
    with StageProgress(err_console, "prune") as progress:
        result = prune_checkpoints(store, keep_seeds=keep_seeds if keep_seeds else [0], keep_where=keep_where or [],
                                   dry_run=dry_run, progress=progress)
    verb = "would drop" if dry_run else "dropped"
    where = f" where {', '.join(keep_where)}" if keep_where else ""
    console.print(
        f"{verb} {result.dropped} final checkpoint(s) of done jobs ({result.dropped_bytes / 1e6:.1f} MB); "
        f"kept {result.kept} (seeds {', '.join(map(str, result.keep_seeds))}{where})"
        + (f"; file {result.size_before / 1e6:.1f} MB -> {result.size_after / 1e6:.1f} MB" if result.size_after else ""),
        soft_wrap=True,
    )


class Metric(str, Enum):
    eval = "eval"
    train = "train"


@app.command()
@guarded
def report(
    db: DbOption = None,
    out: Annotated[Path, typer.Option("--out", help="Output folder for figures and tables.")] = Path("reports"),
    metric: Annotated[Metric, typer.Option(help="Learning curves of eval returns or of training episodes.")] = Metric.eval,
    smooth: Annotated[int, typer.Option("--smooth", min=0, max=MAX_DB_INT, help="Moving average over K curve points.")] = 0,
    attention: Annotated[
        int | None, typer.Option("--attention", help="Job whose attention to plot.", callback=ids_in_range)
    ] = None,
    claims: Annotated[
        Path | None, typer.Option("--claims", help="Evaluate a claims file (TOML), e.g. claims/lunarlander.toml, into claims.md.")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the conditions and claims as JSON (summary.json, claims.json).")] = False,
) -> None:
    """Learning curves, the paper's figures, robust statistics, behaviour, attention and claims."""
    store = open_store(db, create=False)  # a bad --db, --out or --claims is one line before matplotlib and scipy
    _check_report_paths(out, claims)
    from fa_cli.report.tables import cost_line

    with StageProgress(err_console, "report") as progress:
        result = fa_cli.report(store, out, metric=metric.value, smoothing=smooth, attention_job=attention,
                               claims_file=claims, progress=progress)
    print_skipped_rows(result.skipped_rows, err_console if as_json else console, listed_by=f"{result.out_dir}/index.md")
    if as_json:
        summary = json.loads((result.out_dir / "summary.json").read_text())
        claims_json = result.out_dir / "claims.json"
        payload = {"index": str(result.index), "seconds": round(result.seconds, 1), "conditions": summary["conditions"],
                   "claims": json.loads(claims_json.read_text())["claims"] if claims is not None else [],
                   "compute": summary["compute"]}
        print(json.dumps(payload, indent=2))
        return
    print_report(result, console)
    if result.compute:
        console.print(cost_line(result), highlight=False, soft_wrap=True)
    console.print(f"report written to {result.out_dir}/index.md in {result.seconds:.1f}s", soft_wrap=True)


def _check_report_paths(out: Path, claims: Path | None) -> None:
    """What ``fa report`` can check of its paths without the report's libraries (the report checks the rest)."""
    if out.exists() and not out.is_dir():
        fail(f"cannot write the report to {out}: it is not a folder; pass another --out")
    if claims is not None and not claims.is_file():
        what = "does not exist" if not claims.exists() else "is not a regular file (a FIFO, folder or device)"
        fail(f"claims file {claims} {what}: pass a TOML file such as claims/lunarlander.toml")


@app.command("render-policy")
@guarded
def render_policy(
    job: Annotated[int, typer.Argument(help="Job id (see fa status).", callback=ids_in_range)],
    db: DbOption = None,
    out: Annotated[Path | None, typer.Option("--out", help="Video file (.mp4); default job<ID>.mp4.")] = None,
    episodes: Annotated[int, typer.Option(min=1, help="Deterministic episodes to record.")] = 1,
    checkpoint: Annotated[
        int | None, typer.Option(help="Render the checkpoint at this step (default: the newest).", callback=step_in_range)
    ] = None,
    seed: Annotated[int | None, typer.Option(help="Seed of the first episode's world.")] = None,
    side_by_side: Annotated[
        int | None,
        typer.Option("--side-by-side", help="Another job of the same env, shown on the right.", callback=ids_in_range),
    ] = None,
    max_steps: Annotated[int | None, typer.Option(min=1, help="Cut each episode after this many steps.")] = None,
) -> None:
    """Record a job's policy acting in its own env stack (noise, stacking, frozen normalization) to an H.264 MP4."""
    out = out or Path(f"job{job}.mp4")
    store = open_store(db, create=False)
    # Torch-free: a bad job, step or output is one line before the seconds of torch, SB3 and gymnasium.
    check_render(store, out, job, episodes=episodes, checkpoint=checkpoint, seed=seed,
                 side_by_side=side_by_side, max_steps=max_steps)
    with StageProgress(err_console, "render-policy") as progress:
        progress("importing torch and SB3")
        import torch

        from fa_cli.watch.render import render_policy as render
        torch.set_num_threads(1)
        result = render(store, job, out, episodes=episodes, checkpoint=checkpoint, seed=seed,
                        side_by_side=side_by_side, max_steps=max_steps, progress=progress)
    console.print(result.summary(), highlight=False, soft_wrap=True)


@app.command()
@guarded
def logs(
    job: Annotated[int, typer.Argument(help="Job id (see fa status).", callback=ids_in_range)],
    attempt: Annotated[int | None, typer.Option("--attempt", min=1, max=MAX_DB_INT, help="Only this attempt.")] = None,
    db: DbOption = None,
    as_json: Annotated[bool, typer.Option("--json", help="Machine-readable output.")] = False,
) -> None:
    """Every attempt at a job: outcome, host (Slurm job, node, log file), the worker's log and any traceback."""
    report = collect_logs(open_store(db, create=False), job, attempt=attempt)
    if as_json:
        print(json.dumps(report, indent=2))
    else:
        print_logs(report, console)


launch_app = typer.Typer(
    cls=OneLineUsageErrors, help="Run the queue's workers on a cluster's scheduler (Slurm).", no_args_is_help=True,
)
app.add_typer(launch_app, name="launch")


@launch_app.command("slurm")
@guarded
def launch_slurm_command(
    workers: Annotated[int, typer.Option("--workers", "-w", min=1, max=100_000, help="Array tasks.")],
    db: DbOption = None,
    workers_per_task: Annotated[int | None, typer.Option(min=1, max=1024, help="Worker processes in each task (default 1; under --exclusive, as many as the node's CPUs hold).")] = None,
    cpus_per_worker: Annotated[int, typer.Option(min=1, max=1024, help="CPUs (threads) of each worker.")] = 1,
    exclusive: Annotated[bool, typer.Option("--exclusive", help="Whole nodes (#SBATCH --exclusive): a task fills its node with workers.")] = False,
    partition: Annotated[str | None, typer.Option(help="Slurm partition (default: the cluster's default).")] = None,
    time_limit: Annotated[str | None, typer.Option("--time", help="Time limit per task, HH:MM:SS or D-HH:MM:SS.")] = None,
    mem: Annotated[str | None, typer.Option(help="Memory per task, e.g. 4G.")] = None,
    account: Annotated[str | None, typer.Option(help="Slurm account to charge.")] = None,
    qos: Annotated[str | None, typer.Option(help="Slurm QOS.")] = None,
    max_parallel: Annotated[int | None, typer.Option(min=1, help="Run at most K tasks at once (--array=...%K).")] = None,
    nodelist: Annotated[str | None, typer.Option(help="Only these nodes (one node allows a SQLite database).")] = None,
    requeue: Annotated[bool, typer.Option("--requeue/--no-requeue", help="Requeue a task at its time limit or on preemption while jobs remain.")] = True,
    signal_seconds: Annotated[int, typer.Option(min=10, max=86_400, help="Seconds before the time limit that Slurm sends SIGUSR2.")] = DEFAULT_SIGNAL_SECONDS,
    lease_seconds: Annotated[float, typer.Option(min=1.0, help="Lease length; a killed task's job is resumed after it.")] = DEFAULT_LEASE_SECONDS,
    heartbeat_seconds: Annotated[float, typer.Option(min=0.1, help="Seconds between lease renewals.")] = DEFAULT_HEARTBEAT_SECONDS,
    checkpoint_minutes: Annotated[
        float | None, typer.Option(min=0.0, help="Also checkpoint after this long without one (bounds a kill's loss).")
    ] = None,
    setup: Annotated[list[str] | None, typer.Option("--setup", help="A shell line run before the workers start, e.g. 'module load python/3.11' (repeatable).")] = None,
    setup_file: Annotated[Path | None, typer.Option("--setup-file", help="A file of such lines.")] = None,
    sbatch_option: Annotated[list[str] | None, typer.Option("--sbatch-option", help="A further #SBATCH option, e.g. --sbatch-option=--constraint=avx2 (repeatable).")] = None,
    directory: Annotated[Path, typer.Option("--dir", help="Where the sbatch script and the Slurm logs go.")] = Path("slurm"),
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Print the sbatch script; submit nothing.")] = False,
) -> None:
    """Submit a Slurm job array whose tasks drain the queue (PostgreSQL; SQLite on one node only)."""
    options = SlurmOptions(
        workers=workers, cpus_per_worker=cpus_per_worker, exclusive=exclusive,
        workers_per_task=workers_per_task if workers_per_task is not None else (None if exclusive else 1),
        setup=setup_lines(tuple(setup or ()), setup_file), extra=tuple(sbatch_option or ()), partition=partition, time=time_limit, mem=mem,
        account=account, qos=qos, max_parallel=max_parallel, nodelist=nodelist, requeue=requeue,
        signal_seconds=signal_seconds, lease_seconds=lease_seconds, heartbeat_seconds=heartbeat_seconds,
        checkpoint_minutes=checkpoint_minutes,
    )
    result = launch_slurm(db, options, directory=directory, dry_run=dry_run)
    if dry_run:
        print(result.text, end="")
        console.print(f"# dry run: would write {result.script} and run `sbatch --parsable {result.script}`; "
                      "nothing submitted (no database read)", highlight=False, soft_wrap=True)
        return
    spare = f"; {workers - result.open_jobs} task(s) will find nothing to claim" if workers > result.open_jobs else ""
    console.print(
        f"submitted Slurm array job {result.job_id}: {workers} task(s) ({result.name}) for {result.open_jobs} open job(s){spare}\n"
        f"script {result.script}\nlogs   {result.script.parent / 'logs'}/fa-{result.job_id}_<task>.out\n"
        f"`fa status` shows each job's task and node, `fa logs JOB` its attempts, `fa launch cancel` ends the tasks",
        highlight=False, soft_wrap=True,
    )


@launch_app.command("cancel")
@guarded
def launch_cancel_command(
    db: DbOption = None,
    job: Annotated[str | None, typer.Option("--job", help="Only this Slurm array job (default: every launch on this database).")] = None,
    now: Annotated[bool, typer.Option("--now", help="Let Slurm end them outright (scancel) instead of a checkpoint first.")] = False,
) -> None:
    """End this database's Slurm tasks: pending ones removed, running ones checkpoint and release their jobs."""
    result = cancel_launch(db, job=job, now=now)
    if not result.array_jobs:
        console.print("no Slurm task of this database's launches is queued or running", highlight=False, soft_wrap=True)
        return
    how = "ended by scancel" if now else "asked to checkpoint, release their jobs and exit (SIGTERM)"
    console.print(f"Slurm job(s) {', '.join(result.array_jobs)}: removed {result.pending} pending task(s); "
                  f"{result.running} running task(s) {how}", highlight=False, soft_wrap=True)


@launch_app.command("status")
@guarded
def launch_status_command(db: DbOption = None) -> None:
    """This database's Slurm tasks with their states (squeue), beside the fa jobs they hold."""
    tasks, gone = launch_status(db)
    if not tasks and not gone:
        console.print("no Slurm task of this database's launches is queued or running", highlight=False)
    for row in tasks:
        held = ", ".join(map(str, row.jobs)) or "-"
        console.print(f"{shown(row.task):<14} {shown(row.state):<12} {shown(row.node):<16} jobs {held}", highlight=False)
    for job_id, task in gone:
        console.print(f"job {job_id} is held by Slurm task {shown(task)}, which is no longer in Slurm's queue: "
                      "fa reclaims it at the next claim", highlight=False, soft_wrap=True)


@app.command("slurm-task", hidden=True)
@guarded
def slurm_task_command(
    db: DbOption = None,
    lease_seconds: Annotated[float, typer.Option(min=1.0)] = DEFAULT_LEASE_SECONDS,
    heartbeat_seconds: Annotated[float, typer.Option(min=0.1)] = DEFAULT_HEARTBEAT_SECONDS,
    checkpoint_minutes: Annotated[float | None, typer.Option(min=0.0)] = None,
    requeue: Annotated[bool, typer.Option("--requeue")] = False,
    threads: Annotated[int, typer.Option(min=1)] = 1,
    workers_per_task: Annotated[int | None, typer.Option(min=1)] = None,
) -> None:
    """Internal: the body of one Slurm array task (what the scripts of `fa launch slurm` exec)."""
    raise typer.Exit(run_task(launch_url(db), lease_seconds=lease_seconds, heartbeat_seconds=heartbeat_seconds,
                              checkpoint_minutes=checkpoint_minutes, requeue=requeue, threads=threads,
                              workers=workers_per_task))


def main() -> None:
    """Console entry point."""
    try:
        app()
    except KeyboardInterrupt:
        sys.exit(130)


if __name__ == "__main__":
    main()

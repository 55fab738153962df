"""``fa launch slurm``: the queue's workers as a Slurm job array, written as a plain sbatch script.

fa writes one sbatch script per launch (``slurm/fa-<tag>-<time>.sbatch``, readable and
resubmittable by hand) and submits it with ``sbatch --parsable``. It needs
nothing but ``sbatch``, ``squeue``, ``scontrol`` and ``scancel``: not slurmdbd
(``sacct``), which many clusters' users and this project's test cluster lack, and
which submitit reads job states through.

Each array task runs one process, :func:`run_task` (``python -m fa_cli.cli slurm-task``), in
the batch step itself (the script ``exec``s it): fa's worker pool
(:func:`fa_cli.workers.pool.run_workers`) with ``--workers-per-task`` worker processes of
``--cpus-per-worker`` threads each (under ``--exclusive``, by default as many as the task's CPUs
hold). A signal sent to the batch step reaches the pool, which passes one stop to every worker;
one Slurm sends to every process of the task reaches each worker once (a worker takes a repeat
within a second for the same stop). The contract with Slurm:

- ``--signal=B:USR2@S``: S seconds before the time limit Slurm sends SIGUSR2. Each
  worker checkpoints at its last whole rollout, releases the job (``queued`` again,
  the attempt not counted), and with ``--requeue`` the task puts itself back in
  the queue (``scontrol requeue``) while jobs remain, like submitit does.
- SIGTERM (preemption, ``fa launch cancel``): the same checkpoint and release,
  then exit; on preemption Slurm itself requeues a requeueable task.
- A second signal exits at once; so does SIGKILL (Slurm's end of a grace time).
  The job's lease then expires and any task resumes it from its last checkpoint.
- ``--open-mode=append``: a requeued task appends to its log instead of truncating it.

A task exits when nothing is claimable and no running job looks abandoned (no
heartbeat for :data:`STALE_HEARTBEATS` heartbeat intervals); while one does, its workers wait for
that job's lease to expire and take it over. So the tail of a curriculum does not hold N idle
allocations, and a task killed outright still has its job resumed by a live one.
"""

from __future__ import annotations

import hashlib
import ipaddress
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from sqlalchemy import select

from fa_cli.db.engine import open_store, resolve_url
from fa_cli.db.models import Job
from fa_cli.errors import LaunchError
from fa_cli.holders import parse_holder
from fa_cli.host import slurm_environment
from fa_cli.queue import queue_counts, waiting_reason
from fa_cli.states import JobStatus
from fa_cli.untrusted import mask_password
from fa_cli.workers.loop import WorkOptions
from fa_cli.workers.pool import run_workers
from fa_cli.workers.slurm_script import (  # noqa: F401  (the script's names, re-exported for fa launch's callers)
    SIGNAL_NAME,
    SlurmOptions,
    parse_slurm_time,
    render_script,
    task_workers,
)

STALE_HEARTBEATS = 3  # heartbeats missed before a running job's holder looks dead (an eval pause: a harmless wait)
MAX_ARRAY_TASKS = 100_000  # far above a curriculum's jobs; Slurm's MaxArraySize is usually lower


# --- where the database can be reached from ---------------------------------------------


def launch_url(db: str | None) -> str:
    """The database URL every task opens: a SQLite path made absolute (tasks may start elsewhere)."""
    url = resolve_url(db)
    if url.startswith("sqlite:///"):
        path = Path(url.removeprefix("sqlite:///")).expanduser().resolve()
        return f"sqlite:///{path}"
    return url


def db_tag(url: str) -> str:
    """A short name for the database, the same from any machine: launches against it are named ``fa-<tag>``."""
    from sqlalchemy.engine import make_url

    try:
        shown = make_url(url).render_as_string(hide_password=True)
    except Exception:
        shown = url
    return hashlib.sha256(shown.encode()).hexdigest()[:8]


def _loopback(host: str | None) -> str | None:
    """How a database host is this machine as each node sees it (a socket, a loopback address, or a
    name that resolves to one here: 127.x, ::1), or None. A name that does not resolve here is not."""
    if not host:
        return "a local socket"
    if host in ("localhost", "::1") or host.startswith("127."):
        return host
    try:
        found = socket.getaddrinfo(host.strip("[]"), None)
    except (OSError, UnicodeError):
        return None
    for info in found:
        address = str(info[4][0]).split("%")[0]
        if ipaddress.ip_address(address).is_loopback:
            return f"{host} (it resolves to {address} here)"
    return None


def check_reachable(url: str, nodes: int | None) -> None:
    """Refuse a database that the nodes of a launch cannot share.

    :param nodes: how many nodes the tasks may run on (None: unknown, treated as many)
    """
    from sqlalchemy.engine import make_url

    if nodes == 1:
        return
    spread = "more than one node" if nodes else "an unknown number of nodes"
    if url.startswith("sqlite"):
        raise LaunchError(
            f"SQLite cannot be shared by tasks on {spread} (a SQLite file on NFS corrupts under concurrent writers): "
            "use PostgreSQL (--db postgresql+psycopg://USER@SERVER/DB, see README \"Running on a cluster\"), "
            "or keep every task on one node (--nodelist NODE)"
        )
    host = _loopback(make_url(url).host)
    if host is not None:
        raise LaunchError(
            f"the database host {host} is this machine as each node sees it, so tasks on {spread} "
            "cannot reach it: name the server by a hostname the nodes resolve, or keep every task on one node (--nodelist NODE)"
        )


# --- asking Slurm ------------------------------------------------------------------------


def _slurm(*args: str, check: bool = True, timeout: float = 60,
           env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    if shutil.which(args[0]) is None:
        raise LaunchError(f"`{args[0]}` is not on PATH: run fa launch on a Slurm login node (or install Slurm's client commands)")
    try:
        done = subprocess.run(list(args), capture_output=True, text=True, timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        raise LaunchError(f"`{' '.join(args)}` did not answer in {timeout:.0f}s: is slurmctld up?") from None
    if check and done.returncode != 0:
        message = " ".join((done.stderr or done.stdout).split()) or f"exit status {done.returncode}"
        raise LaunchError(f"`{' '.join(args)}` failed: {message}")
    return done


def _partition_nodes(partition: str | None) -> int | None:
    """Nodes in the partition (the default one when None), from ``scontrol show partition``."""
    try:
        out = _slurm("scontrol", "show", "partition", "--oneliner", *([partition] if partition else [])).stdout
    except LaunchError:
        if partition is not None:
            raise
        return None
    for line in out.splitlines():
        fields = dict(f.split("=", 1) for f in line.split() if "=" in f)
        if partition is None and fields.get("Default") != "YES":
            continue
        total = fields.get("TotalNodes")
        return int(total) if total and total.isdigit() else None
    return None


def _hostnames(nodelist: str) -> list[str]:
    try:
        out = _slurm("scontrol", "show", "hostnames", nodelist).stdout.split()
    except LaunchError:
        out = [n for n in nodelist.split(",") if n]
    return out


def launch_nodes(options: SlurmOptions) -> int | None:
    """How many nodes the tasks of this launch may land on (None: Slurm did not say)."""
    if options.workers == 1:
        return 1
    if options.nodelist:
        return len(set(_hostnames(options.nodelist)))
    return _partition_nodes(options.partition)


@dataclass(frozen=True)
class Launch:
    """A written (and, unless a dry run, submitted) launch."""

    script: Path
    text: str
    name: str
    nodes: int | None
    open_jobs: int | None  # None: a dry run, which reads no database
    job_id: str | None = None
    submitted_at: float | None = None


def launch_slurm(db: str | None, options: SlurmOptions, *, directory: Path = Path("slurm"), dry_run: bool = False) -> Launch:
    """Check, write and submit one launch.

    :raises LaunchError: a database the nodes cannot share, a time limit shorter than the
        signal's lead, nothing to run, or sbatch's refusal (its own message)
    """
    from sqlalchemy.engine import make_url

    if not 1 <= options.workers <= MAX_ARRAY_TASKS:
        raise LaunchError(f"--workers {options.workers}: between 1 and {MAX_ARRAY_TASKS}")
    if options.time is not None:
        limit = parse_slurm_time(options.time)
        if limit <= options.signal_seconds:
            raise LaunchError(
                f"--time {options.time} ({limit}s) leaves no time to train before the {options.signal_seconds}s "
                "warning signal: ask for more time or a smaller --signal-seconds"
            )
    if options.heartbeat_seconds >= options.lease_seconds:
        raise LaunchError(f"--heartbeat-seconds ({options.heartbeat_seconds:g}) must be shorter than --lease-seconds "
                          f"({options.lease_seconds:g})")
    url = launch_url(db)
    nodes = launch_nodes(options)
    check_reachable(url, nodes)
    name = f"fa-{db_tag(url)}"
    directory = directory.expanduser().resolve()
    secret = make_url(url).password is not None if not url.startswith("sqlite") else False
    text = render_script(options, url, directory=directory, python=sys.executable, name=name, secret_url=secret)
    open_jobs = None if dry_run else _open_jobs(url)  # a dry run reads no database: preview before planning
    stamp = time.strftime("%Y%m%d-%H%M%S")
    script = directory / f"{name}-{stamp}.sbatch"
    if dry_run:
        return Launch(script, text, name, nodes, open_jobs)
    (directory / "logs").mkdir(parents=True, exist_ok=True)
    script.write_text(text)
    submitted_at = time.time()
    try:
        # sbatch hands its environment to the tasks (--export=ALL): FA_DB travels there, password included.
        out = _slurm("sbatch", "--parsable", str(script), env={**os.environ, "FA_DB": url}).stdout.strip()
    except LaunchError:
        script.unlink(missing_ok=True)  # nothing was submitted: leave no script that looks like a launch
        raise
    job_id = out.split(";")[0]
    return Launch(script, text, name, nodes, open_jobs, job_id=job_id, submitted_at=submitted_at)


def _open_jobs(url: str) -> int:
    """Queued and running jobs; refuses an empty queue."""
    store = open_store(url)  # creates or upgrades the schema here, once, not in 64 tasks at the same moment
    try:
        counts = queue_counts(store)
    finally:
        store.dispose()
    open_jobs = counts.get("queued", 0) + counts.get("running", 0)
    if open_jobs == 0:
        raise LaunchError(f"nothing to run in {mask_password(url)}: "
                          "`fa plan SPEC` adds jobs, `fa retry --failed` queues failed ones again (nothing submitted)")
    return open_jobs


# --- cancel -------------------------------------------------------------------------------


CANCEL_MARK = "fa-launch-cancel"  # the Comment `fa launch cancel` gives the tasks it stops


@dataclass(frozen=True)
class CancelResult:
    array_jobs: list[str]
    pending: int
    running: int


def launched_tasks(url: str, job: str | None = None) -> list[tuple[str, str, str, str]]:
    """(array job id, task id, state, node) of this database's launches still in Slurm's queue."""
    name = f"fa-{db_tag(url)}"
    args = ["squeue", "-h", "--array", "-o", "%F|%K|%T|%N|%j"]
    args += ["-j", job] if job else ["-n", name]
    rows = []
    for line in _slurm(*args).stdout.splitlines():
        parts = line.strip().split("|")
        if len(parts) == 5 and (job or parts[4] == name):
            rows.append((parts[0], parts[1], parts[2], parts[3]))
    return rows


def cancel_launch(db: str | None, *, job: str | None = None, now: bool = False) -> CancelResult:
    """End the tasks of this database's launches (or of Slurm job ``job``) cleanly.

    Pending tasks are removed; running ones get SIGTERM in their batch step, so each
    checkpoints and releases its job, and exits without requeueing itself. With ``now``
    Slurm ends them outright (``scancel``: SIGTERM, then SIGKILL after KillWait).
    """
    url = launch_url(db)
    tasks = launched_tasks(url, job)
    arrays = sorted({a for a, _, _, _ in tasks}, key=lambda a: int(a) if a.isdigit() else 0)
    pending = sum(1 for _, _, s, _ in tasks if s in ("PENDING", "REQUEUED", "REQUEUE_HOLD", "SUSPENDED"))
    running = sum(1 for _, _, s, _ in tasks if s in ("RUNNING", "CONFIGURING", "COMPLETING"))
    if arrays:
        if now:
            scancel(*arrays)
        else:
            scancel("--state=PENDING", *arrays)
            _slurm("scancel", "--state=SUSPENDED", *arrays, check=False)
            if running:
                # Marked first: a task that then stops on SIGTERM ends itself as CANCELLED (a preempted one,
                # unmarked, leaves Slurm to requeue it), so Slurm's record says what happened, not COMPLETED.
                for array in arrays:
                    _slurm("scontrol", "update", f"JobId={array}", f"Comment={CANCEL_MARK}", check=False)
                scancel("--batch", "--signal=TERM", "--state=RUNNING", *arrays)
    return CancelResult(arrays, pending, running)


def scancel(*args: str) -> None:
    """``scancel ARGS``, where a job that has left Slurm's queue is already what was asked.

    Between squeue and scancel a task can end and its array job leave the queue:
    scancel then says "Invalid job id specified" for it (and still acts on the others).
    """
    done = _slurm("scancel", *args, check=False)
    message = " ".join((done.stderr or done.stdout).split())
    if done.returncode != 0 and "Invalid job id specified" not in message:
        raise LaunchError(f"`scancel {' '.join(args)}` failed: {message or f'exit status {done.returncode}'}")


# --- fa launch status ---------------------------------------------------------------------


@dataclass(frozen=True)
class TaskRow:
    """One Slurm task of this database's launches, and the fa jobs its workers hold."""

    task: str  # 5001_7, as squeue and fa status name it
    state: str  # squeue's
    node: str
    jobs: tuple[int, ...]


def launch_status(db: str | None) -> tuple[list[TaskRow], list[tuple[int, str]]]:
    """This database's Slurm tasks with their squeue states and held jobs; and the running jobs held by
    a Slurm task that has left Slurm's queue (job id, task): their leases expire, or fa reclaims them."""
    url = launch_url(db)
    tasks = launched_tasks(url)
    store = open_store(url, create=False)
    try:
        with store.read() as conn:
            held = conn.execute(select(Job.id, Job.lease_owner).where(Job.status == JobStatus.RUNNING)
                                .order_by(Job.id)).all()
    finally:
        store.dispose()
    by_task: dict[str, list[int]] = {}
    for job_id, owner in held:
        holder = parse_holder(owner)
        if holder is not None and holder.slurm_id is not None:
            by_task.setdefault(holder.slurm_id, []).append(job_id)
    rows = [TaskRow(f"{a}_{k}", state, node or "-", tuple(by_task.pop(f"{a}_{k}", ())))
            for a, k, state, node in tasks]
    gone = [(job_id, task) for task, ids in by_task.items() for job_id in ids]
    return rows, sorted(gone)


# --- one array task -----------------------------------------------------------------------


def _say(line: str) -> None:
    print(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {line}", flush=True)


def _requeue_self() -> None:
    # By array job and task: one task's own SLURM_JOB_ID is the array's id, which would requeue every task.
    env = os.environ
    if env.get("SLURM_ARRAY_JOB_ID") and env.get("SLURM_ARRAY_TASK_ID"):
        task = f"{env['SLURM_ARRAY_JOB_ID']}_{env['SLURM_ARRAY_TASK_ID']}"
    else:
        task = env.get("SLURM_JOB_ID", "")
    if not task:
        return
    # Said before the call: a successful requeue ends this batch step at once, often before a line after it is written.
    _say(f"requeueing Slurm job {task} (this array task): it starts again when Slurm schedules it")
    done = subprocess.run(["scontrol", "requeue", task], capture_output=True, text=True, timeout=60)
    if done.returncode != 0:
        _say(f"could not requeue Slurm job {task}: {' '.join((done.stderr or done.stdout).split())}")


def run_task(url: str, *, lease_seconds: float, heartbeat_seconds: float, checkpoint_minutes: float | None,
             requeue: bool, threads: int = 1, workers: int | None = 1) -> int:
    """Body of one array task: fa's worker pool (:func:`fa_cli.workers.pool.run_workers`), ``workers``
    processes of ``threads`` threads (None: as many as the task's CPUs hold), until nothing is left here.

    The pool turns the first SIGUSR2 or SIGTERM into a checkpoint and release in every worker; after
    SIGUSR2 (the time limit), with ``requeue``, the task then requeues itself while jobs remain.
    """
    slurm = slurm_environment() or {}
    task = f"{slurm.get('array_job_id')}_{slurm.get('array_task_id')}" if slurm.get("array_job_id") else slurm.get("job_id")
    count = workers if workers is not None else task_workers(dict(os.environ), threads)
    _say(f"fa task {os.getpid()} (Slurm {task}, restart {slurm.get('restart_count', 0)}) on "
         f"{slurm.get('node', socket.gethostname())}: {count} worker(s) of {threads} thread(s)")
    stale = STALE_HEARTBEATS * heartbeat_seconds
    os.environ["OMP_NUM_THREADS"] = os.environ["MKL_NUM_THREADS"] = str(threads)  # the workers inherit them
    options = WorkOptions(
        db_url=url, exit_when_empty=True, lease_seconds=lease_seconds, heartbeat_seconds=heartbeat_seconds,
        checkpoint_seconds=None if checkpoint_minutes is None else checkpoint_minutes * 60.0,
        wait_for_leases=False, wait_for_abandoned=stale, threads=threads,  # wait only for abandoned jobs
    )
    received: list[int] = []
    status = run_workers(options, count, received=received)
    if not received:
        return status
    _say(f"stopped by {', '.join(dict.fromkeys(signal.Signals(s).name for s in received))}")
    if requeue and signal.SIGUSR2 in received and _jobs_remain(url, stale):
        signal.signal(signal.SIGTERM, lambda *_: os._exit(0))  # requeueing ends this process: that is expected
        _requeue_self()
    elif signal.SIGTERM in received and task and _marked_cancelled(task):
        signal.signal(signal.SIGTERM, lambda *_: os._exit(0))  # the scancel ends this process: that is expected
        _say(f"stopped by `fa launch cancel`: ending Slurm job {task} as CANCELLED")
        subprocess.run(["scancel", task], capture_output=True, text=True, timeout=60)
    return status


def _marked_cancelled(task: str) -> bool:
    """Whether `fa launch cancel` marked this task (its Comment) before it sent SIGTERM."""
    try:
        shown = subprocess.run(["scontrol", "show", "job", "-o", task], capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return f"Comment={CANCEL_MARK}" in shown.stdout.split()


def _jobs_remain(url: str, stale_seconds: float) -> bool:
    store = open_store(url, create=False)
    try:
        return waiting_reason(store, stale_seconds) is not None
    finally:
        store.dispose()

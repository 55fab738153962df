"""``fa launch slurm``: the queue's workers as a Slurm job array, written as a plain sbatch script.

fa writes one sbatch script per launch (``slurm/fa-<tag>-<time>.sbatch``, readable and
resubmittable by hand) and submits it with ``sbatch --parsable``. It needs
nothing but ``sbatch``, ``squeue``, ``scontrol`` and ``scancel``: not slurmdbd
(``sacct``), which many clusters' users and this project's test cluster lack, and
which submitit reads job states through.

Each array task runs ONE worker process, :func:`run_task` (``python -m
fa_cli.workers.slurm task``), in the batch step itself (the script ``exec``s it), so a
signal sent to the batch step reaches exactly the process that holds the lease,
once. The contract with Slurm:

- ``--signal=B:USR2@S``: S seconds before the time limit Slurm sends SIGUSR2. The
  worker checkpoints at its last whole rollout, releases the job (``queued`` again,
  the attempt not counted), and with ``--requeue`` puts this array task back in
  the queue (``scontrol requeue``) while jobs remain, like submitit does.
- SIGTERM (preemption, ``fa launch cancel``): the same checkpoint and release,
  then exit; on preemption Slurm itself requeues a requeueable task.
- A second signal exits at once; so does SIGKILL (Slurm's end of a grace time).
  The job's lease then expires and any task resumes it from its last checkpoint.
- ``--open-mode=append``: a requeued task appends to its log instead of truncating it.

A task exits when nothing is claimable and no running job looks abandoned (no
heartbeat for :data:`STALE_HEARTBEATS` heartbeat intervals); while one does, it waits for that job's lease to
expire and takes it over. So the tail of a curriculum does not hold N idle
allocations, and a task killed outright still has its job resumed by a live one.
"""

from __future__ import annotations

import dataclasses
import hashlib
import multiprocessing as mp
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fa_cli.config import (
    DEFAULT_HEARTBEAT_SECONDS,
    DEFAULT_LEASE_SECONDS,
    DEFAULT_SIGNAL_SECONDS,
)
from fa_cli.db.engine import open_store, resolve_url
from fa_cli.db.models import Job, db_epoch
from fa_cli.errors import LaunchError
from fa_cli.host import slurm_environment, worker_owner
from fa_cli.queue import queue_counts
from fa_cli.untrusted import mask_password
from fa_cli.workers import loop
from fa_cli.workers.loop import WorkOptions

SIGNAL_NAME = "USR2"  # submitit's convention for "the time limit is near"
STALE_HEARTBEATS = 3  # heartbeats missed before a running job's holder looks dead (an eval pause: a harmless wait)
IDLE_POLL_SECONDS = 5.0
MAX_ARRAY_TASKS = 100_000  # far above a curriculum's jobs; Slurm's MaxArraySize is usually lower


@dataclass(frozen=True)
class SlurmOptions:
    """What ``fa launch slurm`` asks Slurm for."""

    workers: int
    cpus_per_worker: int = 1
    partition: str | None = None
    time: str | None = None
    mem: str | None = None
    account: str | None = None
    qos: str | None = None
    max_parallel: int | None = None
    nodelist: str | None = None
    requeue: bool = True
    signal_seconds: int = DEFAULT_SIGNAL_SECONDS
    lease_seconds: float = DEFAULT_LEASE_SECONDS
    heartbeat_seconds: float = DEFAULT_HEARTBEAT_SECONDS
    checkpoint_minutes: float | None = None
    extra: tuple[str, ...] = field(default_factory=tuple)  # further "#SBATCH" options, verbatim


# --- Slurm's time format -----------------------------------------------------------------


def parse_slurm_time(value: str) -> int:
    """Seconds in a Slurm time limit: ``MM``, ``MM:SS``, ``HH:MM:SS``, ``D-HH``, ``D-HH:MM``, ``D-HH:MM:SS``."""
    text = value.strip()
    days = 0
    match = re.fullmatch(r"(\d+)-(.+)", text)
    if match:
        days, text = int(match.group(1)), match.group(2)
        parts = [int(p) for p in text.split(":")] if re.fullmatch(r"\d+(:\d+){0,2}", text) else None
        if parts is None:
            raise LaunchError(f"--time {value!r} is not a Slurm time (HH:MM:SS, D-HH:MM:SS, MM, ...)")
        hours, minutes, seconds = (parts + [0, 0])[:3]
    else:
        if not re.fullmatch(r"\d+(:\d+){0,2}", text):
            raise LaunchError(f"--time {value!r} is not a Slurm time (HH:MM:SS, D-HH:MM:SS, MM, ...)")
        parts = [int(p) for p in text.split(":")]
        if len(parts) == 1:
            hours, minutes, seconds = 0, parts[0], 0
        elif len(parts) == 2:
            hours, minutes, seconds = 0, parts[0], parts[1]
        else:
            hours, minutes, seconds = parts
    return ((days * 24 + hours) * 60 + minutes) * 60 + seconds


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


def _is_local_host(host: str | None) -> bool:
    if not host:
        return True  # a Unix socket on this machine
    return host in ("localhost", "::1") or host.startswith("127.")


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
    host = make_url(url).host
    if _is_local_host(host):
        raise LaunchError(
            f"the database host {host or '(local socket)'} is this machine as each node sees it, so tasks on {spread} "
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


# --- the script ---------------------------------------------------------------------------


# What a value on an ``#SBATCH`` line may hold: Slurm's own option syntax (names, sizes, times,
# node lists, paths), nothing that ends the line or that sbatch's option parser reads as quoting.
_SBATCH_VALUE = re.compile(r"[A-Za-z0-9_.,:/@%=+\-\[\]]+")


def _sbatch_line(option: str, value: Any, *, given_as: str | None = None) -> str:
    text = str(value)
    if not _SBATCH_VALUE.fullmatch(text):
        raise LaunchError(f"{given_as or '--' + option} {_cut(text)!r} is not a Slurm value: use letters, digits and . , : / @ % = + - [ ] "
                          "only (no spaces, quotes, newlines or shell characters; nothing written)")
    return f"#SBATCH --{option}={text}"


def _cut(text: str, limit: int = 80) -> str:
    return text if len(text) <= limit else text[:limit] + "..."


def render_script(options: SlurmOptions, url: str, *, directory: Path, python: str, name: str, secret_url: bool) -> str:
    """The sbatch script of one launch: ``#SBATCH`` options, then one worker per array task."""
    logs = directory / "logs"
    last = options.workers - 1
    array = f"0-{last}" + (f"%{options.max_parallel}" if options.max_parallel else "")
    lines = [
        "#!/bin/bash",
        f"# Written by `fa launch slurm` on {time.strftime('%Y-%m-%d %H:%M:%S %Z')} from {socket.gethostname()}.",
        f"# {options.workers} array task(s), one fa worker each, draining the job queue in $FA_DB.",
        f"# SIG{SIGNAL_NAME} {options.signal_seconds}s before the time limit, or SIGTERM (preemption, `fa launch cancel`):",
        "# the worker checkpoints its job at the last whole rollout and gives it back to the queue;"
        + (" on SIGUSR2 it" if options.requeue else ""),
        "# then requeues this task while jobs remain (scontrol requeue)." if options.requeue else "# (no requeue: --no-requeue).",
        "# Resubmit by hand with: FA_DB=... sbatch THIS_FILE",
        _sbatch_line("job-name", name),
        _sbatch_line("array", array),
        _sbatch_line("ntasks", 1),
        _sbatch_line("cpus-per-task", options.cpus_per_worker),
    ]
    for option, value in (("partition", options.partition), ("time", options.time), ("mem", options.mem),
                          ("account", options.account), ("qos", options.qos), ("nodelist", options.nodelist)):
        if value:
            lines.append(_sbatch_line(option, value))
    lines += [
        _sbatch_line("signal", f"B:{SIGNAL_NAME}@{options.signal_seconds}"),
        "#SBATCH --requeue" if options.requeue else "#SBATCH --no-requeue",
        _sbatch_line("open-mode", "append"),
        _sbatch_line("output", logs / "fa-%A_%a.out", given_as="--dir"),
        *(_extra_line(extra) for extra in options.extra),
        "",
        "set -u",
    ]
    if secret_url:
        lines.append('# FA_DB comes from the submitting environment: the URL has a password, which is not written here.')
        lines.append(': "${FA_DB:?set FA_DB to the database URL}"')
    else:
        # The URL is quoted for the shell and reaches FA_DB through a variable: a default word in
        # ${FA_DB:-...} would itself be expanded, and run any $(...) in a path.
        lines.append(f"FA_DB_WRITTEN={shlex.quote(url)}")
        lines.append('export FA_DB="${FA_DB:-$FA_DB_WRITTEN}"')
    lines += [
        f'export FA_SLURM_LOG={shlex.quote(str(logs))}"/fa-${{SLURM_ARRAY_JOB_ID}}_${{SLURM_ARRAY_TASK_ID}}.out"',
        "export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1  # fa trains on one thread per worker",
        "exec " + " ".join(shlex.quote(p) for p in _task_command(options, python)),
        "",
    ]
    return "\n".join(lines)


def _extra_line(extra: str) -> str:
    """A further ``#SBATCH`` option given verbatim: one line, so nothing after it becomes a script line."""
    if any(ord(c) < 32 or ord(c) == 127 for c in extra):
        raise LaunchError(f"#SBATCH option {_cut(extra)!r} holds a newline or control character: one option per line "
                          "(nothing written)")
    return f"#SBATCH {extra}"


def _task_command(options: SlurmOptions, python: str) -> list[str]:
    command = [python, "-m", "fa_cli.cli", "slurm-task", "--lease-seconds", f"{options.lease_seconds:g}",
               "--heartbeat-seconds", f"{options.heartbeat_seconds:g}"]
    if options.checkpoint_minutes is not None:
        command += ["--checkpoint-minutes", f"{options.checkpoint_minutes:g}"]
    if options.requeue:
        command.append("--requeue")
    return command


@dataclass(frozen=True)
class Launch:
    """A written (and, unless a dry run, submitted) launch."""

    script: Path
    text: str
    name: str
    nodes: int | None
    open_jobs: int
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
    store = open_store(url)  # creates or upgrades the schema here, once, not in 64 tasks at the same moment
    try:
        counts = queue_counts(store)
    finally:
        store.dispose()
    open_jobs = counts.get("queued", 0) + counts.get("running", 0)
    if open_jobs == 0:
        raise LaunchError(f"nothing to run in {mask_password(url)}: "
                          "`fa plan SPEC` adds jobs, `fa retry --failed` queues failed ones again (nothing submitted)")
    name = f"fa-{db_tag(url)}"
    directory = directory.expanduser().resolve()
    secret = make_url(url).password is not None if not url.startswith("sqlite") else False
    text = render_script(options, url, directory=directory, python=sys.executable, name=name, secret_url=secret)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    script = directory / f"{name}-{stamp}.sbatch"
    if dry_run:
        return Launch(script, text, name, nodes, open_jobs)
    (directory / "logs").mkdir(parents=True, exist_ok=True)
    script.write_text(text)
    submitted_at = time.time()
    # sbatch hands its environment to the tasks (--export=ALL): FA_DB travels there, password included.
    out = _slurm("sbatch", "--parsable", str(script), env={**os.environ, "FA_DB": url}).stdout.strip()
    job_id = out.split(";")[0]
    return Launch(script, text, name, nodes, open_jobs, job_id=job_id, submitted_at=submitted_at)


# --- cancel -------------------------------------------------------------------------------


@dataclass(frozen=True)
class CancelResult:
    array_jobs: list[str]
    pending: int
    running: int


def launched_tasks(url: str, job: str | None = None) -> list[tuple[str, str, str]]:
    """(array job id, task id, state) of this database's launches still in Slurm's queue."""
    name = f"fa-{db_tag(url)}"
    args = ["squeue", "-h", "--array", "-o", "%F|%K|%T|%j"]
    args += ["-j", job] if job else ["-n", name]
    rows = []
    for line in _slurm(*args).stdout.splitlines():
        parts = line.strip().split("|")
        if len(parts) == 4 and (job or parts[3] == name):
            rows.append((parts[0], parts[1], parts[2]))
    return rows


def cancel_launch(db: str | None, *, job: str | None = None, now: bool = False) -> CancelResult:
    """End the tasks of this database's launches (or of Slurm job ``job``) cleanly.

    Pending tasks are removed; running ones get SIGTERM in their batch step, so each
    checkpoints and releases its job, and exits without requeueing itself. With ``now``
    Slurm ends them outright (``scancel``: SIGTERM, then SIGKILL after KillWait).
    """
    url = launch_url(db)
    tasks = launched_tasks(url, job)
    arrays = sorted({a for a, _, _ in tasks}, key=lambda a: int(a) if a.isdigit() else 0)
    pending = sum(1 for _, _, s in tasks if s in ("PENDING", "REQUEUED", "REQUEUE_HOLD", "SUSPENDED"))
    running = sum(1 for _, _, s in tasks if s in ("RUNNING", "CONFIGURING", "COMPLETING"))
    if arrays:
        if now:
            scancel(*arrays)
        else:
            scancel("--state=PENDING", *arrays)
            _slurm("scancel", "--state=SUSPENDED", *arrays, check=False)
            if running:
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


# --- the owner string and provenance of a worker under Slurm ------------------------------


# --- one array task -----------------------------------------------------------------------


class _LinePrinter:
    """The worker's events as timestamped lines in the Slurm log (stdout is a file)."""

    def put(self, event: dict[str, Any]) -> None:
        kind = event["kind"]
        if kind == "claimed":
            resumed = f", resuming from step {event['resume']}" if event["resume"] else ""
            line = f"job {event['job']} ({event['label']}) attempt {event['attempt']}{resumed}"
        elif kind == "finished":
            line = f"job {event['job']} {event['outcome']}" + (f": {event['error']}" if event.get("error") else "")
        elif kind == "notice":
            line = f"job {event['job']}: {event['message']}"
        elif kind == "waiting":  # fa work's wait for held leases; run_task decides about waiting itself
            return
        elif event.get("message"):  # e.g. a database fault being retried, or why the worker stopped
            line = f"{kind}: {event['message']}"
        else:
            return
        _say(line)


def _say(line: str) -> None:
    print(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {line}", flush=True)


def _waiting_reason(url: str, heartbeat_seconds: float) -> str | None:
    """Why a task with nothing to claim should stay: a queued job, or a running one whose holder looks dead."""
    from sqlalchemy import func, select

    store = open_store(url, create=False)
    try:
        with store.read() as conn:
            now = conn.execute(select(db_epoch())).scalar_one()
            queued = conn.execute(select(func.count()).where(Job.status == "queued")).scalar_one()
            stale = conn.execute(
                select(func.min(Job.lease_expires_at)).where(
                    Job.status == "running",
                    Job.heartbeat_at < now - STALE_HEARTBEATS * heartbeat_seconds,
                )
            ).scalar_one()
    finally:
        store.dispose()
    if queued:
        return f"{queued} job(s) queued"
    if stale is not None:
        return f"a running job's worker stopped sending heartbeats; its lease expires in {max(0.0, stale - now):.0f}s"
    return None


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
             requeue: bool) -> int:
    """Body of one array task: fa's worker loop in this very process, until nothing is left to do here."""
    slurm = slurm_environment() or {}
    task = f"{slurm.get('array_job_id')}_{slurm.get('array_task_id')}" if slurm.get("array_job_id") else slurm.get("job_id")
    _say(f"fa worker {worker_owner()} (Slurm {task}, restart {slurm.get('restart_count', 0)}) on "
         f"{slurm.get('node', socket.gethostname())}")
    settings: dict[str, Any] = {
        "db_url": url, "max_jobs": None, "exit_when_empty": True, "lease_seconds": lease_seconds,
        "heartbeat_seconds": heartbeat_seconds,
        "checkpoint_seconds": None if checkpoint_minutes is None else checkpoint_minutes * 60.0,
    }
    if "wait_for_leases" in {f.name for f in dataclasses.fields(WorkOptions)}:
        settings["wait_for_leases"] = False  # not for every held job: only for abandoned ones (_waiting_reason)
    options = WorkOptions(**settings)
    claims = mp.Value("i", 0)  # the worker loop's claim counter (for --max-jobs, unused here)
    events = _LinePrinter()
    while True:
        loop.worker_main(0, options, events, claims)  # returns when nothing is claimable, or after a signal
        if loop.received_signals:
            break
        reason = _waiting_reason(url, heartbeat_seconds)
        if reason is None:
            _say("nothing left to claim: exiting")
            return 0
        _say(f"nothing to claim yet ({reason}): waiting")
        deadline = time.monotonic() + IDLE_POLL_SECONDS
        while time.monotonic() < deadline and not loop.received_signals:
            time.sleep(0.2)
        if loop.received_signals:
            break
    names = ", ".join(signal.Signals(s).name for s in loop.received_signals)
    _say(f"stopped by {names}")
    if requeue and signal.SIGUSR2 in loop.received_signals and _waiting_reason(url, heartbeat_seconds) is not None:
        signal.signal(signal.SIGTERM, lambda *_: os._exit(0))  # requeueing ends this process: that is expected
        _requeue_self()
    return 0

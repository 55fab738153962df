"""The sbatch script of ``fa launch slurm``: what it asks Slurm for, and the lines it runs.

Every value that enters the script is validated (``#SBATCH`` values: Slurm's own option syntax
only) or quoted for the shell (``shlex.quote``). The site's setup lines (``--setup``,
``--setup-file``) are shell by intent: they run as written, as in the user's own sbatch script,
but each is one line without control characters, and the whole script must pass ``bash -n``
before anything is written. Options fa sets itself cannot be given again through
``--sbatch-option``.
"""

from __future__ import annotations

import re
import shlex
import shutil
import socket
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fa_cli.config import DEFAULT_HEARTBEAT_SECONDS, DEFAULT_LEASE_SECONDS, DEFAULT_SIGNAL_SECONDS
from fa_cli.errors import LaunchError

SIGNAL_NAME = "USR2"  # submitit's convention for "the time limit is near"

# Options the script sets itself, by sbatch's long and short names: what to give fa instead.
FA_SET_OPTIONS: dict[str, str] = {
    "array": "--workers and --max-parallel", "job-name": "nothing (fa names the tasks fa-<tag>)",
    "output": "--dir", "error": "--dir", "open-mode": "nothing (fa appends)", "signal": "--signal-seconds",
    "requeue": "--requeue/--no-requeue", "no-requeue": "--requeue/--no-requeue",
    "cpus-per-task": "--workers-per-task and --cpus-per-worker", "ntasks": "nothing (one task a worker pool)",
    "time": "--time", "partition": "--partition", "mem": "--mem", "account": "--account", "qos": "--qos",
    "nodelist": "--nodelist", "exclusive": "--exclusive",
    "export": "nothing (FA_DB reaches the tasks through the environment)", "parsable": "nothing",
}
_SHORT = {"a": "array", "J": "job-name", "o": "output", "e": "error", "c": "cpus-per-task", "n": "ntasks",
          "t": "time", "p": "partition", "A": "account", "q": "qos", "w": "nodelist"}


@dataclass(frozen=True)
class SlurmOptions:
    """What ``fa launch slurm`` asks Slurm for.

    :param workers: array tasks
    :param workers_per_task: worker processes in each task (None: as many as the task's CPUs hold,
        for an ``exclusive`` allocation)
    :param cpus_per_worker: CPUs (torch threads) of each worker
    :param setup: shell lines run before the worker starts (``module load ...``)
    :param extra: further ``#SBATCH`` options (``--constraint=avx2``)
    """

    workers: int
    cpus_per_worker: int = 1
    workers_per_task: int | None = 1
    exclusive: bool = False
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
    setup: tuple[str, ...] = field(default_factory=tuple)
    extra: tuple[str, ...] = field(default_factory=tuple)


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


def _one_line(text: str, what: str) -> str:
    if any((ord(c) < 32 and c != "\t") or ord(c) == 127 for c in text):
        raise LaunchError(f"{what} {_cut(text)!r} holds a newline or control character: one per line "
                          "(nothing written)")
    return text


def check_sbatch_option(option: str) -> str:
    """A ``--sbatch-option``: one sbatch option, not one that fa's script sets itself."""
    _one_line(option, "--sbatch-option")
    text = option.strip()
    if not text.startswith("-"):
        raise LaunchError(f"--sbatch-option {_cut(text)!r} is not an sbatch option: give it as "
                          "'--name=value' (e.g. --sbatch-option=--constraint=avx2)")
    if text.startswith("--"):
        name = re.split(r"[=\s]", text[2:], maxsplit=1)[0]
        # sbatch takes an unambiguous prefix of a long option (--arr is --array): refuse those too.
        taken = [o for o in FA_SET_OPTIONS if o == name or (len(name) >= 2 and o.startswith(name))]
    else:
        taken = [_SHORT[text[1]]] if len(text) > 1 and text[1] in _SHORT else []
    if taken:
        raise LaunchError(f"--sbatch-option {_cut(text)!r}: fa sets --{taken[0]} itself; use "
                          f"{FA_SET_OPTIONS[taken[0]]} (nothing written)")
    return text


def setup_lines(setup: tuple[str, ...], setup_file: Path | None) -> tuple[str, ...]:
    """The site's setup lines: each ``--setup``, then ``--setup-file``'s lines."""
    lines = [_one_line(line, "--setup") for line in setup]
    if setup_file is not None:
        try:
            text = Path(setup_file).expanduser().read_text()
        except (OSError, UnicodeDecodeError) as exc:
            raise LaunchError(f"--setup-file {setup_file}: cannot read it ({exc.__class__.__name__}: "
                              f"{getattr(exc, 'strerror', None) or exc}); nothing written") from None
        lines += [_one_line(line, f"--setup-file {setup_file}: line") for line in text.splitlines()]
    return tuple(lines)


def render_script(options: SlurmOptions, url: str, *, directory: Path, python: str, name: str, secret_url: bool) -> str:
    """The sbatch script of one launch: ``#SBATCH`` options, the site's setup, then the task's workers."""
    lines = _header(options, directory, name)
    if options.setup:
        lines += ["# The site's setup (--setup, --setup-file), run as written:", *options.setup, ""]
    lines.append("set -u")
    if secret_url:
        lines.append('# FA_DB comes from the submitting environment: the URL has a password, which is not written here.')
        lines.append(': "${FA_DB:?set FA_DB to the database URL}"')
    else:
        # The URL is quoted for the shell and reaches FA_DB through a variable: a default word in
        # ${FA_DB:-...} would itself be expanded, and run any $(...) in a path.
        lines.append(f"FA_DB_WRITTEN={shlex.quote(url)}")
        lines.append('export FA_DB="${FA_DB:-$FA_DB_WRITTEN}"')
    threads = options.cpus_per_worker
    quoted_python = shlex.quote(python)
    lines += [
        f'export FA_SLURM_LOG={shlex.quote(str(directory / "logs"))}"/fa-${{SLURM_ARRAY_JOB_ID}}_${{SLURM_ARRAY_TASK_ID}}.out"',
        f"export OMP_NUM_THREADS={threads} MKL_NUM_THREADS={threads}  # each worker's threads (--cpus-per-worker)",
        f"if [ ! -x {quoted_python} ]; then",
        f"  printf 'error: %s (the python of fa) is not on node %s: put the virtualenv on a file system the nodes "
        f"share (or create it there), then launch again\\n' {quoted_python} \"$(hostname)\" >&2",
        "  exit 2",
        "fi",
        "exec " + " ".join(shlex.quote(p) for p in _task_command(options, python)),
        "",
    ]
    text = "\n".join(lines)
    _check_syntax(text)
    return text


def _header(options: SlurmOptions, directory: Path, name: str) -> list[str]:
    """The comment and the ``#SBATCH`` lines."""
    last = options.workers - 1
    array = f"0-{last}" + (f"%{options.max_parallel}" if options.max_parallel else "")
    per_task = options.workers_per_task
    threads = f"of {options.cpus_per_worker} thread(s)"
    each = f"as many fa workers {threads} as its CPUs hold" if per_task is None else f"{per_task} fa worker(s) {threads}"
    lines = [
        "#!/bin/bash",
        f"# Written by `fa launch slurm` on {time.strftime('%Y-%m-%d %H:%M:%S %Z')} from {socket.gethostname()}.",
        f"# {options.workers} array task(s), each {each}, draining the job queue in $FA_DB.",
        f"# SIG{SIGNAL_NAME} {options.signal_seconds}s before the time limit, or SIGTERM (preemption, `fa launch cancel`):",
        "# every worker checkpoints its job at the last whole rollout and gives it back to the queue;"
        + (" on SIGUSR2 the task" if options.requeue else ""),
        "# then requeues itself while jobs remain (scontrol requeue)." if options.requeue else "# (no requeue: --no-requeue).",
        "# Resubmit by hand with: FA_DB=... sbatch THIS_FILE",
        _sbatch_line("job-name", name),
        _sbatch_line("array", array),
        _sbatch_line("ntasks", 1),
    ]
    if per_task is not None:
        lines.append(_sbatch_line("cpus-per-task", per_task * options.cpus_per_worker))
    if options.exclusive:
        lines.append("#SBATCH --exclusive")
    for option, value in (("partition", options.partition), ("time", options.time), ("mem", options.mem),
                          ("account", options.account), ("qos", options.qos), ("nodelist", options.nodelist)):
        if value:
            lines.append(_sbatch_line(option, value))
    return lines + [
        _sbatch_line("signal", f"B:{SIGNAL_NAME}@{options.signal_seconds}"),
        "#SBATCH --requeue" if options.requeue else "#SBATCH --no-requeue",
        _sbatch_line("open-mode", "append"),
        _sbatch_line("output", directory / "logs" / "fa-%A_%a.out", given_as="--dir"),
        *(f"#SBATCH {check_sbatch_option(extra)}" for extra in options.extra),
        "",
    ]


def _check_syntax(text: str) -> None:
    """Refuse a script bash cannot parse (a setup line's broken quoting), before it is written."""
    bash = shutil.which("bash")
    if bash is None:
        return
    done = subprocess.run([bash, "-n"], input=text, capture_output=True, text=True, timeout=30)
    if done.returncode != 0:
        message = " ".join(done.stderr.replace("bash: line", "line").split())
        raise LaunchError(f"the script would not run: bash says {_cut(message, 200)} (check --setup and "
                          "--setup-file; nothing written)")


def _task_command(options: SlurmOptions, python: str) -> list[str]:
    command = [python, "-m", "fa_cli.cli", "slurm-task", "--lease-seconds", f"{options.lease_seconds:g}",
               "--heartbeat-seconds", f"{options.heartbeat_seconds:g}", "--threads", str(options.cpus_per_worker)]
    if options.workers_per_task is not None:
        command += ["--workers-per-task", str(options.workers_per_task)]
    if options.checkpoint_minutes is not None:
        command += ["--checkpoint-minutes", f"{options.checkpoint_minutes:g}"]
    if options.requeue:
        command.append("--requeue")
    return command


def task_workers(env: dict[str, str], threads: int) -> int:
    """How many workers fill this task: its CPUs (SLURM_CPUS_PER_TASK, else SLURM_CPUS_ON_NODE) over ``threads``."""
    for name in ("SLURM_CPUS_PER_TASK", "SLURM_CPUS_ON_NODE"):
        value = env.get(name, "")
        if value.isdigit() and int(value) > 0:
            return max(1, int(value) // threads)
    return 1

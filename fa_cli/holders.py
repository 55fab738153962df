"""Lease holders: who holds a job, and whether fa can prove that holder dead.

A lease holder is named ``host/pid:start`` (``node42/1234:98765 slurm=5001_7`` under
Slurm), where ``start`` is the process's start time in clock ticks since boot
(``/proc/<pid>/stat``), so a PID the kernel has handed to a newer process is never taken
for the holder. Older holders have no ``:start``.

A holder is **dead** when fa can prove it:

- on this host, its PID is gone, or belongs to a process started after the claim
  (another start time);
- under Slurm, its job and array task are no longer RUNNING (or COMPLETING) per
  ``squeue`` (sacct is absent on many clusters and not needed).

Otherwise (another host without Slurm, no ``squeue``, an unreadable answer) it is
presumed alive, and its job waits for the lease to expire as before.
"""

from __future__ import annotations

import os
import re
import shutil
import socket
import subprocess
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

OWNER_PATTERN = re.compile(
    r"^(?P<host>[^/\s]+)/(?P<pid>\d+)(?::(?P<start>\d+))?(?: slurm=(?P<job>\d+)(?:_(?P<task>\d+))?)?"
)
# squeue states of a task that still runs its workers.
_SLURM_ALIVE = ("RUNNING", "COMPLETING", "CONFIGURING", "SUSPENDED", "STOPPED", "RESIZING", "SIGNALING")


@dataclass(frozen=True)
class Holder:
    """A parsed lease holder.

    :param host: host name
    :param pid: process id on that host
    :param start: the process's start time (clock ticks since boot), None for older holders
    :param slurm_job: the Slurm (array) job id, None outside Slurm
    :param array_task: the array task id, None outside an array
    """

    host: str
    pid: int
    start: int | None
    slurm_job: str | None
    array_task: str | None

    @property
    def slurm_id(self) -> str | None:
        """``5001_7`` (or ``5001``) as squeue names the task; None outside Slurm."""
        if self.slurm_job is None:
            return None
        return f"{self.slurm_job}_{self.array_task}" if self.array_task is not None else self.slurm_job


def parse_holder(owner: str | None) -> Holder | None:
    """``node42/1234:98765 slurm=5001_7`` -> a :class:`Holder`; None for anything else."""
    match = OWNER_PATTERN.match(owner or "")
    if match is None:
        return None
    start = match["start"]
    return Holder(match["host"], int(match["pid"]), int(start) if start else None, match["job"], match["task"])


# The kernel's PF_EXITING flag (field 9 of /proc/<pid>/stat): the process is on its way out (after
# kill -9 it can show state R for a second or more on a loaded machine before it becomes a zombie).
_PF_EXITING = 0x4


def process_start(pid: int) -> int | None:
    """A process's start time in clock ticks since boot (field 22 of ``/proc/<pid>/stat``); None if
    it is gone, exiting, or a zombie (killed, its parent not yet reaped it): it runs no more."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    # The command name (field 2) is in parentheses and may hold spaces: count after the last ")".
    fields = stat[stat.rindex(")") + 2 :].split()
    if fields[0] in ("Z", "X") or int(fields[6]) & _PF_EXITING:
        return None
    return int(fields[19])


def holder_name(slurm_suffix: str = "") -> str:
    """This process's lease-holder name; ``slurm_suffix`` is `` slurm=JOB_TASK`` under Slurm."""
    pid = os.getpid()
    start = process_start(pid)
    return f"{socket.gethostname()}/{pid}{'' if start is None else f':{start}'}{slurm_suffix}"


def why_dead(holder: Holder, *, host: str | None = None, slurm_states: dict[str, str] | None = None) -> str | None:
    """Why ``holder`` is provably dead, or None where it may be alive.

    :param holder: the holder to judge
    :param host: this machine's host name (default: ``socket.gethostname()``)
    :param slurm_states: squeue's state per task id (:func:`slurm_states`); None where squeue did not answer
    """
    if holder.host == (host or socket.gethostname()):
        start = process_start(holder.pid)
        if start is None:
            return f"process {holder.pid} on {holder.host} is gone"
        if holder.start is not None and start != holder.start:
            return f"process {holder.pid} on {holder.host} is a newer process (the holder's PID was reused)"
        return None
    if holder.slurm_id is not None and slurm_states is not None:
        state = slurm_states.get(holder.slurm_id)
        if state is None:
            return f"Slurm task {holder.slurm_id} is no longer in squeue"
        if state not in _SLURM_ALIVE:
            return f"Slurm task {holder.slurm_id} is {state}"
    return None


def slurm_states(task_ids: Iterable[str]) -> dict[str, str] | None:
    """squeue's state of each job or array task (``5001_7``); None where squeue is absent or fails.

    Tasks squeue no longer lists are left out: they ended.
    """
    ids = sorted(set(task_ids))
    if not ids or shutil.which("squeue") is None:
        return None
    try:
        done = subprocess.run(["squeue", "-h", "-r", "-o", "%i %T", "-j", ",".join(i.split("_")[0] for i in ids)],
                              capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired):
        return None
    if done.returncode != 0:
        # squeue refuses a job id it no longer knows ("Invalid job id specified"): every task ended.
        return {} if "Invalid job id" in done.stderr else None
    states = {}
    for line in done.stdout.splitlines():
        parts = line.split()
        if len(parts) == 2:
            states[parts[0]] = parts[1]
    return states


def dead_holders(owners: Iterable[str]) -> dict[str, str]:
    """The provably dead holders among ``owners``, each with why (:func:`why_dead`)."""
    parsed = {owner: parse_holder(owner) for owner in set(owners)}
    host = socket.gethostname()
    remote_slurm = [h.slurm_id for h in parsed.values() if h and h.host != host and h.slurm_id]
    states = slurm_states(remote_slurm) if remote_slurm else None
    dead = {}
    for owner, holder in parsed.items():
        reason = why_dead(holder, host=host, slurm_states=states) if holder else None
        if reason:
            dead[owner] = reason
    return dead

"""What produced a result: software versions, the code's commit, the machine.

Recorded with every attempt (``attempts.provenance``) so that a published table
can say what made each number, and flag a condition whose seeds ran on
different software. Reads package metadata only: no library is imported.
"""

from __future__ import annotations

import functools
import os
import platform
import socket
import subprocess
from importlib import metadata
from pathlib import Path
from typing import Any

from fa_cli.holders import holder_name, parse_holder


# The packages whose versions can change a result (the distribution names).
PACKAGES = ("fa-cli", "torch", "stable-baselines3", "gymnasium", "pybullet", "pybullet_envs_gymnasium", "numpy")
# Versions that must agree across the seeds of one condition for it to be comparable.
RESULT_PACKAGES = ("torch", "stable-baselines3", "gymnasium", "pybullet", "numpy")


def _version(package: str) -> str | None:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return None


def cpu_model() -> str:
    """The CPU's model name (Linux), else what :mod:`platform` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _git(args: list[str], where: Path) -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(where), *args], capture_output=True, text=True, timeout=5, check=True)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip()


def _git_commit() -> tuple[str | None, bool | None]:
    """fa's commit and whether tracked files differ from it, when fa runs from a checkout."""
    checkout = Path(__file__).resolve().parent.parent
    if not (checkout / ".git").exists():
        return None, None
    commit = _git(["rev-parse", "HEAD"], checkout)
    if commit is None:
        return None, None
    changes = _git(["status", "--porcelain", "--untracked-files=no"], checkout)
    return commit, bool(changes) if changes is not None else None


@functools.cache
def collect(attention_core: str) -> dict[str, Any]:
    """This process's provenance (computed once: it does not change while it runs).

    :param attention_core: what runs the attention (:func:`fa_cli.nets.native.describe`: the C kernel,
        or torch ops and why); the caller, which has torch, passes it in
    """

    commit, dirty = _git_commit()
    return {
        "fa": _version("fa-cli"),
        "git_commit": commit,
        "git_dirty": dirty,
        "python": platform.python_version(),
        "packages": {name: _version(name) for name in PACKAGES if name != "fa-cli"},
        "host": socket.gethostname(),
        "cpu": cpu_model(),
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "slurm": slurm_environment(),  # job, array task, node and log file under Slurm; None elsewhere
        "attention_core": attention_core,
    }


def result_versions(provenance: dict[str, Any]) -> tuple[tuple[str, str | None], ...]:
    """The versions that must agree across a condition's seeds (Python included)."""
    packages = provenance.get("packages", {})
    return (("python", provenance.get("python")),) + tuple((p, packages.get(p)) for p in RESULT_PACKAGES)


def slurm_environment() -> dict[str, Any] | None:
    """This process's Slurm job, array task, node and log file; None outside Slurm."""
    env = os.environ
    if "SLURM_JOB_ID" not in env:
        return None
    return {
        "job_id": env.get("SLURM_JOB_ID"),
        "array_job_id": env.get("SLURM_ARRAY_JOB_ID"),
        "array_task_id": env.get("SLURM_ARRAY_TASK_ID"),
        "node": env.get("SLURMD_NODENAME") or socket.gethostname(),
        "partition": env.get("SLURM_JOB_PARTITION"),
        "cluster": env.get("SLURM_CLUSTER_NAME"),
        "restart_count": int(env.get("SLURM_RESTART_COUNT", "0") or 0),
        "log": env.get("FA_SLURM_LOG"),
    }


def slurm_owner_suffix() -> str:
    """`` slurm=ARRAY_TASK`` (or ``slurm=JOB``) for the lease holder; empty outside Slurm."""
    slurm = slurm_environment()
    if slurm is None:
        return ""
    if slurm["array_job_id"] and slurm["array_task_id"] is not None:
        return f" slurm={slurm['array_job_id']}_{slurm['array_task_id']}"
    return f" slurm={slurm['job_id']}"


def parse_owner(owner: str | None) -> dict[str, Any] | None:
    """``node42/1234:98765 slurm=5001_7`` -> host, pid, Slurm job and array task (None where absent)."""
    holder = parse_holder(owner)
    if holder is None:
        return None
    return {"host": holder.host, "pid": holder.pid, "slurm_job": holder.slurm_job, "array_task": holder.array_task}


def worker_owner() -> str:
    """Lease holder name: host, pid and the process's start time, so ``fa status`` says where a
    job runs and a dead holder is recognised (:mod:`fa_cli.holders`); under Slurm also its job
    and array task (``node42/1234:98765 slurm=5001_7``)."""
    return holder_name(slurm_owner_suffix())

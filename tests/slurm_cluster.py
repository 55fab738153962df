"""A real single-node Slurm for the tests (and for trying ``fa launch slurm`` by hand).

``LocalSlurm.start()`` installs Debian's ``slurm-wlm`` and ``munge`` when they
are missing (as root: ``apt-get update`` once, then ``apt-get install``), writes a
minimal ``slurm.conf`` into a private folder (this machine's hostname, its real
CPU count capped at 2, a ``debug`` partition; no cgroup plugins:
``proctrack/linuxproc``, ``task/none``), starts ``munged`` (unless one answers
already), ``slurmctld`` and ``slurmd``, and waits until ``sinfo`` shows the node
idle. Clients find the cluster through ``$SLURM_CONF``: nothing is written to
/etc/slurm. ``stop()`` cancels what is left, stops the daemons this object
started and nothing else.

There is no slurmdbd, so ``sacct`` answers "accounting storage is disabled";
``fa launch slurm`` never needs it.

By hand::

    .venv/bin/python tests/slurm_cluster.py start   # prints: export SLURM_CONF=...
    .venv/bin/python tests/slurm_cluster.py stop
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

SLURM_CONF = """\
ClusterName=fa-test
SlurmctldHost={host}
SlurmUser=root
SlurmdUser=root
SlurmctldPort={ctld_port}
SlurmdPort={slurmd_port}
AuthType=auth/munge
CredType=cred/munge
StateSaveLocation={root}/state
SlurmdSpoolDir={root}/spool
SlurmctldPidFile={root}/slurmctld.pid
SlurmdPidFile={root}/slurmd.pid
SlurmctldLogFile={root}/slurmctld.log
SlurmdLogFile={root}/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
MpiDefault=none
ReturnToService=2
SchedulerType=sched/backfill
SchedulerParameters=sched_interval=1
MinJobAge=600
KillWait=10
InactiveLimit=0
SlurmdTimeout=30
NodeName={host} CPUs={cpus} RealMemory={memory} State=UNKNOWN
# Never up: a second node, so that a launch can be asked to span two nodes.
NodeName=fa-ghost NodeAddr=192.0.2.1 CPUs=2 RealMemory=1000 State=FUTURE
PartitionName=debug Nodes={host} Default=YES MaxTime=INFINITE State=UP
PartitionName=wide Nodes={host},fa-ghost Default=NO MaxTime=INFINITE State=UP
"""

STATE_FILE = Path("/tmp/fa-slurm-test/cluster.json")


class SlurmUnavailable(RuntimeError):
    """Slurm cannot be installed or started here; the message says why."""


def _run(*args: str, env: dict[str, str] | None = None, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run(list(args), capture_output=True, text=True, timeout=timeout, env=env)


def _port_free(port: int) -> bool:
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # only a listening socket counts, not TIME_WAIT
        try:
            s.bind(("0.0.0.0", port))
        except OSError:
            return False
    return True


def _munge_answers() -> bool:
    if not shutil.which("munge") or not shutil.which("unmunge"):
        return False
    try:
        encoded = _run("munge", "-n", timeout=10)
        if encoded.returncode != 0:
            return False
        decoded = subprocess.run(["unmunge"], input=encoded.stdout, capture_output=True, text=True, timeout=10)
        return decoded.returncode == 0
    except (OSError, subprocess.SubprocessError):
        return False


def install() -> None:
    """apt-get install slurm-wlm and munge when missing (root only)."""
    if all(shutil.which(t) for t in ("slurmctld", "slurmd", "sbatch", "munged")):
        return
    if os.geteuid() != 0 or not shutil.which("apt-get"):
        raise SlurmUnavailable("slurm-wlm and munge are not installed and cannot be (needs root and apt-get)")
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    for cmd in (["apt-get", "update", "-qq"], ["apt-get", "install", "-y", "-qq", "slurm-wlm", "munge"]):
        done = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=900)
        if done.returncode != 0:
            raise SlurmUnavailable(f"{' '.join(cmd)} failed: {done.stderr.strip()[-300:]}")


class LocalSlurm:
    """One node (this machine), controller and node daemon as root, in ``root``."""

    def __init__(self, root: Path = Path("/tmp/fa-slurm-test"), cpus: int = 2) -> None:
        self.root = root
        self.host = socket.gethostname().split(".")[0]
        self.cpus = max(1, min(cpus, os.cpu_count() or 1))
        self.conf = root / "slurm.conf"
        self.pids: dict[str, int] = {}
        self.started_munged = False

    @property
    def env(self) -> dict[str, str]:
        """The environment for clients (sbatch, squeue, fa launch)."""
        return {**os.environ, "SLURM_CONF": str(self.conf)}

    def start(self, timeout: float = 90) -> LocalSlurm:
        if os.geteuid() != 0:
            raise SlurmUnavailable("the test Slurm runs its daemons as root; this user is not root")
        install()
        for port in (6817, 6818):
            if not _port_free(port):
                raise SlurmUnavailable(f"port {port} is taken (another Slurm runs here?); stop it first")
        shutil.rmtree(self.root, ignore_errors=True)
        for sub in ("state", "spool"):
            (self.root / sub).mkdir(parents=True)
        memory = int(int(next(l for l in Path("/proc/meminfo").read_text().splitlines() if l.startswith("MemTotal")).split()[1]) / 1024 * 0.8)
        self.conf.write_text(SLURM_CONF.format(host=self.host, root=self.root, cpus=self.cpus, memory=memory,
                                               ctld_port=6817, slurmd_port=6818))
        self.started_munged = ensure_munged()
        for daemon in ("slurmctld", "slurmd"):
            # -D: stay in the foreground as our child, so that stop() knows exactly which process to end.
            log = open(self.root / f"{daemon}.out", "w")
            process = subprocess.Popen([f"/usr/sbin/{daemon}", "-D", "-f", str(self.conf)], stdout=log, stderr=subprocess.STDOUT,
                                       start_new_session=True, env=self.env)
            self.pids[daemon] = process.pid
            if daemon == "slurmctld":
                self._wait(lambda: _run("scontrol", "ping", env=self.env).stdout.count("UP") > 0, timeout, "slurmctld to answer")
        self.save()
        self._wait(self.node_idle, timeout, f"node {self.host} to be idle in sinfo")
        return self

    def node_idle(self) -> bool:
        out = _run("sinfo", "-h", "-N", "-n", self.host, "-o", "%T", env=self.env).stdout.strip()
        return out.startswith("idle")

    def _wait(self, predicate, timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for name, pid in self.pids.items():
                if _exited(pid):
                    self.stop()
                    raise SlurmUnavailable(f"{name} exited while waiting for {what}: {self.tail(name)}")
            if predicate():
                return
            time.sleep(0.3)
        tails = "; ".join(f"{n}: {self.tail(n)}" for n in self.pids)
        self.stop()
        raise SlurmUnavailable(f"timed out waiting for {what} ({tails})")

    def tail(self, daemon: str) -> str:
        path = self.root / f"{daemon}.log"
        lines = path.read_text(errors="replace").splitlines()[-3:] if path.exists() else []
        return " | ".join(lines)

    def save(self) -> None:
        STATE_FILE.parent.mkdir(parents=True, exist_ok=True)
        STATE_FILE.write_text(json.dumps({"pids": self.pids, "munged": self.started_munged, "root": str(self.root)}))

    def stop(self) -> None:
        """Cancel every job, end the daemons this object started (by pid), leave no process behind."""
        if self.pids.get("slurmctld") and not _exited(self.pids["slurmctld"]):
            _run("scancel", "--full", "--user", "root", env=self.env)
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline and _run("squeue", "-h", env=self.env).stdout.strip():
                time.sleep(0.5)
        for name in ("slurmd", "slurmctld"):
            pid = self.pids.pop(name, None)
            if pid:
                _end(pid)
        if self.started_munged:
            pid_file = Path("/run/munge/munged.pid")
            if pid_file.exists():
                _end(int(pid_file.read_text().strip()))
            self.started_munged = False
        if STATE_FILE.exists():
            STATE_FILE.unlink()


def ensure_munged() -> bool:
    """Start munged unless one answers already; True when this call started it."""
    if _munge_answers():
        return False
    Path("/run/munge").mkdir(parents=True, exist_ok=True)
    shutil.chown("/run/munge", "munge", "munge")
    key = Path("/etc/munge/munge.key")
    if not key.exists():
        _run("mungekey", "--create")
        shutil.chown(key, "munge", "munge")
    done = _run("runuser", "-u", "munge", "--", "munged")
    if done.returncode != 0:
        raise SlurmUnavailable(f"munged did not start: {done.stderr.strip()}")
    for _ in range(50):
        if _munge_answers():
            return True
        time.sleep(0.1)
    raise SlurmUnavailable("munged started but does not answer")


def _exited(pid: int) -> bool:
    try:
        done, _ = os.waitpid(pid, os.WNOHANG)
        return done == pid
    except ChildProcessError:  # not our child (stop from another process): is it alive?
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        return False


def _end(pid: int, timeout: float = 15) -> None:
    try:
        os.kill(pid, signal.SIGTERM)
    except ProcessLookupError:
        return
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if _exited(pid):
            return
        time.sleep(0.1)
    try:
        os.kill(pid, signal.SIGKILL)
    except ProcessLookupError:
        pass


if __name__ == "__main__":
    command = sys.argv[1] if len(sys.argv) > 1 else "start"
    if command == "start":
        cluster = LocalSlurm().start()
        print(f"export SLURM_CONF={cluster.conf}")
    elif command == "stop":
        state = json.loads(STATE_FILE.read_text()) if STATE_FILE.exists() else None
        if state is None:
            print("no test Slurm recorded as running")
        else:
            cluster = LocalSlurm(Path(state["root"]))
            cluster.pids, cluster.started_munged = state["pids"], state["munged"]
            cluster.stop()
            print("stopped")

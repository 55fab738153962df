"""A real Slurm of one controller and three compute nodes on this one machine, for the tests.

Each slurmd runs in its own network namespace (``fa-mn1`` .. ``fa-mn3``, made with ``ip netns``)
with its own address (10.77.0.11 .. 13, a veth pair on a private bridge ``fa-mbr`` at 10.77.0.1)
and its own host name (a UTS namespace: ``fa-n1`` .. ``fa-n3``), so the workers of a task on one
node see the others' processes only through the database and Slurm, as on a real cluster. The
controller runs here, on the bridge's address; munge is shared (its socket is in the file system,
which the namespaces share). A private PostgreSQL listens on the bridge's address too.

Ports differ from tests/slurm_cluster.py's (6917, 6918), so both clusters can run at once.
``stop()`` ends the daemons and every process left in the namespaces, and removes the namespaces,
the veth pairs and the bridge it made.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import time
from pathlib import Path

from pg_server import PrivateServer
from slurm_cluster import SlurmUnavailable, _end, _exited, _port_free, _run, ensure_munged, install

BRIDGE, BRIDGE_ADDRESS, PREFIX = "fa-mbr", "10.77.0.1", 24
NODES = [(f"fa-n{i}", f"fa-mn{i}", f"10.77.0.1{i}") for i in (1, 2, 3)]  # (node name, namespace, address)
CTLD_PORT, SLURMD_PORT = 6917, 6918

CONF = """\
ClusterName=fa-multi
SlurmctldHost={host}({ctl_address})
SlurmUser=root
SlurmdUser=root
SlurmctldPort={ctld_port}
SlurmdPort={slurmd_port}
AuthType=auth/munge
CredType=cred/munge
StateSaveLocation={root}/state
SlurmdSpoolDir={root}/spool-%n
SlurmctldPidFile={root}/slurmctld.pid
SlurmdPidFile={root}/slurmd-%n.pid
SlurmctldLogFile={root}/slurmctld.log
SlurmdLogFile={root}/slurmd-%n.log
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
PreemptType=preempt/partition_prio
PreemptMode=REQUEUE
MinJobAge=600
KillWait=10
InactiveLimit=0
SlurmdTimeout=30
{nodes}
PartitionName=low Nodes={names} Default=YES MaxTime=INFINITE State=UP PriorityTier=1
PartitionName=high Nodes={names} Default=NO MaxTime=INFINITE State=UP PriorityTier=10
"""


class NetworkPostgres(PrivateServer):
    """The private PostgreSQL, also listening on the bridge, trusting the nodes' subnet."""

    def start(self) -> None:
        hba = self.dir / "data" / "pg_hba.conf"
        hba.write_text(hba.read_text() + f"host all all {BRIDGE_ADDRESS}/{PREFIX} trust\n")
        self._as_postgres(str(self.bin / "pg_ctl"), "-D", str(self.dir / "data"), "-l", str(self.dir / "log"), "-w",
                          "-o", f"-p {self.port} -k {self.dir} -c listen_addresses=127.0.0.1,{BRIDGE_ADDRESS}", "start")

    @property
    def node_url(self) -> str:
        """The URL as the nodes reach it."""
        return f"postgresql+psycopg://postgres@{BRIDGE_ADDRESS}:{self.port}/postgres"


def _ip(*args: str, check: bool = True) -> None:
    done = _run("ip", *args)
    if check and done.returncode != 0:
        raise SlurmUnavailable(f"`ip {' '.join(args)}` failed: {done.stderr.strip()}")


class NamespaceSlurm:
    """Controller here, three slurmd each in a network and UTS namespace of its own."""

    def __init__(self, root: Path = Path("/tmp/fa-slurm-multinode")) -> None:
        self.root = root
        self.host = socket.gethostname().split(".")[0]
        self.conf = root / "slurm.conf"
        self.pids: dict[str, int] = {}
        self.started_munged = False
        self.names = [name for name, _, _ in NODES]

    @property
    def env(self) -> dict[str, str]:
        return {**os.environ, "SLURM_CONF": str(self.conf)}

    def start(self, timeout: float = 120) -> NamespaceSlurm:
        if os.geteuid() != 0:
            raise SlurmUnavailable("the namespace cluster needs root (ip netns, slurmd); this user is not root")
        if not all(shutil.which(tool) for tool in ("ip", "nsenter", "unshare")):
            raise SlurmUnavailable("`ip` (iproute2), `nsenter` and `unshare` (util-linux) are needed for the node namespaces")
        install()
        if not _port_free(CTLD_PORT):
            raise SlurmUnavailable(f"port {CTLD_PORT} is taken (another namespace cluster runs here?)")
        self.remove_network()  # what a killed earlier run left
        shutil.rmtree(self.root, ignore_errors=True)
        (self.root / "state").mkdir(parents=True)
        self.make_network()
        nodes = "\n".join(f"NodeName={name} NodeAddr={address} NodeHostname={name} CPUs=2 RealMemory=1000 State=UNKNOWN"
                          for name, _, address in NODES)
        self.conf.write_text(CONF.format(host=self.host, ctl_address=BRIDGE_ADDRESS, ctld_port=CTLD_PORT,
                                         slurmd_port=SLURMD_PORT, root=self.root, nodes=nodes, names=",".join(self.names)))
        self.started_munged = ensure_munged()
        self._spawn("slurmctld", ["/usr/sbin/slurmctld", "-D", "-f", str(self.conf)])
        self._wait(lambda: "UP" in _run("scontrol", "ping", env=self.env).stdout, timeout, "slurmctld to answer")
        for name, namespace, _ in NODES:
            self.start_node(name, namespace)
        self._wait(lambda: self.idle_nodes() == set(self.names), timeout, "the three nodes to be idle")
        return self

    def make_network(self) -> None:
        _ip("link", "add", BRIDGE, "type", "bridge")
        _ip("addr", "add", f"{BRIDGE_ADDRESS}/{PREFIX}", "dev", BRIDGE)
        _ip("link", "set", BRIDGE, "up")
        for index, (_, namespace, address) in enumerate(NODES, start=1):
            outer, inner = f"fa-mv{index}", f"fa-mv{index}p"
            _ip("netns", "add", namespace)
            _ip("link", "add", outer, "type", "veth", "peer", "name", inner)
            _ip("link", "set", inner, "netns", namespace)
            _ip("link", "set", outer, "master", BRIDGE)
            _ip("link", "set", outer, "up")
            _ip("netns", "exec", namespace, "ip", "addr", "add", f"{address}/{PREFIX}", "dev", inner)
            _ip("netns", "exec", namespace, "ip", "link", "set", inner, "up")
            _ip("netns", "exec", namespace, "ip", "link", "set", "lo", "up")

    def start_node(self, name: str, namespace: str) -> None:
        """slurmd of ``name`` in its namespace, under its own host name (the exec chain ends in slurmd)."""
        (self.root / f"spool-{name}").mkdir(exist_ok=True)
        inner = f"hostname {name} && exec /usr/sbin/slurmd -D -N {name} -f {self.conf}"
        # nsenter, not `ip netns exec`: that mounts a fresh /sys without the cgroup file system slurmd reads.
        self._spawn(f"slurmd-{name}", ["nsenter", f"--net=/run/netns/{namespace}", "unshare", "--uts", "sh", "-c", inner])

    def _spawn(self, name: str, command: list[str]) -> None:
        log = open(self.root / f"{name}.out", "w")
        self.pids[name] = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                                           env=self.env).pid

    def idle_nodes(self) -> set[str]:
        out = _run("sinfo", "-h", "-N", "-o", "%N|%T", env=self.env).stdout.split()
        return {line.split("|")[0] for line in out if line.split("|")[1].startswith("idle")}

    def take_node_away(self, name: str) -> None:
        """What a lost node does: every process on it dies at once; then the admin sets it DOWN."""
        namespace = dict((n, ns) for n, ns, _ in NODES)[name]
        self.kill_namespace(namespace)
        _end(self.pids.pop(f"slurmd-{name}"), timeout=5)
        done = _run("scontrol", "update", f"nodename={name}", "state=down", "reason=fa-test-node-lost", env=self.env)
        if done.returncode != 0:
            raise RuntimeError(f"scontrol update {name} state=down: {done.stderr.strip()}")

    def kill_namespace(self, namespace: str) -> None:
        pids = _run("ip", "netns", "pids", namespace).stdout.split()
        for pid in pids:
            with contextlib.suppress(ProcessLookupError, ValueError):
                os.kill(int(pid), signal.SIGKILL)

    def _wait(self, predicate, timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for name, pid in self.pids.items():
                if _exited(pid):
                    tail = self.tail(name)
                    self.stop()
                    raise SlurmUnavailable(f"{name} exited while waiting for {what}: {tail}")
            if predicate():
                return
            time.sleep(0.5)
        tails = "; ".join(f"{n}: {self.tail(n)}" for n in self.pids)
        self.stop()
        raise SlurmUnavailable(f"timed out waiting for {what} ({tails})")

    def tail(self, name: str) -> str:
        logs = [self.root / f"{name}.log", self.root / f"{name}.out"]
        lines = [line for path in logs if path.exists() for line in path.read_text(errors="replace").splitlines()[-2:]]
        return " | ".join(lines)

    def stop(self) -> None:
        if self.pids.get("slurmctld") and not _exited(self.pids["slurmctld"]):
            _run("scancel", "--full", "--user", "root", env=self.env)
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline and _run("squeue", "-h", env=self.env).stdout.strip():
                time.sleep(0.5)
        for name in [n for n in self.pids if n.startswith("slurmd-")] + ["slurmctld"]:
            pid = self.pids.pop(name, None)
            if pid:
                _end(pid)
        if self.started_munged:
            pid_file = Path("/run/munge/munged.pid")
            if pid_file.exists():
                _end(int(pid_file.read_text().strip()))
            self.started_munged = False
        self.remove_network()

    def remove_network(self) -> None:
        """Every process left in the namespaces, the namespaces, the veth pairs and the bridge."""
        existing = _run("ip", "netns", "list").stdout
        for index, (_, namespace, _) in enumerate(NODES, start=1):
            if namespace in existing.split():
                self.kill_namespace(namespace)
                _ip("netns", "del", namespace, check=False)
            _ip("link", "del", f"fa-mv{index}", check=False)
        _ip("link", "del", BRIDGE, check=False)

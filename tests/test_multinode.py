"""`fa launch slurm` on a real three-node Slurm: one controller and three slurmd, each node in its own
network and UTS namespace on this machine (tests/slurm_multinode.py), PostgreSQL on the bridge.

Skipped, with the reason, only where the namespaces or Slurm cannot be made (not root, no iproute2).
"""

from __future__ import annotations

import re
import subprocess
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
from sqlalchemy import select

from fa_cli.db.engine import open_store
from fa_cli.db.models import Attempt, Job, Metric
from fa_cli.host import parse_owner

from conftest import run_fa, wait_for, write_spec
from slurm_cluster import SlurmUnavailable
from slurm_multinode import BRIDGE_ADDRESS, NamespaceSlurm, NetworkPostgres

pytestmark = pytest.mark.slow  # a real three-node Slurm


@pytest.fixture(scope="module")
def cluster() -> Iterator[NamespaceSlurm]:
    slurm = NamespaceSlurm()
    try:
        slurm.start()
    except SlurmUnavailable as exc:
        pytest.skip(f"no namespace Slurm here: {exc}")
    try:
        yield slurm
    finally:
        slurm.stop()


@pytest.fixture(scope="module")
def server() -> Iterator[NetworkPostgres]:
    try:
        pg = NetworkPostgres()
        pg.start()
    except (OSError, RuntimeError, subprocess.CalledProcessError) as exc:
        pytest.skip(f"no private PostgreSQL here: {exc}")
    try:
        yield pg
    finally:
        pg.remove()


@pytest.fixture
def db(server: NetworkPostgres) -> str:
    name = f"fa_mn_{uuid.uuid4().hex[:10]}"
    server.sql(f"CREATE DATABASE {name}")
    return f"postgresql+psycopg://postgres@{BRIDGE_ADDRESS}:{server.port}/{name}"


def fa(cluster: NamespaceSlurm, *args: str) -> subprocess.CompletedProcess[str]:
    return run_fa(*args, env={"SLURM_CONF": str(cluster.conf)})


def plan(tmp_path: Path, cluster: NamespaceSlurm, db: str, *, seeds: int, timesteps: int, eval_points: int = 2) -> None:
    path = write_spec(tmp_path / "spec.toml", timesteps=timesteps)
    path.write_text(path.read_text().replace("eval_points = 2", f"eval_points = {eval_points}")
                    .replace("seeds = [0]", f"seeds = {list(range(seeds))}"))
    done = fa(cluster, "plan", str(path), "--db", db)
    assert done.returncode == 0, done.stderr


def launch(cluster: NamespaceSlurm, tmp_path: Path, db: str, *args: str) -> str:
    done = fa(cluster, "launch", "slurm", "--db", db, "--dir", str(tmp_path / "slurm"), *args)
    assert done.returncode == 0, done.stdout + done.stderr
    words = done.stdout.split()
    return words[words.index("job") + 1].rstrip(":")


def in_queue(cluster: NamespaceSlurm, array: str) -> list[str]:
    done = subprocess.run(["squeue", "-h", "--array", "-j", array, "-o", "%i|%T|%N"], capture_output=True, text=True,
                          env=cluster.env)
    if done.returncode != 0 and "Invalid job id" not in done.stderr:  # no answer is not an empty queue
        return [f"squeue failed: {done.stderr.strip()}"]
    return done.stdout.split()


def jobs(db: str) -> list:
    with open_store(db, create=False).read() as conn:
        return conn.execute(select(Job.__table__).order_by(Job.id)).all()


def attempts(db: str, job_id: int | None = None) -> list:
    query = select(Attempt.__table__).order_by(Attempt.id)
    if job_id is not None:
        query = query.where(Attempt.job_id == job_id)
    with open_store(db, create=False).read() as conn:
        return conn.execute(query).all()


def eval_steps(db: str, job_id: int) -> list[int]:
    with open_store(db, create=False).read() as conn:
        return conn.execute(select(Metric.timestep).where(Metric.job_id == job_id, Metric.kind == "eval")
                            .order_by(Metric.id)).scalars().all()


def test_sqlite_is_refused_across_the_nodes(tmp_path: Path, cluster: NamespaceSlurm) -> None:
    refused = fa(cluster, "launch", "slurm", "--workers", "6", "--db", f"sqlite:///{tmp_path / 'runs.sqlite'}",
                 "--dir", str(tmp_path / "s"))
    assert refused.returncode == 2 and len(refused.stderr.strip().splitlines()) == 1, refused.stderr
    assert "SQLite cannot be shared by tasks on more than one node" in refused.stderr
    assert not (tmp_path / "s").exists() and not (tmp_path / "runs.sqlite").exists()


def test_six_workers_on_three_nodes_drain_the_queue_exactly_once(tmp_path: Path, cluster: NamespaceSlurm, db: str) -> None:
    plan(tmp_path, cluster, db, seeds=6, timesteps=1024)
    array = launch(cluster, tmp_path, db, "--workers", "6")
    wait_for(lambda: not in_queue(cluster, array), timeout=900, what="the six tasks to finish")
    assert [(j.status, j.steps_done, j.attempts) for j in jobs(db)] == [("done", 1024, 1)] * 6
    records = attempts(db)
    assert sorted(r.job_id for r in records) == [1, 2, 3, 4, 5, 6] and {r.outcome for r in records} == {"done"}
    # The six tasks ran on the three nodes; each attempt names its node, and its holder that node's host name.
    logs = sorted((tmp_path / "slurm" / "logs").glob(f"fa-{array}_*.out"))
    ran_on = {re.search(r" on (\S+): ", log.read_text())[1] for log in logs}
    assert len(logs) == 6 and ran_on == set(cluster.names), ran_on
    assert all(r.provenance["slurm"]["node"] == parse_owner(r.owner)["host"] in ran_on for r in records)
    assert all(eval_steps(db, j) == [512, 1024] for j in range(1, 7))


def _held_where(db: str) -> dict[int, str]:
    """job id -> the host (node) of its lease holder, for the running jobs."""
    return {j.id: parse_owner(j.lease_owner)["host"] for j in jobs(db) if j.status == "running" and j.lease_owner}


def _finish_and_check(cluster: NamespaceSlurm, db: str, array: str, hit: set[int], first: str) -> None:
    """Every job ends at exactly its budget once; those on the node hit resumed from their checkpoints."""
    wait_for(lambda: all(j.status == "done" for j in jobs(db)), timeout=1200, what="every job to finish")
    for job in jobs(db):
        assert job.steps_done == job.timesteps == 16384, job
        assert eval_steps(db, job.id) == list(range(1024, 16384 + 1, 1024))  # each eval point once: nothing ran twice
        records = attempts(db, job.id)
        if job.id in hit:
            assert [r.outcome for r in records][0] == first and records[-1].outcome == "done", records
            assert records[-1].start_step == records[0].end_step or first == "lost"
            assert records[-1].start_step >= 1024
    done = fa(cluster, "launch", "cancel", "--db", db)  # tasks requeued by Slurm would find nothing left
    assert done.returncode == 0, done.stderr
    wait_for(lambda: not in_queue(cluster, array), timeout=120, what="the array to leave the queue")


def test_preemption_by_a_higher_partition_requeues_and_the_jobs_resume(
    tmp_path: Path, cluster: NamespaceSlurm, db: str
) -> None:
    plan(tmp_path, cluster, db, seeds=6, timesteps=16384, eval_points=16)  # checkpoints every 1024 steps
    array = launch(cluster, tmp_path, db, "--workers", "6")  # every CPU of the three nodes
    wait_for(lambda: len(_held_where(db)) == 6 and all((j.checkpoint_step or 0) >= 1024 for j in jobs(db)),
             timeout=600, what="six jobs running with a checkpoint each")
    # Two CPUs in the high partition: Slurm requeues the low tasks of one node to make room (preemption).
    high = subprocess.run(["sbatch", "--parsable", "-p", "high", "-c", "2", f"--output={tmp_path / 'high.out'}",
                           "--wrap", "sleep 20"], capture_output=True, text=True, env=cluster.env)
    assert high.returncode == 0, high.stderr
    wait_for(lambda: any(a.outcome == "released" for a in attempts(db)), timeout=120,
             what="a preempted task to release its job")
    hit = {a.job_id for a in attempts(db) if a.outcome == "released"}
    log = Path(next(a for a in attempts(db) if a.outcome == "released").provenance["slurm"]["log"])
    wait_for(lambda: "DUE TO PREEMPTION" in log.read_text() and "stopped by SIGTERM" in log.read_text(), timeout=60,
             what="the preempted task's log to say why it stopped")
    _finish_and_check(cluster, db, array, hit, "released")
    assert all(j.attempts == 1 for j in jobs(db))  # a release is not an attempt


def test_a_node_taken_away_loses_no_job(tmp_path: Path, cluster: NamespaceSlurm, db: str) -> None:
    plan(tmp_path, cluster, db, seeds=3, timesteps=16384, eval_points=16)
    array = launch(cluster, tmp_path, db, "--workers", "3")
    wait_for(lambda: len(_held_where(db)) == 3 and all((j.checkpoint_step or 0) >= 1024 for j in jobs(db)),
             timeout=600, what="three jobs running with a checkpoint each")
    node = _held_where(db)[1]
    hit = {job for job, host in _held_where(db).items() if host == node}
    cluster.take_node_away(node)  # every process on it killed, its slurmd too, the node set DOWN
    _finish_and_check(cluster, db, array, hit, "lost")
    for job in hit:  # resumed on another node
        assert parse_owner(attempts(db, job)[-1].owner)["host"] != node

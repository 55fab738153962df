"""Lease holders: their names, and when fa can prove one dead (so its job is resumed at once)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from sqlalchemy import select

from fa_cli import attempts, queue
from fa_cli.holders import dead_holders, holder_name, parse_holder, process_start, why_dead
from fa_cli.planning.spec import expand_spec
from fa_cli.db.engine import open_store
from fa_cli.db.models import Attempt, Job

from conftest import write_spec

HOST = socket.gethostname()


def test_a_holder_is_named_by_host_pid_and_start_and_parses_back() -> None:
    name = holder_name(" slurm=5001_7")
    holder = parse_holder(name)
    assert holder is not None and (holder.host, holder.pid) == (HOST, os.getpid())
    assert holder.start == process_start(os.getpid()) and holder.slurm_id == "5001_7"
    old = parse_holder("node42/1234 slurm=5001")  # as fa named holders before start times
    assert old is not None and old.start is None and old.slurm_id == "5001"
    assert parse_holder("not a holder") is None and parse_holder(None) is None


def _ended_process() -> tuple[int, int]:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    start = process_start(child.pid)
    child.wait()
    assert start is not None
    return child.pid, start


def test_a_holder_on_this_host_is_dead_when_its_pid_is_gone_reused_or_a_zombie() -> None:
    assert why_dead(parse_holder(holder_name())) is None  # this very process
    pid, start = _ended_process()
    assert "is gone" in why_dead(parse_holder(f"{HOST}/{pid}:{start}"))
    # A PID now used by a process started after the claim is not the holder.
    assert "reused" in why_dead(parse_holder(f"{HOST}/{os.getpid()}:{process_start(os.getpid()) - 1}"))
    # A holder named without a start time (older fa) is judged by its PID alone.
    assert why_dead(parse_holder(f"{HOST}/{os.getpid()}")) is None
    # Killed but not yet reaped by its parent: a zombie runs no more.
    zombie = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    start = process_start(zombie.pid)
    os.kill(zombie.pid, signal.SIGKILL)
    deadline = time.monotonic() + 30
    while process_start(zombie.pid) is not None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert Path(f"/proc/{zombie.pid}").exists()  # still in the process table, unreaped
    assert "is gone" in why_dead(parse_holder(f"{HOST}/{zombie.pid}:{start}"))
    zombie.wait()


def test_a_holder_elsewhere_is_judged_by_slurm_or_presumed_alive() -> None:
    remote = parse_holder("node42/1234:99 slurm=5001_7")
    assert why_dead(remote, slurm_states=None) is None  # squeue did not answer: cannot tell
    assert why_dead(remote, slurm_states={"5001_7": "RUNNING"}) is None
    assert why_dead(remote, slurm_states={"5001_7": "COMPLETING"}) is None
    assert "no longer in squeue" in why_dead(remote, slurm_states={"5001_8": "RUNNING"})
    assert "PREEMPTED" in why_dead(remote, slurm_states={"5001_7": "PREEMPTED"})
    assert why_dead(parse_holder("node42/1234:99"), slurm_states={}) is None  # no Slurm, another host
    assert dead_holders(["node42/1234:99"]) == {}


def test_a_dead_holders_job_is_claimed_at_once_and_its_attempt_is_lost(db_url: str, tmp_path: Path) -> None:
    store = open_store(db_url)
    queue.add_jobs(store, expand_spec(write_spec(tmp_path / "spec.toml", timesteps=512)))
    # A live holder (this process) keeps its job, however long its lease.
    alive = holder_name()
    first = queue.claim(store, alive, lease_seconds=3600)
    attempts.start_attempt(store, first, {"test": True})
    assert queue.claim(store, "other/1:1", lease_seconds=3600) is None
    # The same job held by a process that has ended (as after kill -9 of its worker).
    pid, start = _ended_process()
    gone = f"{HOST}/{pid}:{start}"
    with store.write() as conn:
        started = conn.execute(select(Attempt.started_at)).scalar_one()
        # It last beat 7 s into its attempt, at step 256, and was found dead much later.
        conn.execute(Job.__table__.update().values(lease_owner=gone, heartbeat_at=started + 7.0, steps_done=256))
        conn.execute(Attempt.__table__.update().values(owner=gone))
    # The dead one's job goes to the next claim, long before its hour is up.
    second = queue.claim(store, "other/1:1", lease_seconds=3600)
    assert second is not None and (second.id, second.attempt) == (first.id, 2)
    attempts.start_attempt(store, second, {"test": True})
    with store.read() as conn:
        outcomes = conn.execute(select(Attempt.owner, Attempt.outcome).order_by(Attempt.id)).all()
    assert [tuple(o) for o in outcomes] == [(gone, "lost"), ("other/1:1", None)]
    # The dead attempt ran until its last heartbeat, not until it was found: that is what it cost.
    with store.read() as conn:
        lost = conn.execute(select(Attempt.started_at, Attempt.ended_at, Attempt.end_step).order_by(Attempt.id)).first()
    assert lost.ended_at == pytest.approx(lost.started_at + 7.0) and lost.end_step == 256

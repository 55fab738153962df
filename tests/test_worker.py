"""Real PPO jobs through `fa work`: kill -9 and resume, SIGINT release, cancel, failures, corrupt checkpoints."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import time
from pathlib import Path

import pytest
from sqlalchemy import select, update

from fa_cli.db.engine import open_store
from fa_cli.db.models import Attempt, Checkpoint, Job, Metric

from conftest import FA, REPO, job_row, run_fa, wait_for, write_spec

pytestmark = pytest.mark.slow  # real fa work processes killed and interrupted

FAST_LEASE = ["--lease-seconds", "3", "--heartbeat-seconds", "0.5"]


def start_worker(db: str, *extra: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [*FA, "work", "--db", db, "--workers", "1", *FAST_LEASE, *extra],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
    )


def eval_steps(db: str, job_id: int = 1) -> list[int]:
    with open_store(db).read() as conn:
        return list(conn.execute(
            select(Metric.timestep).where(Metric.job_id == job_id, Metric.kind == "eval").order_by(Metric.id)
        ).scalars())


def jobs(db: str) -> list:
    with open_store(db).read() as conn:
        return conn.execute(select(Job.arch, Job.seed, Job.status, Job.priority, Job.attempts).order_by(Job.id)).all()


def plan(tmp_path: Path, db: str, **spec) -> None:
    path = write_spec(tmp_path / "spec.toml", **spec)
    path.write_text(path.read_text().replace("eval_points = 2", "eval_points = 4"))
    result = run_fa("plan", str(path), "--db", db)
    assert result.returncode == 0, result.stderr


def test_sigkill_after_first_checkpoint_then_resume_ends_at_exact_budget(tmp_path: Path, sqlite_url: str) -> None:
    db = sqlite_url
    plan(tmp_path, db, timesteps=8192)  # rollouts of 256 steps, evals at 2048, 4096, 6144, 8192
    started = time.perf_counter()
    worker = start_worker(db)
    wait_for(lambda: (job_row(db).checkpoint_step or 0) >= 2048, what="the first checkpoint")
    os.killpg(worker.pid, signal.SIGKILL)
    worker.wait()
    killed = job_row(db)
    assert killed.status == "running" and killed.steps_done < 8192
    time.sleep(3.5)  # the dead worker's lease expires
    resumed = run_fa("work", "--db", db, "--workers", "1", "--exit-when-empty", *FAST_LEASE)
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert "resuming from step" in resumed.stdout
    done = job_row(db)
    assert done.status == "done" and done.steps_done == done.timesteps == 8192 and done.attempts == 2
    assert eval_steps(db) == [2048, 4096, 6144, 8192]  # strictly increasing, none missing, none twice
    with open_store(db).read() as conn:
        stretches = conn.execute(select(Metric.timestep, Metric.data).where(Metric.kind == "episodes").order_by(Metric.id)).all()
        updates = conn.execute(select(Metric.data).where(Metric.kind == "ppo").order_by(Metric.id)).scalars().all()
        checkpoints = conn.execute(select(Checkpoint.timestep, Checkpoint.final)).all()
    # Training episodes and PPO updates: in order, none past the budget, none written twice by the two attempts.
    train_steps = [t for _, data in stretches for t in data["t"]]
    assert train_steps == sorted(train_steps) and 0 < max(train_steps) <= 8192
    assert all(end >= max(data["t"]) for end, data in stretches)
    update_steps = [t for data in updates for t in data["t"]]
    assert update_steps == list(range(256, 8192 + 1, 256))  # one per rollout, the resumed ones replayed once
    assert (8192, True) in [tuple(c) for c in checkpoints]
    with open_store(db).read() as conn:
        attempts = conn.execute(select(Attempt.__table__).order_by(Attempt.id)).all()
    # The killed attempt is closed as lost by the one that took over; both say what ran them.
    assert [(a.attempt, a.outcome) for a in attempts] == [(1, "lost"), (2, "done")]
    assert attempts[1].start_step >= 2048 and attempts[1].end_step == 8192 and "resuming from step" in attempts[1].log
    assert all(a.provenance["packages"]["torch"] and a.provenance["host"] for a in attempts)
    assert all(a.provenance["attention_core"].startswith(("C kernel", "torch ops")) for a in attempts)
    print(f"kill-and-resume test took {time.perf_counter() - started:.1f}s")


def test_sigint_checkpoints_and_releases_then_corrupt_checkpoint_falls_back(tmp_path: Path, sqlite_url: str) -> None:
    db = sqlite_url
    plan(tmp_path, db, timesteps=8192)
    worker = start_worker(db)
    wait_for(lambda: (job_row(db).checkpoint_step or 0) >= 4096, what="the second checkpoint")
    os.kill(worker.pid, signal.SIGINT)
    out, _ = worker.communicate(timeout=120)
    assert worker.returncode == 0, out
    after = out[out.index("stopping: checkpointing running jobs"):]  # stamped, like every line fa work prints
    assert "job 1 released" in after and "ETA: no live worker" in after, out  # the stopping workers are not counted
    released = job_row(db)
    assert released.status == "queued" and released.lease_owner is None and released.attempts == 0
    assert released.checkpoint_step >= 4096
    store = open_store(db)
    with store.write() as conn:  # truncate the newest checkpoint: the resume must fall back
        newest, older = conn.execute(select(Checkpoint.id, Checkpoint.blob, Checkpoint.timestep)
                                     .order_by(Checkpoint.timestep.desc())).all()
        conn.execute(update(Checkpoint).where(Checkpoint.id == newest.id).values(blob=newest.blob[:100]))
    finished = run_fa("work", "--db", db, "--workers", "1", "--exit-when-empty", *FAST_LEASE)
    assert finished.returncode == 0, finished.stdout + finished.stderr
    # The log names the checkpoint skipped and the one actually used.
    assert (f"job 1: checkpoint of job 1 at step {newest.timestep} is corrupt (checksum mismatch) (dropped); "
            f"resuming from the checkpoint at step {older.timestep}") in " ".join(finished.stdout.split())
    with open_store(db).read() as conn:  # and so does the attempt's own log
        last_log = conn.execute(select(Attempt.log).order_by(Attempt.id.desc())).scalars().first()
    assert f"(dropped); resuming from the checkpoint at step {older.timestep}" in last_log
    done = job_row(db)
    assert done.status == "done" and done.steps_done == 8192
    assert eval_steps(db) == [2048, 4096, 6144, 8192]


def test_stop_after_ends_the_sitting_by_itself_as_ctrl_c_would(tmp_path: Path, sqlite_url: str) -> None:
    db = sqlite_url
    plan(tmp_path, db, timesteps=1_000_000)  # far more than 20 s of training
    worker = start_worker(db, "--stop-after", "20s")
    out, _ = worker.communicate(timeout=300)
    assert worker.returncode == 0, out
    after = out[out.index("stopping (--stop-after 0m20s reached): checkpointing running jobs"):]
    assert "job 1 released" in after, out
    released = job_row(db)
    assert released.status == "queued" and released.lease_owner is None and released.attempts == 0
    with open_store(db).read() as conn:
        assert conn.execute(select(Attempt.outcome)).scalars().all() == ["released"]


def test_cancel_stops_a_running_job_at_a_checkpoint(tmp_path: Path, sqlite_url: str) -> None:
    db = sqlite_url
    plan(tmp_path, db, timesteps=32768)
    worker = start_worker(db, "--exit-when-empty")
    wait_for(lambda: job_row(db).status == "running" and job_row(db).steps_done > 0, what="the job to run")
    assert run_fa("cancel", "1", "--db", db).returncode == 0
    out, _ = worker.communicate(timeout=120)
    assert worker.returncode == 0, out
    cancelled = job_row(db)
    assert cancelled.status == "cancelled" and cancelled.steps_done < 32768
    assert cancelled.checkpoint_step is not None


def test_always_failing_job_is_failed_after_max_attempts(tmp_path: Path, sqlite_url: str) -> None:
    db = sqlite_url
    spec = write_spec(tmp_path / "spec.toml")
    assert run_fa("plan", str(spec), "--db", db).returncode == 0
    # fa plan refuses what SB3 would refuse, so break the stored config the way a hand edit (or an
    # older fa) could: SB3 refuses batch_size 1 when PPO is built, on every attempt.
    store = open_store(db)
    with store.write() as conn:
        config = conn.execute(select(Job.config)).scalar_one()
        config["ppo"]["batch_size"] = 1
        conn.execute(update(Job).values(config=config))
    # A narrow console (as rich assumes for a pipe or a log file): each event is still one whole line.
    result = run_fa("work", "--db", db, "--workers", "1", "--exit-when-empty", env={"COLUMNS": "40"})
    assert result.returncode == 0, result.stdout + result.stderr
    starts = [line for line in result.stdout.splitlines() if "worker 0: job 1 (" in line]
    assert len(starts) == 3 and all(line.endswith(f"attempt {n}") for n, line in enumerate(starts, 1)), result.stdout
    assert all(re.match(r"\d{4}-\d\d-\d\d \d\d:\d\d:\d\d worker 0: job 1 \(", line) for line in starts)  # stamped
    failed = job_row(db)
    assert failed.status == "failed" and failed.attempts == 3 and "batch_size" in failed.error
    with store.read() as conn:
        attempts = conn.execute(select(Attempt.attempt, Attempt.outcome, Attempt.log).order_by(Attempt.id)).all()
    # every attempt is recorded, with the traceback in its log
    assert [(a.attempt, a.outcome) for a in attempts] == [(1, "failed"), (2, "failed"), (3, "failed")]
    assert all("Traceback" in a.log and "batch_size" in a.log for a in attempts)
    status = run_fa("status", "--db", db)
    assert "failed" in status.stdout and "fa retry --failed" in status.stdout


def test_every_command_on_postgresql(tmp_path: Path, pg_url: str) -> None:
    plan(tmp_path, pg_url, timesteps=1024, arch='["mlp", "frame_attention"]', stack=2)
    again = run_fa("plan", str(tmp_path / "spec.toml"), "--db", pg_url)
    row = [line for line in again.stdout.splitlines() if "tiny" in line][0].split("│")
    assert (row[2].strip(), row[3].strip()) == ("0", "2")  # planning twice adds nothing
    worked = run_fa("work", "--db", pg_url, "--workers", "2", "--exit-when-empty")
    assert worked.returncode == 0, worked.stdout + worked.stderr
    assert eval_steps(pg_url, 1) == [256, 512, 768, 1024] and eval_steps(pg_url, 2) == [256, 512, 768, 1024]
    status = run_fa("status", "--db", pg_url, "--json")
    assert status.returncode == 0 and json.loads(status.stdout)["totals"] == {
        "queued": 0, "running": 0, "done": 2, "failed": 0, "cancelled": 0}
    report = run_fa("report", "--db", pg_url, "--out", str(tmp_path / "report"))
    assert report.returncode == 0, report.stderr
    cost = json.loads((tmp_path / "report" / "summary.json").read_text())["compute"]
    assert [(g["arch"], g["done"], g["attempts"]) for g in cost["groups"]] == [
        ("mlp", 1, {"done": 1}), ("frame_attention", 1, {"done": 1})]
    assert cost["worker_hours"] > 0 and 0 < cost["busy_wall_hours"] <= cost["worker_hours"]
    video = run_fa("render-policy", "2", "--db", pg_url, "--out", str(tmp_path / "fa.mp4"), "--max-steps", "10")
    assert video.returncode == 0 and (tmp_path / "fa.mp4").stat().st_size > 0
    # a second seed queues two more jobs; cancel, retry and prioritize act on them and leave the done ones alone
    assert run_fa("plan", str(tmp_path / "spec.toml"), "--seeds", "2", "--db", pg_url).returncode == 0
    cancelled = run_fa("cancel", "--where", "arch=mlp", "--db", pg_url)
    assert cancelled.returncode == 0 and "cancelled 1 queued job(s); asked 0 running" in cancelled.stdout
    assert [(r.arch, r.seed, r.status) for r in jobs(pg_url)] == [
        ("mlp", 0, "done"), ("frame_attention", 0, "done"), ("mlp", 1, "cancelled"), ("frame_attention", 1, "queued")]
    retried = run_fa("retry", "3", "--db", pg_url)
    assert retried.returncode == 0 and "queued 1 job(s) again" in retried.stdout
    reordered = run_fa("prioritize", "--where", "seed=1", "--where", "seed=0", "--priority", "5", "--db", pg_url)
    assert reordered.returncode == 0 and "on 2 unfinished" in reordered.stdout
    assert [(r.status, r.priority, r.attempts) for r in jobs(pg_url)] == [
        ("done", 0, 1), ("done", 0, 1), ("queued", 5, 0), ("queued", 5, 0)]


def test_checkpoint_minutes_bounds_the_loss_between_far_apart_eval_points(tmp_path: Path, sqlite_url: str) -> None:
    db = sqlite_url
    path = write_spec(tmp_path / "spec.toml", timesteps=8192)
    path.write_text(path.read_text().replace("eval_points = 2", "eval_points = 1"))  # one eval, at the end
    assert run_fa("plan", str(path), "--db", db).returncode == 0
    worker = start_worker(db, "--checkpoint-minutes", "0")  # a checkpoint at every rollout boundary
    wait_for(lambda: (job_row(db).checkpoint_step or 0) >= 1024, what="a time-based checkpoint")
    os.killpg(worker.pid, signal.SIGKILL)
    worker.wait()
    assert eval_steps(db) == []  # checkpoints without evaluations
    time.sleep(3.5)
    resumed = run_fa("work", "--db", db, "--workers", "1", "--exit-when-empty", *FAST_LEASE)
    assert resumed.returncode == 0 and "resuming from step" in resumed.stdout
    done = job_row(db)
    assert done.status == "done" and done.steps_done == 8192 and done.attempts == 2
    assert eval_steps(db) == [8192]


def test_second_signal_exits_at_once_and_lease_expiry_covers_the_rest(tmp_path: Path, sqlite_url: str) -> None:
    db = sqlite_url
    plan(tmp_path, db, timesteps=32768)
    worker = start_worker(db)
    wait_for(lambda: job_row(db).status == "running" and job_row(db).steps_done > 0, what="the job to run")
    os.kill(worker.pid, signal.SIGINT)
    time.sleep(0.3)  # two signals sent at once merge into one; a person presses Ctrl-C twice
    os.kill(worker.pid, signal.SIGINT)
    started = time.monotonic()
    worker.wait(timeout=30)
    assert worker.returncode == 130 and time.monotonic() - started < 10
    # Released if its worker got there first, else still "running" until its lease expires.
    assert job_row(db).status in ("queued", "running")
    time.sleep(3.5)
    resumed = run_fa("work", "--db", db, "--workers", "1", "--exit-when-empty", *FAST_LEASE)
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    done = job_row(db)
    assert done.status == "done" and done.steps_done == 32768


def test_a_worker_process_killed_under_fa_work_is_named_on_stderr(tmp_path: Path, sqlite_url: str) -> None:
    db = sqlite_url
    plan(tmp_path, db, timesteps=32768)
    worker = subprocess.Popen(
        [*FA, "work", "--db", db, "--workers", "1", *FAST_LEASE],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )
    try:
        wait_for(lambda: job_row(db).status == "running" and job_row(db).steps_done > 0, what="the job to run")
        children = subprocess.run(["pgrep", "-P", str(worker.pid)], capture_output=True, text=True).stdout.split()
        spawned = [int(pid) for pid in children
                   if "spawn_main" in Path(f"/proc/{pid}/cmdline").read_text(errors="replace")]
        assert len(spawned) == 1, children  # the one worker process (not the resource tracker)
        os.kill(spawned[0], signal.SIGKILL)  # the worker dies without a word; fa work itself lives
        output, errors = worker.communicate(timeout=120)
    finally:
        if worker.poll() is None:
            os.killpg(worker.pid, signal.SIGKILL)
            worker.wait()
    assert worker.returncode == 1, output + errors
    lines = [line for line in errors.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: worker 0 was killed by SIGKILL before saying why"), errors
    assert job_row(db).status == "running"  # its lease, not fa work, gives the job back

"""Infrastructure faults, for real: a full disk (a tiny tmpfs), a PostgreSQL server that
is stopped, a database deleted under a worker, read-only files and mounts, a lease left by a kill,
concurrent schema creation and ``fa backup``. No mock of the database anywhere.

Mounting (tmpfs, a read-only bind mount) and ``chattr +i`` need root; those tests skip without it.
Every worker started here runs in its own session and is killed by its process group at the end.
"""

from __future__ import annotations

import contextlib
import functools
import os
import re
import signal
import sqlite3
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from sqlalchemy import select, update

from fa_cli.db.engine import open_store
from fa_cli.db.models import Attempt, Job, Metric

from conftest import FA, REPO, job_row, run_fa, write_spec
from conftest import wait_for as _wait_for
from pg_server import PrivateServer, free_port, start_private_server

pytestmark = pytest.mark.slow  # real faults: a private PostgreSQL stopped and made read-only, full disks, immutable files

# The database may be mid-fault while a test polls it: an error there counts as "not yet".
wait_for = functools.partial(_wait_for, tolerate_errors=True)

FAST_LEASE = ["--lease-seconds", "3", "--heartbeat-seconds", "0.5"]
ROOT = os.geteuid() == 0


# --- helpers ------------------------------------------------------------------------------------


class Worker:
    """A real `fa work` in its own session, its output in a file we can poll."""

    def __init__(self, db: str, *extra: str, log: Path):
        self.log = log
        self.err = log.with_suffix(".err")
        with open(log, "w") as out, open(self.err, "w") as err:
            self.proc = subprocess.Popen(
                [*FA, "work", "--db", db, "--workers", "1", *extra],
                cwd=log.parent, stdout=out, stderr=err, text=True, start_new_session=True,
                env={**os.environ, "COLUMNS": "200"},
            )

    def output(self) -> str:
        return self.log.read_text()

    def stderr(self) -> str:
        return self.err.read_text()

    def wait(self, timeout: float = 300) -> int:
        return self.proc.wait(timeout=timeout)

    def kill(self) -> None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, signal.SIGKILL)
        with contextlib.suppress(Exception):
            self.proc.wait(timeout=30)


@pytest.fixture
def workers() -> Iterator[list[Worker]]:
    started: list[Worker] = []
    yield started
    for worker in started:  # never leave a worker (or its spawned children) behind
        worker.kill()






def attempt_outcomes(db: str, job_id: int = 1) -> list[str | None]:
    store = open_store(db, create=False)
    try:
        with store.read() as conn:
            return list(conn.execute(select(Attempt.outcome).where(Attempt.job_id == job_id).order_by(Attempt.id)).scalars())
    finally:
        store.dispose()


def plan(tmp_path: Path, db: str, timesteps: int = 2048) -> None:
    path = write_spec(tmp_path / "spec.toml", timesteps=timesteps)
    path.write_text(path.read_text().replace("eval_points = 2", "eval_points = 4"))
    result = run_fa("plan", str(path), "--db", db)
    assert result.returncode == 0, result.stderr


def one_error_line(stderr: str) -> str:
    assert "Traceback" not in stderr, stderr
    lines = [line for line in stderr.splitlines() if line.startswith("error:")]
    assert len(lines) == 1, stderr
    return lines[0]


@pytest.fixture
def tiny_disk(tmp_path: Path) -> Iterator[Path]:
    """A 24 MB tmpfs: a disk that fills up for real."""
    if not ROOT:
        pytest.skip("mounting a tmpfs needs root")
    where = tmp_path / "disk"
    where.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=24m", "tmpfs", str(where)]).returncode != 0:
        pytest.skip("cannot mount a tmpfs here")
    try:
        yield where
    finally:
        unmount(where)


def unmount(where: Path) -> None:
    """Unmount, retrying while a just-killed process still holds a file there."""
    for _ in range(50):
        if subprocess.run(["umount", str(where)], capture_output=True).returncode == 0:
            return
        time.sleep(0.2)


def fill(disk: Path) -> Path:
    """Fill the disk to the last byte (unbuffered writes, smaller and smaller)."""
    filler = disk / "filler"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
    try:
        for size in (1 << 20, 1 << 16, 4096, 512, 1):
            with contextlib.suppress(OSError):
                while True:
                    os.write(fd, b"\0" * size)
    finally:
        os.close(fd)
    return filler


# --- disk full ----------------------------------------------------------------------------------


def test_disk_full_costs_no_attempt_and_the_job_finishes_once_space_is_back(tmp_path: Path, tiny_disk: Path, workers) -> None:
    db = f"sqlite:///{tiny_disk / 'runs.sqlite'}"
    plan(tmp_path, db)
    worker = Worker(db, *FAST_LEASE, "--exit-when-empty", "--fault-patience", "300", log=tmp_path / "work.log")
    workers.append(worker)
    wait_for(lambda: (job_row(db).checkpoint_step or 0) >= 512, what="the first checkpoint")
    fill(tiny_disk)
    wait_for(lambda: "database fault" in worker.output(), timeout=180, what="the worker to meet the full disk")
    time.sleep(3)  # a few retries on the full disk
    row = job_row(db)
    assert row.status in ("queued", "running") and row.attempts <= 1 and row.error is None, (row.status, row.attempts)
    (tiny_disk / "filler").unlink()
    assert worker.wait() == 0, worker.output() + worker.stderr()
    row = job_row(db)
    assert (row.status, row.attempts, row.steps_done, row.error) == ("done", 1, 2048, None), worker.output()
    assert "released" in attempt_outcomes(db), attempt_outcomes(db)  # the attempt the full disk cut short
    assert "or disk is full" in worker.output()
    assert "Traceback" not in worker.stderr()
    assert not list(tiny_disk.glob(".runs.sqlite.fa-reserve-*"))


def test_disk_that_stays_full_stops_the_worker_with_one_line_and_the_job_queued(tmp_path: Path, tiny_disk: Path, workers) -> None:
    db = f"sqlite:///{tiny_disk / 'runs.sqlite'}"
    plan(tmp_path, db)
    worker = Worker(db, *FAST_LEASE, "--exit-when-empty", "--fault-patience", "6", log=tmp_path / "work.log")
    workers.append(worker)
    wait_for(lambda: (job_row(db).checkpoint_step or 0) >= 512, what="the first checkpoint")
    fill(tiny_disk)
    assert worker.wait() == 1, worker.output() + worker.stderr()
    line = one_error_line(worker.stderr())
    assert "stayed unusable" in line and ("disk is full" in line or "No space left" in line), line
    assert "no job of this worker is left running" in line or "back in the queue" in line, line
    row = job_row(db)  # the worker's reserve file gave the release its room
    assert row.status == "queued" and row.attempts == 0 and row.error is None, (row.status, row.attempts, row.error)
    assert not list(tiny_disk.glob(".runs.sqlite.fa-reserve-*"))  # and went with the worker


def test_sqlite_made_immutable_mid_run_costs_no_attempt_and_the_worker_stops_in_one_line(tmp_path: Path, workers) -> None:
    if not ROOT:
        pytest.skip("chattr +i needs root")
    path = tmp_path / "runs.sqlite"
    db = f"sqlite:///{path}"
    plan(tmp_path, db, timesteps=8192)
    worker = Worker(db, *FAST_LEASE, "--exit-when-empty", "--fault-patience", "5", log=tmp_path / "work.log")
    workers.append(worker)
    wait_for(lambda: (job_row(db).checkpoint_step or 0) >= 512, what="the first checkpoint")
    files = [str(p) for p in sorted(tmp_path.glob("runs.sqlite*"))]
    subprocess.run(["chattr", "+i", *files], check=True)
    try:
        assert worker.wait(timeout=180) == 1, worker.output() + worker.stderr()
        line = one_error_line(worker.stderr())
        assert "stayed unusable" in line and "job 1" in line, line
    finally:
        subprocess.run(["chattr", "-i", *files], check=True)
    row = job_row(db)
    assert row.error is None and row.status in ("queued", "running") and row.attempts <= 1, (row.status, row.attempts)
    assert "database fault" in worker.output()


# --- PostgreSQL stopped under a worker ------------------------------------------------------------


@pytest.fixture
def private_pg() -> Iterator[PrivateServer]:
    try:
        server = start_private_server()
    except RuntimeError as exc:
        pytest.skip(str(exc))
    try:
        yield server
    finally:
        server.remove()


def test_postgresql_stopped_mid_run_costs_no_attempt_and_the_worker_resumes(tmp_path: Path, private_pg, workers) -> None:
    db = private_pg.url
    plan(tmp_path, db)
    worker = Worker(db, *FAST_LEASE, "--exit-when-empty", "--fault-patience", "300", log=tmp_path / "work.log")
    workers.append(worker)
    wait_for(lambda: (job_row(db).checkpoint_step or 0) >= 512, what="the first checkpoint")
    private_pg.stop()
    wait_for(lambda: "database fault" in worker.output(), timeout=120, what="the worker to meet the stopped server")
    time.sleep(4)  # the lease (3 s) runs out while the server is down
    assert worker.proc.poll() is None, worker.output() + worker.stderr()
    private_pg.start()
    assert worker.wait() == 0, worker.output() + worker.stderr()
    row = job_row(db)
    assert (row.status, row.attempts, row.steps_done, row.error) == ("done", 1, 2048, None), worker.output()
    assert "Traceback" not in worker.stderr()


def test_postgresql_made_read_only_mid_run_costs_no_attempt(tmp_path: Path, private_pg, workers) -> None:
    db = private_pg.url
    plan(tmp_path, db)
    worker = Worker(db, *FAST_LEASE, "--exit-when-empty", "--fault-patience", "300", log=tmp_path / "work.log")
    workers.append(worker)
    wait_for(lambda: (job_row(db).checkpoint_step or 0) >= 512, what="the first checkpoint")
    private_pg.sql("ALTER SYSTEM SET default_transaction_read_only = on", "SELECT pg_reload_conf()")
    wait_for(lambda: "read-only transaction" in worker.output(), timeout=120, what="the worker to meet the read-only server")
    time.sleep(2)
    row = job_row(db)
    assert row.status in ("queued", "running") and row.attempts <= 1 and row.error is None, (row.status, row.attempts)
    private_pg.sql("SET default_transaction_read_only = off", "ALTER SYSTEM RESET default_transaction_read_only",
                   "SELECT pg_reload_conf()")
    assert worker.wait() == 0, worker.output() + worker.stderr()
    row = job_row(db)
    assert (row.status, row.attempts, row.steps_done, row.error) == ("done", 1, 2048, None), worker.output()
    assert "Traceback" not in worker.stderr()


def test_postgresql_that_stays_down_stops_the_worker_with_one_line(tmp_path: Path, private_pg, workers) -> None:
    db = private_pg.url
    plan(tmp_path, db)
    worker = Worker(db, *FAST_LEASE, "--fault-patience", "5", log=tmp_path / "work.log")
    workers.append(worker)
    wait_for(lambda: job_row(db).status == "running", what="the claim")
    private_pg.stop()
    assert worker.wait(timeout=120) == 1, worker.output() + worker.stderr()
    line = one_error_line(worker.stderr())
    assert "stayed unusable" in line and "job 1" in line, line  # and what became of the job


# --- the database deleted under a worker ----------------------------------------------------------


def test_database_deleted_mid_run_stops_the_worker_with_an_error(tmp_path: Path, workers) -> None:
    path = tmp_path / "runs.sqlite"
    db = f"sqlite:///{path}"
    plan(tmp_path, db, timesteps=8192)
    worker = Worker(db, *FAST_LEASE, "--exit-when-empty", log=tmp_path / "work.log")
    workers.append(worker)
    wait_for(lambda: (job_row(db).checkpoint_step or 0) >= 512, what="the first checkpoint")
    for file in tmp_path.glob("runs.sqlite*"):
        file.unlink()
    assert worker.wait(timeout=120) == 1, worker.output() + worker.stderr()
    line = one_error_line(worker.stderr())
    assert "was deleted" in line, line
    assert " done" not in worker.output(), worker.output()
    assert not path.exists()  # and nothing created a fresh, empty one in its place


def test_wal_deleted_mid_run_stops_the_worker_before_it_says_done(tmp_path: Path, workers) -> None:
    """Only -wal and -shm deleted under a running worker: its commits go on into a file no other
    process sees, so it must stop in one line instead of calling the job done; the next worker
    trains the job from what the database file holds, to exactly its budget."""
    path = tmp_path / "runs.sqlite"
    db = f"sqlite:///{path}"
    plan(tmp_path, db, timesteps=8192)
    worker = Worker(db, *FAST_LEASE, "--exit-when-empty", log=tmp_path / "work.log")
    workers.append(worker)
    wait_for(lambda: (job_row(db).checkpoint_step or 0) >= 512, what="the first checkpoint")
    for suffix in ("-wal", "-shm"):
        Path(f"{path}{suffix}").unlink()
    assert worker.wait(timeout=180) == 1, worker.output() + worker.stderr()
    line = one_error_line(worker.stderr())
    assert "runs.sqlite-wal" in line and "deleted or replaced" in line, line
    assert " done" not in worker.output(), worker.output()
    again = run_fa("work", "--db", db, "--workers", "1", *FAST_LEASE, "--exit-when-empty", timeout=300)
    assert again.returncode == 0, again.stdout + again.stderr
    row = job_row(db)
    assert (row.status, row.steps_done) == ("done", 8192), again.stdout
    with open_store(db).read() as conn:
        steps = conn.execute(select(Metric.timestep).where(Metric.job_id == 1, Metric.kind == "eval")
                             .order_by(Metric.timestep)).scalars().all()
    assert steps == [2048, 4096, 6144, 8192]  # each eval point once


# --- a lease left behind by a kill -----------------------------------------------------------------


def test_a_killed_workers_job_is_resumed_at_once_by_the_next_worker(tmp_path: Path, workers) -> None:
    """kill -9, then `fa work --max-jobs 1` at once: the holder's PID is gone, so its lease (an hour
    long) is not waited out, and the job resumes from its checkpoint as attempt 2."""
    db = f"sqlite:///{tmp_path / 'runs.sqlite'}"
    plan(tmp_path, db)
    lease = ["--lease-seconds", "3600", "--heartbeat-seconds", "0.5"]
    first = Worker(db, *lease, log=tmp_path / "first.log")
    workers.append(first)
    wait_for(lambda: (job_row(db).checkpoint_step or 0) > 0, what="the first checkpoint")
    holder = job_row(db).lease_owner
    first.kill()
    status = run_fa("status", "--db", db)
    assert "presumed dead" in status.stdout and "is gone" in status.stdout, status.stdout
    again = run_fa("work", "--db", db, "--workers", "1", *lease, "--max-jobs", "1", "--exit-when-empty", timeout=300)
    assert again.returncode == 0, again.stderr
    row = job_row(db)
    assert (row.status, row.attempts, row.steps_done) == ("done", 2, 2048), again.stdout
    with open_store(db).read() as conn:
        attempts = conn.execute(select(Attempt.owner, Attempt.outcome, Attempt.start_step).order_by(Attempt.id)).all()
    assert [(a.owner, a.outcome) for a in attempts] == [(holder, "lost"), (attempts[1].owner, "done")]
    assert attempts[1].start_step > 0  # resumed, not started over


def test_exit_when_empty_waits_for_a_holder_it_cannot_judge(tmp_path: Path, workers) -> None:
    """A holder on another host, outside Slurm: fa cannot prove it dead, so it waits for the lease."""
    db = f"sqlite:///{tmp_path / 'runs.sqlite'}"
    plan(tmp_path, db)
    lease = ["--lease-seconds", "40", "--heartbeat-seconds", "0.5"]
    first = Worker(db, *lease, log=tmp_path / "first.log")
    workers.append(first)
    wait_for(lambda: job_row(db).status == "running" and job_row(db).steps_done > 0, what="the job to run")
    first.kill()
    # The lease is moved to a holder elsewhere by hand, not waited out: no timing depends on the load.
    with open_store(db).write() as conn:
        conn.execute(update(Job).where(Job.id == 1).values(lease_owner="elsewhere/4242:17"))
    set_lease_expiry(db, seconds_from_now=3600)
    quick = run_fa("work", "--db", db, "--workers", "1", *lease, "--exit-when-empty", "--no-wait", timeout=120)
    assert quick.returncode == 0, quick.stderr
    assert "job 1 is held by elsewhere/4242:17;" in quick.stdout, quick.stdout
    left = re.search(r"claimable in (\d+)s", quick.stdout)
    assert left and 3000 < int(left.group(1)) <= 3600, quick.stdout  # the lease as moved, less the start-up
    assert job_row(db).status == "running"  # --no-wait took nothing
    patient = Worker(db, *lease, "--exit-when-empty", log=tmp_path / "patient.log")
    workers.append(patient)
    wait_for(lambda: "waiting: job 1 is held by" in patient.output(), what="the patient worker to wait")
    set_lease_expiry(db, seconds_from_now=-1)  # the lease runs out: the waiting worker must take the job
    assert patient.wait(timeout=300) == 0, patient.stderr()
    row = job_row(db)
    assert (row.status, row.attempts, row.steps_done) == ("done", 2, 2048), patient.output()


def test_a_clean_exit_leaves_no_wal_behind(tmp_path: Path) -> None:
    path = tmp_path / "runs.sqlite"
    plan(tmp_path, f"sqlite:///{path}", timesteps=512)
    done = run_fa("work", "--db", f"sqlite:///{path}", "--workers", "1", "--exit-when-empty", timeout=300)
    assert done.returncode == 0, done.stderr
    assert not Path(f"{path}-wal").exists(), "a clean fa work leaves its WAL checkpointed and removed"
    assert job_row(f"sqlite:///{path}").status == "done"


def _worker_processes(pid: int) -> list[int]:
    """fa work's worker processes (multiprocessing's spawned children, not its resource tracker)."""
    children = [int(p) for p in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    found = []
    for child in children:
        with contextlib.suppress(OSError):
            if b"spawn_main" in Path(f"/proc/{child}/cmdline").read_bytes():
                found.append(child)
    return found


def test_ctrl_c_while_the_workers_start_stops_quietly(tmp_path: Path, workers) -> None:
    """A terminal's Ctrl-C reaches the whole process group, workers still importing torch included."""
    db = f"sqlite:///{tmp_path / 'runs.sqlite'}"
    plan(tmp_path, db)
    worker = Worker(db, log=tmp_path / "work.log")
    workers.append(worker)
    wait_for(lambda: _worker_processes(worker.proc.pid), timeout=60, what="the worker process to start")
    os.killpg(worker.proc.pid, signal.SIGINT)
    assert worker.wait(timeout=120) == 0, worker.stderr()
    assert "Traceback" not in worker.stderr() and "Process fa-worker" not in worker.stderr(), worker.stderr()
    assert job_row(db).status == "queued"


def set_lease_expiry(db: str, *, seconds_from_now: float) -> None:
    from fa_cli.db.models import db_epoch

    with open_store(db).write() as conn:
        conn.execute(update(Job).where(Job.id == 1).values(lease_expires_at=db_epoch() + seconds_from_now))


# --- read-only databases, a 0-byte file, --dry-run --------------------------------------------------


def digest(path: Path) -> str:
    import hashlib

    return hashlib.sha256(path.read_bytes()).hexdigest()


def planned_db(tmp_path: Path, folder: Path) -> Path:
    folder.mkdir(exist_ok=True)
    path = folder / "runs.sqlite"
    plan(tmp_path, f"sqlite:///{path}")
    assert not Path(f"{path}-wal").exists()  # a clean close leaves no WAL behind
    return path


def check_reads_work_and_writes_say_read_only(tmp_path: Path, path: Path) -> None:
    db = f"sqlite:///{path}"
    before = digest(path)
    status = run_fa("status", "--db", db)
    assert status.returncode == 0 and "queued" in status.stdout, status.stderr
    board = run_fa("tensorboard", "--db", db, "--out", str(tmp_path / "tb"))
    assert board.returncode == 0, board.stderr
    for args in (["plan", str(tmp_path / "spec.toml")], ["cancel", "1"], ["retry", "1"], ["work", "--exit-when-empty"]):
        result = run_fa(*args, "--db", db)
        assert result.returncode == 1, (args, result.stdout, result.stderr)
        assert "is read-only" in one_error_line(result.stderr), (args, result.stderr)
    assert digest(path) == before  # nothing stored changed


def test_immutable_database_reads_and_refuses_writes_in_one_line(tmp_path: Path) -> None:
    if not ROOT:
        pytest.skip("chattr +i needs root")
    path = planned_db(tmp_path, tmp_path / "db")
    subprocess.run(["chattr", "+i", str(path)], check=True)
    try:
        check_reads_work_and_writes_say_read_only(tmp_path, path)
    finally:
        subprocess.run(["chattr", "-i", str(path)], check=True)


def test_database_on_a_read_only_mount_reads_and_refuses_writes_in_one_line(tmp_path: Path) -> None:
    if not ROOT:
        pytest.skip("a read-only bind mount needs root")
    planned_db(tmp_path, tmp_path / "db")
    mount = tmp_path / "ro"
    mount.mkdir()
    subprocess.run(["mount", "--bind", str(tmp_path / "db"), str(mount)], check=True)
    try:
        subprocess.run(["mount", "-o", "remount,bind,ro", str(mount)], check=True)
        check_reads_work_and_writes_say_read_only(tmp_path, mount / "runs.sqlite")
        fresh = run_fa("plan", str(tmp_path / "spec.toml"), "--db", str(mount / "new.sqlite"))
        assert fresh.returncode == 1 and "cannot create database" in one_error_line(fresh.stderr), fresh.stderr
    finally:
        unmount(mount)


def test_reading_commands_leave_a_zero_byte_file_alone(tmp_path: Path) -> None:
    path = tmp_path / "empty.sqlite"
    path.touch()
    for args in (["status"], ["tensorboard", "--out", str(tmp_path / "tb")], ["report", "--out", str(tmp_path / "rep")]):
        result = run_fa(*args, "--db", str(path))
        assert result.returncode != 0 and "is empty" in one_error_line(result.stderr), (args, result.stderr)
        assert path.stat().st_size == 0, args
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith("empty")) == ["empty.sqlite"]


def test_dry_run_against_an_unreachable_database_fails_instead_of_counting_against_none(tmp_path: Path) -> None:
    spec = write_spec(tmp_path / "spec.toml")
    gone = run_fa("plan", str(spec), "--dry-run", "--db", f"postgresql+psycopg://postgres@127.0.0.1:{free_port()}/nothing")
    assert gone.returncode == 1 and "cannot open database" in one_error_line(gone.stderr), gone.stdout + gone.stderr
    missing = tmp_path / "not-yet.sqlite"
    fresh = run_fa("plan", str(spec), "--dry-run", "--db", str(missing))
    assert fresh.returncode == 0 and "no database at" in " ".join(fresh.stdout.split()), fresh.stdout + fresh.stderr
    assert not missing.exists()


# --- concurrent schema creation ------------------------------------------------------------------


def test_four_concurrent_plans_on_a_fresh_database_all_succeed(tmp_path: Path, db_url: str) -> None:
    spec = write_spec(tmp_path / "spec.toml")
    spec.write_text(spec.read_text().replace("seeds = [0]", "seeds = [0, 1, 2]"))
    env = {**os.environ, "COLUMNS": "200"}
    procs = [
        subprocess.Popen([*FA, "plan", str(spec), "--db", db_url], cwd=REPO, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env=env)
        for _ in range(4)
    ]
    try:
        results = [(p.wait(timeout=300), *p.communicate()) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    assert all(rc == 0 for rc, _, _ in results), results
    store = open_store(db_url, create=False)
    try:
        with store.read() as conn:
            assert conn.exec_driver_sql("SELECT count(*) FROM jobs").scalar() == 3
            assert conn.exec_driver_sql("SELECT count(*) FROM alembic_version").scalar() == 1
    finally:
        store.dispose()


# --- fa backup -------------------------------------------------------------------------------------


def test_backup_copies_a_live_database_with_its_wal_where_cp_loses_it(tmp_path: Path) -> None:
    path = planned_db(tmp_path, tmp_path / "db")
    live = sqlite3.connect(path, isolation_level=None)  # a writer that keeps its changes in the WAL
    live.execute("PRAGMA journal_mode=WAL")
    live.execute("PRAGMA wal_autocheckpoint=0")
    live.execute("UPDATE jobs SET priority = 7")
    try:
        assert Path(f"{path}-wal").stat().st_size > 0
        # The unsafe way, the main file only (in another process: closing a file this process has open
        # in SQLite would drop the live connection's locks).
        subprocess.run(["cp", str(path), str(tmp_path / "cp.sqlite")], check=True)
        copied = sqlite3.connect(tmp_path / "cp.sqlite")
        assert copied.execute("SELECT max(priority) FROM jobs").fetchone()[0] == 0  # what cp loses
        copied.close()
        dest = tmp_path / "backup.sqlite"
        result = run_fa("backup", str(dest), "--db", str(path))
        assert result.returncode == 0, result.stderr
        copy = sqlite3.connect(dest)
        assert copy.execute("SELECT min(priority), count(*) FROM jobs").fetchone() == (7, 1)
        copy.close()
        status = run_fa("status", "--db", str(dest))
        assert status.returncode == 0, status.stderr
        again = run_fa("backup", str(dest), "--db", str(path))  # never over an existing file
        assert again.returncode == 2 and "exists" in one_error_line(again.stderr), again.stderr
    finally:
        live.close()


def test_backup_of_postgresql_is_one_line_of_pg_dump_advice(tmp_path: Path, pg_url: str) -> None:
    result = run_fa("backup", str(tmp_path / "x.dump"), "--db", pg_url)
    assert result.returncode == 2 and "pg_dump --format=custom" in one_error_line(result.stderr), result.stderr
    assert not (tmp_path / "x.dump").exists()

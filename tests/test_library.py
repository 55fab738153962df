"""fa as a library: plan a tiny spec, train it and load a DataFrame from Python, without the CLI."""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

import fa_cli
from conftest import REPO, write_spec


def test_plan_run_and_results_from_python(tmp_path: Path) -> None:
    spec = write_spec(tmp_path / "spec.toml", timesteps=512)  # two rollouts of 256 steps, an eval after each
    db = str(tmp_path / "runs.sqlite")
    dry = fa_cli.plan(spec, db, dry_run=True)
    assert dry.phases == ["tiny"] and dry.result.added["tiny"] == 1 and not Path(db).exists()
    planned = fa_cli.plan(spec, db)
    assert planned.target == f"sqlite:///{db}" and planned.result.added["tiny"] == 1
    assert fa_cli.plan(spec, db).result.existing["tiny"] == 1  # idempotent

    done = fa_cli.run_job(db)
    assert done == fa_cli.JobResult(job_id=1, outcome="done")
    assert fa_cli.run_job(db) is None  # nothing left to claim

    frame = fa_cli.results(db)
    assert list(frame["job_id"].unique()) == [1] and set(frame["status"]) == {"done"}
    assert list(frame["timestep"]) == [256, 512] and frame["value"].notna().all()
    assert {"env_id", "arch", "frame_stack", "noise_type", "noise_dims", "seed", "budget"} <= set(frame.columns)
    store = fa_cli.open_store(db, create=False)
    try:
        assert store.url == f"sqlite:///{db}"
    finally:
        store.dispose()


def test_results_name_the_rows_they_leave_out(tmp_path: Path) -> None:
    spec = write_spec(tmp_path / "spec.toml", timesteps=512)
    spec.write_text(spec.read_text().replace("seeds = [0]", "seeds = [0, 1]"))
    db = str(tmp_path / "runs.sqlite")
    fa_cli.plan(spec, db)
    assert fa_cli.run_job(db) == fa_cli.JobResult(job_id=1, outcome="done")
    with sqlite3.connect(db) as conn:  # a hand edit: not a number
        conn.execute("UPDATE jobs SET steps_done = 'abc' WHERE id = 2")
    with pytest.warns(UserWarning, match=r"^skipped job 2: steps_done 'abc' is not an integer$"):
        frame = fa_cli.results(db)
    assert list(frame["job_id"].unique()) == [1]
    assert frame.attrs["skipped_rows"] == ["job 2: steps_done 'abc' is not an integer"]


def test_run_job_records_a_failure_and_returns_it(tmp_path: Path) -> None:
    spec = write_spec(tmp_path / "spec.toml", timesteps=256)
    db = str(tmp_path / "runs.sqlite")
    fa_cli.plan(spec, db)
    store = fa_cli.open_store(db)
    try:
        with store.write() as conn:  # a config the env cannot build: training raises
            conn.exec_driver_sql("UPDATE jobs SET config = json_set(config, '$.env_id', 'NoSuchEnv-v0')")
    finally:
        store.dispose()
    failed = fa_cli.run_job(db)
    assert failed is not None and failed.outcome == "failed" and failed.error


def test_run_job_stops_instead_of_done_when_its_wal_is_deleted(tmp_path: Path) -> None:
    """The -wal and -shm files deleted while the job trains: its commits go to a file no other
    process reads, so run_job raises instead of returning done; a WAL SQLite itself recreated is
    no fault."""
    from fa_cli.errors import DatabaseReplaced

    spec = write_spec(tmp_path / "spec.toml", timesteps=512)
    db = str(tmp_path / "runs.sqlite")
    fa_cli.plan(spec, db)

    def delete_wal(_progress) -> None:
        for suffix in ("-wal", "-shm"):
            Path(f"{db}{suffix}").unlink(missing_ok=True)

    with pytest.raises(DatabaseReplaced, match=r"runs\.sqlite-shm and runs\.sqlite-wal were deleted or replaced"):
        fa_cli.run_job(db, heartbeat_seconds=0.01, on_progress=delete_wal)
    # The next process (this one keeps the deleted files' SQLite state: it never closed them, so that
    # no close could write the stale WAL back) gets a fresh WAL, the one at its path.
    reopen = ("import sys, fa_cli; from fa_cli.workers.faults import lost_wal_files; s = fa_cli.open_store(sys.argv[1]); "
              "c = s.engine.connect(); c.exec_driver_sql('SELECT count(*) FROM jobs').scalar(); "
              "print(lost_wal_files('sqlite:///' + sys.argv[1])); c.close(); s.dispose()")
    reopened = subprocess.run([sys.executable, "-c", reopen, db], capture_output=True, text=True, timeout=120)
    assert reopened.returncode == 0 and reopened.stdout.strip() == "[]", reopened.stdout + reopened.stderr


def test_opening_a_second_store_keeps_the_first_ones_wal(tmp_path: Path) -> None:
    """A store opened while another is open in the same process must not drop that one's SQLite
    locks (closing any descriptor of the file would): else another process's close deletes the WAL
    the first store reads and writes through, and it reads stale rows from then on."""
    from conftest import run_fa_process
    from fa_cli.workers.faults import lost_wal_files

    spec = write_spec(tmp_path / "spec.toml", timesteps=256)
    db = str(tmp_path / "runs.sqlite")
    fa_cli.plan(spec, db)
    first = fa_cli.open_store(db)
    try:
        with first.read() as conn:
            assert conn.exec_driver_sql("SELECT priority FROM jobs").scalar() == 0
        fa_cli.open_store(db, create=False).dispose()
        changed = run_fa_process("prioritize", "--priority", "5", "1", "--db", db)  # another process: opens, writes, closes
        assert changed.returncode == 0, changed.stderr
        assert Path(f"{db}-wal").exists() and lost_wal_files(f"sqlite:///{db}") == []
        with first.read() as conn:
            assert conn.exec_driver_sql("SELECT priority FROM jobs").scalar() == 5
    finally:
        first.dispose()


def test_work_needs_no_rich_and_leaves_the_signal_handlers_alone(tmp_path: Path) -> None:
    """plan and work in a process where rich cannot be imported; SIGINT's handler is Python's after."""
    spec = write_spec(tmp_path / "spec.toml", timesteps=256)
    code = (
        "import json, signal, sys\n"
        "sys.modules['rich'] = None  # any import of rich fails\n"
        "import fa_cli\n"
        f"db = {str(tmp_path / 'runs.sqlite')!r}\n"
        f"fa_cli.plan({str(spec)!r}, db, seeds=2)\n"
        "status = fa_cli.work(db, workers=1)\n"
        "rich = [m for m in sys.modules if m.startswith('rich') and sys.modules[m] is not None]\n"
        "del sys.modules['rich']  # fa_cli.report's package still prints its tables with rich\n"
        "frame = fa_cli.results(db)\n"
        "print(json.dumps({'status': status, 'jobs': sorted(set(frame['job_id'].tolist())), 'rich': rich,\n"
        "                  'done': sorted(set(frame['status'])), 'sigint': signal.getsignal(signal.SIGINT) is signal.default_int_handler}))\n"
    )
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.strip().splitlines()
    assert json.loads(lines[-1]) == {"status": 0, "jobs": [1, 2], "done": ["done"], "sigint": True, "rich": []}
    assert any("worker 0: job 1" in line for line in lines)  # the events, as plain lines


@pytest.mark.parametrize("name", fa_cli.__all__)
def test_the_api_is_documented_in_param_style(name: str) -> None:
    doc = getattr(fa_cli, name).__doc__ or ""
    assert doc.strip() and (":param " in doc or name in ("Plan", "JobResult")), name

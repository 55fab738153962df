"""Hostile input, part two (issue 38): databases and values crafted by someone else.

A database is data from elsewhere: its names, errors and configs are shown escaped, checked
before use, and a bad row costs only itself. Passwords never reach a message, ``ps`` or a
row. Each test here failed before its fix; the real thing runs (real SQLite files, the real
PostgreSQL, a real terminal for escapes, real FIFOs, a real foreign SQLite file).
"""

from __future__ import annotations

import hashlib
import os
import pty
import select as io_select
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
from sqlalchemy import text, update

from fa_cli.db.engine import open_store
from fa_cli.db.models import Job

from conftest import FA, REPO, job_row, run_fa, write_spec

LUNAR_SPEC = """
[defaults]
seeds = [0]
eval_points = 1
eval_episodes = 1
n_envs = 1
ppo = {{ n_steps = 64, batch_size = 32 }}

[[phase]]
name = {name}
env = "LunarLanderContinuous-v3"
arch = "mlp"
timesteps = 64
"""


def one_line(result: subprocess.CompletedProcess[str], *expected: str, code: int = 2) -> str:
    """Exit ``code``, one ``error:`` line on stderr, no traceback; returns it."""
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode == code, result.stdout + result.stderr
    assert "Traceback" not in result.stderr and len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    for text_ in expected:
        assert text_ in lines[0], lines[0]
    return lines[0]


def plan(tmp_path: Path, db: str, name: str = '"p"') -> subprocess.CompletedProcess[str]:
    spec = tmp_path / "spec.toml"
    spec.write_text(LUNAR_SPEC.format(name=name))
    return run_fa("plan", str(spec), "--db", db)


def set_row(db: str, job_id: int = 1, **values) -> None:
    store = open_store(db)
    try:
        with store.write() as conn:
            conn.execute(update(Job).where(Job.id == job_id).values(**values))
    finally:
        store.dispose()


def raw_sql(db: str, statement: str) -> None:
    store = open_store(db)
    try:
        with store.write() as conn:
            conn.execute(text(statement))
    finally:
        store.dispose()


def on_terminal(*args: str, timeout: float = 120) -> tuple[int, bytes]:
    """Run the real ``fa`` on a pseudo-terminal (rich sees a terminal) and return what it wrote."""
    pid, fd = pty.fork()
    if pid == 0:  # the child: fa, with the terminal as stdout and stderr
        os.chdir(REPO)
        os.execve(sys.executable, [*FA, *args], {**os.environ, "COLUMNS": "200", "TERM": "xterm-256color"})
    out = b""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        ready, _, _ = io_select.select([fd], [], [], 1.0)
        if ready:
            try:
                chunk = os.read(fd, 65536)
            except OSError:  # the child closed the terminal
                break
            if not chunk:
                break
            out += chunk
    _, status = os.waitpid(pid, 0)
    os.close(fd)
    return os.waitstatus_to_exitcode(status), out


# --- 2. markup and terminal control sequences from the database ---------------------------------


def test_markup_names_plan_and_show_as_text(tmp_path: Path, db_url: str) -> None:
    planned = plan(tmp_path, db_url, name='"[/x] [link=file:///etc/passwd]click[/link]"')
    assert planned.returncode == 0, planned.stderr
    assert "[/x] [link=file:///etc/passwd]click[/link]" in planned.stdout
    shown = run_fa("status", "--db", db_url)
    assert shown.returncode == 0, shown.stderr
    assert "[/x] [link=file:///etc/passwd]click[/link]" in shown.stdout


def test_control_characters_in_a_name_are_refused_at_plan_time(tmp_path: Path, sqlite_url: str) -> None:
    refused = plan(tmp_path, sqlite_url, name='"p\\u001b]0;owned\\u0007"')
    one_line(refused, "control character")
    assert not Path(sqlite_url.removeprefix("sqlite:///")).exists() or "jobs" not in str(refused.stdout)


def test_escape_sequences_from_the_database_never_reach_the_terminal(tmp_path: Path, db_url: str) -> None:
    assert plan(tmp_path, db_url).returncode == 0
    osc, link = "\x1b]0;owned\x07", "[link=file:///etc/passwd]x[/link]"
    set_row(db_url, phase=f"p{osc}", condition=f"Lunar|mlp{osc}{link}|F1|clean", status="failed",
            error=f"boom{osc}\x1b[2J{link}")
    code, out = on_terminal("status", "--db", db_url)
    assert code == 0, out
    assert b"\x1b]" not in out  # no OSC at all: no title change, no hyperlink (OSC 8)
    assert b"\x1b[2J" not in out and b"boom" in out and b"[link=file:///etc/passwd]x[/link]" in out


# --- 3. passwords -------------------------------------------------------------------------------


def test_no_password_in_any_message(tmp_path: Path) -> None:
    backup = run_fa("backup", str(tmp_path / "copy"), "--db", "postgresql+psycopg://postgres:hunter2@127.0.0.1:5432/x")
    assert "hunter2" not in backup.stdout + backup.stderr and "postgres:***@" in backup.stderr
    malformed = run_fa("status", "--db", "postgresql+psycopg://postgres:hunter2@[::1/x")
    one_line(malformed, "postgres:***@")
    assert "hunter2" not in malformed.stderr
    query = run_fa("status", "--db", "postgresql+psycopg://postgres@127.0.0.1:1/x?password=hunter2")
    assert query.returncode != 0 and "hunter2" not in query.stderr and "password=***" in query.stderr, query.stderr


@pytest.mark.slow  # a real fa work, on the real PostgreSQL
def test_no_password_reaches_ps_or_the_database(tmp_path: Path, pg_url: str) -> None:
    # The test server trusts local connections: a password in the URL is accepted and ignored.
    secret = pg_url.replace("postgres@", "postgres:hunter2@", 1)
    assert "hunter2" in secret
    assert run_fa("plan", str(write_spec(tmp_path / "s.toml")), "--db", secret).returncode == 0
    # Given through $FA_DB (never a command line of its own): fa must not put it on any, its workers' included.
    work = subprocess.Popen([*FA, "work", "--workers", "1", "--exit-when-empty"], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env={**os.environ, "COLUMNS": "200", "FA_DB": secret})
    seen: list[str] = []
    while work.poll() is None:
        for proc in Path("/proc").iterdir():
            try:
                if proc.name.isdigit():
                    seen.append((proc / "cmdline").read_bytes().decode(errors="replace"))
            except OSError:
                pass
        time.sleep(0.5)
    output = work.stdout.read()
    assert work.returncode == 0, output
    assert not [cmd for cmd in seen if "hunter2" in cmd]
    assert "hunter2" not in output
    store = open_store(pg_url, create=False)
    try:
        with store.read() as conn:
            tables = [t for (t,) in conn.execute(text("SELECT tablename FROM pg_tables WHERE schemaname = 'public'"))]
            for table in tables:
                dump = conn.execute(text(f'SELECT row_to_json(t)::text FROM "{table}" t')).scalars().all()
                assert not [row for row in dump if "hunter2" in row], table
    finally:
        store.dispose()


# --- 4. keys that write files -------------------------------------------------------------------


def test_tensorboard_log_is_refused_in_a_spec(tmp_path: Path, sqlite_url: str) -> None:
    spec = tmp_path / "spec.toml"
    spec.write_text(LUNAR_SPEC.format(name='"p"').replace("batch_size = 32", f'batch_size = 32, tensorboard_log = "{tmp_path}/tb"'))
    one_line(run_fa("plan", str(spec), "--db", sqlite_url), "ppo.tensorboard_log")
    assert not (tmp_path / "tb").exists()


# --- 6. a bad job row fails that job; the queue goes on ------------------------------------------


@pytest.mark.slow  # a real fa work trains the good job
def test_a_bad_row_fails_only_its_own_job(tmp_path: Path, db_url: str) -> None:
    spec = tmp_path / "spec.toml"
    spec.write_text(LUNAR_SPEC.format(name='"p"').replace("seeds = [0]", "seeds = [0, 1, 2, 3]"))
    assert run_fa("plan", str(spec), "--db", db_url).returncode == 0
    set_row(db_url, 3, config={**job_row(db_url, 3).config, "ppo": {"n_steps": 64, "batch_size": 32,
                                                                       "tensorboard_log": str(tmp_path / "tb")}})
    store = open_store(db_url)
    try:
        with store.write() as conn:
            if store.is_sqlite:  # SQLite stores any text: a config that is not JSON at all
                conn.execute(text("UPDATE jobs SET config = json_set(config, '$.newer_field', 1) WHERE id = 1"))
                conn.execute(text("UPDATE jobs SET config = 'not json {' WHERE id = 2"))
            else:  # PostgreSQL's json type holds only JSON: a JSON value that is no config
                conn.execute(text("UPDATE jobs SET config = (config::jsonb || '{\"newer_field\": 1}')::json WHERE id = 1"))
                conn.execute(text("UPDATE jobs SET config = '\"just a string\"'::json WHERE id = 2"))
    finally:
        store.dispose()
    work = run_fa("work", "--workers", "1", "--exit-when-empty", "--db", db_url, timeout=600)
    assert "Traceback" not in work.stdout + work.stderr, work.stdout + work.stderr
    store = open_store(db_url, create=False)
    try:
        with store.read() as conn:
            rows = {r.id: r for r in conn.execute(text("SELECT id, status, error, attempts FROM jobs"))}
    finally:
        store.dispose()
    assert [rows[i].status for i in (1, 2, 3, 4)] == ["failed", "failed", "failed", "done"], work.stdout
    assert "config key 'newer_field' is not one this fa knows" in rows[1].error
    assert "config" in rows[2].error and "\n" not in rows[2].error
    assert "ppo.tensorboard_log" in rows[3].error and not (tmp_path / "tb").exists()
    assert [rows[i].attempts for i in (1, 2, 3)] == [1, 1, 1]
    assert "job 1: config key 'newer_field'" in work.stdout


def test_reading_commands_skip_and_name_bad_rows(tmp_path: Path, db_url: str) -> None:
    """status and report leave out the rows fa cannot read and name each in one line; the good
    rows are shown and reported as ever."""
    import json

    import fa_cli

    spec = tmp_path / "spec.toml"
    spec.write_text(LUNAR_SPEC.format(name='"p"').replace("seeds = [0]", "seeds = [0, 1, 2]"))
    assert run_fa("plan", str(spec), "--db", db_url).returncode == 0
    assert fa_cli.run_job(db_url) == fa_cli.JobResult(job_id=1, outcome="done")  # a job the report can show
    raw_sql(db_url, "UPDATE jobs SET status = 'bogus' WHERE id = 2")
    named = ["skipped job 2: status 'bogus' is not one of queued, running, done, failed, cancelled"]
    if db_url.startswith("sqlite"):  # only SQLite stores text in an integer column
        raw_sql(db_url, "UPDATE jobs SET steps_done = 'abc', status = 'running' WHERE id = 3")
        named.append("skipped job 3: steps_done 'abc' is not an integer")
    shown = run_fa("status", "--db", db_url)
    assert shown.returncode == 0, shown.stderr
    assert [line for line in shown.stdout.splitlines() if line.startswith("skipped")] == named, shown.stdout
    snapshot = json.loads(run_fa("status", "--json", "--db", db_url).stdout)
    assert snapshot["totals"]["done"] == 1 and sum(snapshot["totals"].values()) == 3 - len(named)
    assert ["skipped " + name for name in snapshot["skipped"]] == named
    report = run_fa("report", "--db", db_url, "--out", str(tmp_path / "rep"))
    assert report.returncode == 0, report.stdout + report.stderr
    assert [line for line in report.stdout.splitlines() if line.startswith("skipped")] == named, report.stdout
    index = (tmp_path / "rep" / "index.md").read_text()
    assert all(f"- skipped `{line.removeprefix('skipped ')}`" in index for line in named), index
    if db_url.startswith("sqlite"):
        one_line(run_fa("render-policy", "3", "--db", db_url, "--out", str(tmp_path / "x.mp4")), "steps_done 'abc'")
    raw_sql(db_url, "UPDATE jobs SET status = 'bogus'")  # no row left that fa can read: one line that says so
    one_line(run_fa("report", "--db", db_url, "--out", str(tmp_path / "none")),
             "no job row", "that fa can read: skipped job 1: status 'bogus'", "and 2 more (`fa status` names them)")


# --- 7, 8, 11, 12: what a database path or file may be ------------------------------------------


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_a_fifo_is_refused_not_read(tmp_path: Path, sqlite_url: str) -> None:
    fifo = tmp_path / "fifo.sqlite"
    os.mkfifo(fifo)
    claims = tmp_path / "fifo.toml"
    os.mkfifo(claims)
    assert plan(tmp_path, sqlite_url).returncode == 0
    for args in (["status", "--db", str(fifo)], ["work", "--exit-when-empty", "--db", str(fifo)],
                 ["report", "--db", sqlite_url, "--claims", str(claims), "--out", str(tmp_path / "rep")]):
        one_line(subprocess.run([*FA, *args], cwd=REPO, capture_output=True, text=True, timeout=60), "FIFO")


def test_paths_that_are_no_database_file(tmp_path: Path) -> None:
    loop = tmp_path / "loop"
    loop.symlink_to(tmp_path / "loop2")
    (tmp_path / "loop2").symlink_to(loop)
    for db, says in ((str(tmp_path), "a folder"), ("/dev/null", "a device"), (str(loop), "a loop of symlinks"),
                     (str(tmp_path / ("x" * 300)), "a path too long"), ("", "--db is empty")):
        for command in (["status"], ["retry", "1"], ["upgrade"]):
            one_line(run_fa(*command, "--db", db), says)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["loop", "loop2"]


def test_failed_commands_leave_a_foreign_or_empty_file_unchanged(tmp_path: Path) -> None:
    foreign = tmp_path / "other-app.sqlite"
    conn = sqlite3.connect(foreign)
    conn.execute("CREATE TABLE notes (body TEXT)")
    conn.commit()
    conn.close()
    before = sha(foreign)
    assert foreign.read_bytes()[18:20] == b"\x01\x01"  # rollback-journal mode
    for command in (["plan", str(write_spec(tmp_path / "s.toml"))], ["retry", "1"], ["upgrade"], ["cancel", "1"],
                    ["status"]):
        one_line(run_fa(*command, "--db", str(foreign)), "not an fa database")
    assert sha(foreign) == before and sorted(p.name for p in tmp_path.iterdir()) == ["other-app.sqlite", "s.toml"]
    empty = tmp_path / "empty.sqlite"
    empty.touch()
    for command in (["upgrade"], ["retry", "1"]):
        one_line(run_fa(*command, "--db", str(empty)), "is empty")
    assert empty.stat().st_size == 0 and not Path(f"{empty}-wal").exists() and not Path(f"{empty}-shm").exists()


def test_a_stamped_database_without_tables_is_refused_at_once(tmp_path: Path) -> None:
    stamped = tmp_path / "stamped.sqlite"
    conn = sqlite3.connect(stamped)
    conn.execute("CREATE TABLE alembic_version (version_num VARCHAR(32) NOT NULL)")
    conn.execute("INSERT INTO alembic_version VALUES ('0003')")
    conn.commit()
    conn.close()
    started = time.monotonic()
    work = subprocess.run([*FA, "work", "--exit-when-empty", "--no-wait", "--db", str(stamped)], cwd=REPO,
                          capture_output=True, text=True, timeout=120)
    one_line(work, "not a complete fa database")
    assert time.monotonic() - started < 60
    one_line(run_fa("upgrade", "--db", str(stamped)), "not a complete fa database")


def test_filter_values_beyond_the_columns_are_one_line_on_both(tmp_path: Path, db_url: str) -> None:
    assert plan(tmp_path, db_url).returncode == 0
    for value in ("99999999999999999999999", "3000000000", "-3000000000"):
        one_line(run_fa("cancel", "--where", f"seed={value}", "--db", db_url), "at most 2,147,483,647")
    one_line(run_fa("cancel", "--where", "seed=١٢", "--db", db_url), "takes an integer")
    assert job_row(db_url).status == "queued"


def test_small_ones(tmp_path: Path, sqlite_url: str) -> None:
    spec = tmp_path / "bom.toml"
    spec.write_bytes(b"\xef\xbb\xbf" + LUNAR_SPEC.format(name='"p"').encode())
    assert run_fa("plan", str(spec), "--db", sqlite_url, "--dry-run").returncode == 0
    huge = plan(tmp_path, sqlite_url, name='"' + "n" * 10_000_000 + '"')
    assert huge.returncode == 2 and len(huge.stderr) < 2_000, len(huge.stderr)
    assert plan(tmp_path, sqlite_url).returncode == 0
    path = sqlite_url.removeprefix("sqlite:///")
    before = sha(Path(path))
    one_line(run_fa("cancel", "1", "--db", f"{sqlite_url}?mode=ro"), "fa sets SQLite's options itself")
    assert sha(Path(path)) == before and job_row(sqlite_url).status == "queued"


# --- 10. --stop-after during start-up -----------------------------------------------------------


@pytest.mark.slow  # real worker processes
def test_stop_after_during_start_up_stops_cleanly(tmp_path: Path, sqlite_url: str) -> None:
    assert plan(tmp_path, sqlite_url).returncode == 0
    work = run_fa("work", "--workers", "2", "--stop-after", "0.1s", "--db", sqlite_url, timeout=300)
    assert work.returncode == 0, work.stdout + work.stderr
    assert "killed by" not in work.stderr and job_row(sqlite_url).status == "queued"
    one_line(run_fa("work", "--stop-after", "١٢s", "--db", sqlite_url), "not a duration")


# --- 5. the lease holds through every phase of an attempt ----------------------------------------


@pytest.mark.slow  # two real fa work processes; one long evaluation
def test_a_long_eval_under_a_short_lease_loses_nothing(tmp_path: Path, db_url: str) -> None:
    from conftest import wait_for

    spec = tmp_path / "spec.toml"
    spec.write_text(LUNAR_SPEC.format(name='"p"').replace("eval_episodes = 1", "eval_episodes = 300"))
    assert run_fa("plan", str(spec), "--db", db_url).returncode == 0
    lease = ["--lease-seconds", "3", "--heartbeat-seconds", "0.5"]
    first = subprocess.Popen([*FA, "work", "--workers", "1", "--exit-when-empty", *lease, "--db", db_url], cwd=REPO,
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                             env={**os.environ, "COLUMNS": "200"})
    wait_for(lambda: job_row(db_url).status == "running", what="the first fa work to claim the job")
    # Another fa work waits for the first one's lease and takes the job over if it ever lapses:
    # while the model is built and while the 300 episodes are evaluated, no rollout sends heartbeats.
    second = subprocess.run([*FA, "work", "--workers", "1", "--exit-when-empty", *lease, "--db", db_url], cwd=REPO,
                            capture_output=True, text=True, timeout=600, env={**os.environ, "COLUMNS": "200"})
    out, _ = first.communicate(timeout=600)
    assert first.returncode == 0 and second.returncode == 0, out + second.stdout + second.stderr
    row = job_row(db_url)
    assert (row.status, row.attempts) == ("done", 1), out + second.stdout
    store = open_store(db_url, create=False)
    try:
        with store.read() as conn:
            outcomes = conn.execute(text("SELECT outcome FROM attempts ORDER BY id")).scalars().all()
    finally:
        store.dispose()
    assert outcomes == ["done"], out + second.stdout


def test_a_released_job_shows_the_step_it_resumes_from(tmp_path: Path, db_url: str) -> None:
    from fa_cli import queue

    assert plan(tmp_path, db_url).returncode == 0
    store = open_store(db_url)
    try:
        job = queue.claim(store, "host/1", lease_seconds=60)
        assert job is not None and job.invalid is None
        set_row(db_url, job.id, steps_done=5120, checkpoint_step=4096)
        queue.release(store, job)
    finally:
        store.dispose()
    row = job_row(db_url, job.id)
    assert (row.status, row.steps_done, row.checkpoint_step) == ("queued", 4096, 4096)

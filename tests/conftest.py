"""Shared fixtures: real temporary SQLite files, a real PostgreSQL database, the real CLI."""

from __future__ import annotations

import gc
import os
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from pg_server import start_private_server

REPO = Path(__file__).resolve().parent.parent
os.environ.setdefault("COLUMNS", "200")  # rich tables of in-process commands as wide as a subprocess's
FA = [sys.executable, "-m", "fa_cli.cli"]


@pytest.fixture
def sqlite_url(tmp_path: Path) -> str:
    return f"sqlite:///{tmp_path / 'runs.sqlite'}"


@pytest.fixture(scope="session")
def pg_admin_url() -> Iterator[str]:
    """A PostgreSQL server's admin database: ``FA_TEST_PG_URL`` when set (``.ci/run`` sets it),
    else a private server started for this test session from the installed PostgreSQL."""
    if os.environ.get("FA_TEST_PG_URL"):
        yield os.environ["FA_TEST_PG_URL"]
        return
    try:
        server = start_private_server()
    except RuntimeError as exc:
        pytest.skip(f"PostgreSQL tests: {exc}; or set FA_TEST_PG_URL, e.g. "
                    "postgresql+psycopg://postgres@127.0.0.1:5432/postgres")
    try:
        yield server.url
    finally:
        server.remove()


@pytest.fixture
def pg_url(pg_admin_url: str) -> Iterator[str]:
    """A fresh, empty PostgreSQL database for one test, dropped afterwards."""
    admin = pg_admin_url
    from sqlalchemy import create_engine, text

    name = f"fa_test_{uuid.uuid4().hex[:10]}"
    engine = create_engine(admin, isolation_level="AUTOCOMMIT")
    with engine.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    base, _, _ = admin.rpartition("/")
    yield f"{base}/{name}"
    with engine.connect() as conn:
        conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
    engine.dispose()


@pytest.fixture(params=["sqlite", "postgresql"])
def db_url(request: pytest.FixtureRequest) -> str:
    """The same test on SQLite and on PostgreSQL."""
    return request.getfixturevalue("sqlite_url" if request.param == "sqlite" else "pg_url")


# Commands whose point is not a process of their own run in this one through Typer's
# CliRunner: each subprocess would pay Python's start and the imports again (2-4 s).
# `fa work` (worker processes, signals) and `fa launch` (Slurm) stay real processes.
IN_PROCESS = {"plan", "status", "retry", "cancel", "prioritize", "upgrade", "backup", "prune", "report",
              "render-policy", "logs", "tensorboard"}


def run_fa(*args: str, cwd: Path | None = None, timeout: float = 600, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    """Run the real ``fa``: in-process for the commands in :data:`IN_PROCESS`, else in a subprocess.

    Either way the result is a ``CompletedProcess`` (returncode, stdout, stderr); an exception
    that escapes the CLI is exit status 1 with its traceback on stderr, as a process would show.
    """
    if args and args[0] in IN_PROCESS and cwd is None:
        return run_fa_in_process(*args, env=env)
    return run_fa_process(*args, cwd=cwd, timeout=timeout, env=env)


def run_fa_process(*args: str, cwd: Path | None = None, timeout: float = 600, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    """Run the real ``fa`` in a subprocess (workers are real processes)."""
    full_env = {**os.environ, "COLUMNS": "200", **(env or {})}
    return subprocess.run([*FA, *args], cwd=cwd, capture_output=True, text=True, timeout=timeout, env=full_env)


def run_fa_in_process(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    import traceback

    from typer.testing import CliRunner

    from fa_cli.cli import app

    result = CliRunner().invoke(app, list(args), env={"COLUMNS": "200", **(env or {})})
    gc.collect()  # close the command's database connections, as a process's exit would (SQLite then drops its WAL)
    stderr = result.stderr
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        stderr += "".join(traceback.format_exception(result.exception))
    return subprocess.CompletedProcess(["fa", *args], result.exit_code, result.stdout, stderr)


TINY_SPEC = """
[defaults]
seeds = [0]
eval_points = 2
eval_episodes = 2
n_envs = 2
ppo = {{ n_steps = 128, batch_size = 64 }}

[[phase]]
name = "tiny"
env = "{env}"
arch = {arch}
frame_stack = {stack}
noise = {noise}
timesteps = {timesteps}
"""


def write_spec(path: Path, *, env: str = "LunarLanderContinuous-v3", arch: str = '"mlp"', stack: int = 1,
               noise: str = '"none"', timesteps: int = 512) -> Path:
    path.write_text(TINY_SPEC.format(env=env, arch=arch, stack=stack, noise=noise, timesteps=timesteps))
    return path


def job_row(db: str, job_id: int = 1):
    """One job's row, read through a store that is closed again (workers may be writing)."""
    from sqlalchemy import select

    from fa_cli.db.engine import open_store
    from fa_cli.db.models import Job

    store = open_store(db, create=False)
    try:
        with store.read() as conn:
            return conn.execute(select(Job).where(Job.id == job_id)).one()
    finally:
        store.dispose()


def wait_for(predicate, timeout: float = 300, what: str = "condition", *, tolerate_errors: bool = False) -> None:
    """Poll ``predicate`` until true; with ``tolerate_errors`` an exception (a database mid-fault) counts as false."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if predicate():
                return
        except Exception:
            if not tolerate_errors:
                raise
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for {what}")


# --------------------------------------------------------------------------- the two tiers

_LEFT_OUT = pytest.StashKey[int]()  # how many slow tests this run leaves out
_USER_FILES = pytest.StashKey[dict[str, tuple[int, int]]]()


@pytest.fixture(autouse=True)
def _in_a_scratch_folder(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> None:
    """Every test runs in a folder of its own, without the user's FA_DB: a command that falls
    back to ./runs.sqlite opens a scratch file, never the checkout's database."""
    monkeypatch.chdir(tmp_path_factory.mktemp("cwd"))
    monkeypatch.delenv("FA_DB", raising=False)


def _user_databases() -> dict[str, tuple[int, int]]:
    """The default database a user's `fa` commands in the checkout write (the quick start's), with its WAL files."""
    paths = (REPO / name for name in ("runs.sqlite", "runs.sqlite-wal", "runs.sqlite-shm"))
    return {p.name: (p.stat().st_size, p.stat().st_mtime_ns) for p in paths if p.is_file()}


def pytest_sessionstart(session: pytest.Session) -> None:
    session.config.stash[_USER_FILES] = _user_databases()


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    """Fail the run if any test touched the checkout's own databases (the quick start's runs.sqlite)."""
    before = session.config.stash.get(_USER_FILES, None)
    if before is not None and _user_databases() != before:
        session.config.stash[_USER_FILES] = _user_databases()
        session.exitstatus = pytest.ExitCode.TESTS_FAILED
        print(f"\nerror: the tests changed the checkout's own runs.sqlite (in {REPO}): a test opened the user's database")


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--slow", action="store_true",
                     help="also run the slow tier (tests marked slow: real worker processes, faults, Slurm, trained jobs)")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Leave the slow tier out unless ``--slow`` asks for it or ``-m`` chooses the tests itself."""
    if config.getoption("--slow") or config.option.markexpr:
        return
    slow = [item for item in items if item.get_closest_marker("slow")]
    if slow:
        config.hook.pytest_deselected(items=slow)
        items[:] = [item for item in items if not item.get_closest_marker("slow")]
        config.stash[_LEFT_OUT] = len(slow)


def pytest_terminal_summary(terminalreporter, exitstatus: int, config: pytest.Config) -> None:
    left_out = config.stash.get(_LEFT_OUT, 0)
    if left_out:
        terminalreporter.write_line(f"{left_out} slow tests left out (real worker processes, faults, Slurm, trained jobs): "
                                    "`python -m pytest -q --slow` runs everything")

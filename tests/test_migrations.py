"""Schema revisions: an old database upgrades in place (after a backup), readers refuse to change it,
a newer one is refused, and a fresh one is created at the head revision, on SQLite and PostgreSQL."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest
from alembic import command
from alembic.script import ScriptDirectory
from sqlalchemy import create_engine, text
from typer.testing import CliRunner

from fa_cli.cli import app
from fa_cli.db.migrations import SCRIPTS, _config, backup_path
from fa_cli.errors import StoreError
from fa_cli.db.engine import Store, open_store, schema_revision
from fa_cli.db.models import SCHEMA_REVISION

runner = CliRunner()

CONFIG = {
    "env_id": "LunarLanderContinuous-v3", "arch": "frame_attention", "frame_stack": 4,
    "noise": {"type": "uniform", "dims": 2, "mode": "append"}, "seed": 0, "timesteps": 4096, "n_envs": 2,
    "normalize": False, "ppo": {"n_steps": 1024}, "arch_kwargs": {}, "attention_in": "actor",
    "eval_points": 2, "eval_episodes": 2, "phase": "old",
}
# A 4-token mean attention matrix; tokens 1 and 3 are noisy.
MATRIX = [[0.1, 0.2, 0.3, 0.4], [0.25, 0.25, 0.25, 0.25], [0.0, 0.5, 0.5, 0.0], [0.1, 0.1, 0.1, 0.7]]


def make_version_one(url: str) -> None:
    """A database exactly as fa 0.1 left it: schema_version 1, one job, per-episode ``train`` rows."""
    engine = create_engine(url)
    with engine.begin() as conn:
        command.upgrade(_config(conn), "0001")
        conn.execute(text("DROP TABLE alembic_version"))  # fa 0.1 knew nothing of Alembic
        conn.execute(
            text(
                "INSERT INTO jobs (id, key, phase, env_id, arch, condition, seed, config, status, priority, timesteps,"
                " steps_done, attempts, max_attempts, cancel_requested, noisy_positions)"
                " VALUES (1, 'k', 'old', 'LunarLanderContinuous-v3', 'frame_attention', 'c', 0, :config, 'done', 0,"
                " 4096, 4096, 1, 3, false, :noisy)"
            ),
            {"config": json.dumps(CONFIG), "noisy": json.dumps([1, 3])},
        )
        evals = [(2048, {"returns": [1.0], "attention": {"matrix": MATRIX, "noise_share": 0.5}}), (4096, {"returns": [2.0]})]
        for step, data in evals:
            conn.execute(
                text("INSERT INTO metrics (job_id, kind, timestep, value, data, attempt) VALUES (1, 'eval', :t, 1.0, :d, 1)"),
                {"t": step, "d": json.dumps(data)},
            )
        for step, ret, length in [(100, -5.0, 100), (2048, 3.0, 90), (3000, 7.5, 80), (4096, 1.0, 70)]:
            conn.execute(
                text("INSERT INTO metrics (job_id, kind, timestep, value, data, attempt) VALUES (1, 'train', :t, :r, :d, 1)"),
                {"t": step, "r": ret, "d": json.dumps({"length": length})},
            )
    engine.dispose()


def test_the_code_writes_the_scripts_head() -> None:
    from alembic.config import Config

    config = Config()
    config.set_main_option("script_location", str(SCRIPTS))
    assert ScriptDirectory.from_config(config).get_current_head() == SCHEMA_REVISION


def test_a_version_one_database_upgrades_and_readers_leave_it_alone(tmp_path: Path) -> None:
    path = tmp_path / "old.sqlite"
    make_version_one(f"sqlite:///{path}")
    before = hashlib.sha256(path.read_bytes()).hexdigest()

    result = runner.invoke(app, ["status", "--db", str(path)])  # a reading command
    assert result.exit_code == 2 and "fa upgrade" in result.output and "Traceback" not in result.output
    assert hashlib.sha256(path.read_bytes()).hexdigest() == before

    result = runner.invoke(app, ["upgrade", "--db", str(path)])
    assert result.exit_code == 0, result.output
    copy = Path(f"{path}.before-{SCHEMA_REVISION}-from-0001.bak")
    assert copy.exists() and "backup at" in result.output
    store = open_store(str(path), create=False)
    assert schema_revision(store) == SCHEMA_REVISION
    _check_upgraded(store)
    assert runner.invoke(app, ["upgrade", "--db", str(path)]).exit_code == 0  # again: nothing to do
    _check_upgraded(store)
    store.dispose()


def _check_upgraded(store: Store) -> None:
    with store.read() as conn:
        job = conn.execute(text("SELECT frame_stack, noise_type, noise_dims, noise_mode FROM jobs")).one()
        assert tuple(job) == (4, "uniform", 2, "append")
        kinds = dict(conn.execute(text("SELECT kind, count(*) FROM metrics GROUP BY kind")).all())
        assert kinds == {"eval": 2, "episodes": 2}  # one row per stretch between eval points
        rows = conn.execute(text("SELECT timestep, data FROM metrics WHERE kind = 'episodes' ORDER BY timestep")).all()
        stretches = [(t, json.loads(d) if isinstance(d, str) else d) for t, d in rows]
        assert stretches[0] == (2048, {"t": [100, 2048], "r": [-5.0, 3.0], "l": [100, 90]})
        assert stretches[1] == (4096, {"t": [3000, 4096], "r": [7.5, 1.0], "l": [80, 70]})
        data = conn.execute(text("SELECT data FROM metrics WHERE kind = 'eval' ORDER BY timestep")).scalars().first()
        attention = (json.loads(data) if isinstance(data, str) else data)["attention"]
        # real queries are rows 0 and 2: (0.2 + 0.4 + 0.5 + 0.0) / 2; noisy rows 1 and 3: (0.5 + 0.8) / 2
        assert attention["real_to_noisy"] == pytest.approx(0.55) and attention["noisy_to_noisy"] == pytest.approx(0.65)
        tables = set(conn.execute(text("SELECT name FROM sqlite_master WHERE type = 'table'")).scalars())
        assert "schema_version" not in tables and {"attempts", "alembic_version"} <= tables


def test_the_report_reads_an_upgraded_database(tmp_path: Path) -> None:
    from fa_cli.report.data import load_runs

    path = tmp_path / "old.sqlite"
    make_version_one(f"sqlite:///{path}")
    store = open_store(str(path), create=False, upgrade=True)
    (run,) = load_runs(store, metric="train")
    # The condition comes from the upgraded columns, not from the old row's condition string ('c').
    assert run.condition.frame_stack == 4 and run.condition.label == "LunarLanderContinuous-v3|frame_attention|F4|uniform-2"
    # 50 bins of 4096 steps: episodes at 100 -> bin 1, 2048 -> 25, 3000 -> 36, 4096 -> 49 (the last bin)
    assert list(run.train_y) == [-5.0, 3.0, 7.5, 1.0]
    assert run.attention[0].real_to_noisy == pytest.approx(0.55)
    store.dispose()


def test_a_newer_database_is_refused_unchanged(sqlite_url: str) -> None:
    store = open_store(sqlite_url)
    with store.write() as conn:
        conn.execute(text("UPDATE alembic_version SET version_num = '9999'"))
    store.dispose()
    with pytest.raises(StoreError, match="newer than this fa"):
        open_store(sqlite_url)
    with pytest.raises(StoreError, match="newer than this fa"):
        open_store(sqlite_url, create=False)


def test_a_fresh_database_is_created_at_the_head(db_url: str) -> None:
    store = open_store(db_url)
    assert schema_revision(store) == SCHEMA_REVISION
    assert backup_path(store, "0001") is None or str(backup_path(store, "0001")).endswith(".bak")
    store.dispose()


def test_upgrade_on_postgresql_is_repeatable(pg_url: str) -> None:
    make_version_one(pg_url)
    with pytest.raises(StoreError, match="fa upgrade"):
        open_store(pg_url, create=False)
    store = open_store(pg_url, create=False, upgrade=True)
    assert schema_revision(store) == SCHEMA_REVISION
    with store.read() as conn:
        kinds = dict(conn.execute(text("SELECT kind, count(*) FROM metrics GROUP BY kind")).all())
    assert kinds == {"eval": 2, "episodes": 2}
    store.dispose()
    store = open_store(pg_url, create=False, upgrade=True)  # a second upgrade changes nothing
    assert schema_revision(store) == SCHEMA_REVISION
    store.dispose()

"""Spec expansion and validation, idempotent planning, and the CLI's one-line errors."""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import replace
from pathlib import Path

import pytest
from typer.testing import CliRunner

from fa_cli.cli import app
from fa_cli.config import JobConfig, NoiseConfig
from fa_cli.queue import add_jobs, queue_counts
from fa_cli.errors import SpecError
from fa_cli.planning.spec import expand_spec
from fa_cli.db.engine import open_store

REPO = Path(__file__).resolve().parent.parent
runner = CliRunner()


def spec(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "spec.toml"
    path.write_text(text)
    return path


GRID = """
[defaults]
seeds = [0, 1]
[[phase]]
name = "grid"
env = "LunarLanderContinuous-v3"
arch = ["mlp", "frame_attention"]
frame_stack = [1, 4]
noise = { type = ["uniform", "gaussian"], dims = [10, 20] }
timesteps = 20000
ppo = { n_steps = 512, ent_coef = 0.0 }
"""


def test_grid_expands_with_preset_and_overrides(tmp_path: Path) -> None:
    jobs = expand_spec(spec(tmp_path, GRID))
    assert len(jobs) == 2 * 2 * 4 * 2
    config = jobs[0].config
    assert config.n_envs == 16 and config.ppo["gamma"] == 0.999  # from the preset
    assert config.ppo["n_steps"] == 512 and config.ppo["ent_coef"] == 0.0  # overridden
    assert config.ppo["policy_kwargs"]["net_arch"] == {"pi": [64, 64], "vf": [64, 64]}
    assert config.timesteps % config.rollout_steps == 0 and config.timesteps >= 20000
    assert len({job.config.key for job in jobs}) == len(jobs)
    assert {job.config.noise for job in jobs} == {NoiseConfig(t, k) for t in ("uniform", "gaussian") for k in (10, 20)}
    fa = [j.config for j in jobs if j.config.arch == "frame_attention"][0]
    assert fa.arch_kwargs["d_model"] > 0  # documented defaults recorded in the config


def test_key_is_stable_and_ignores_phase() -> None:
    a = JobConfig(env_id="LunarLanderContinuous-v3", seed=1, phase="one")
    b = JobConfig.from_dict({**a.to_dict(), "phase": "two"})
    assert a.key == b.key and len(a.key) == 16
    assert JobConfig(env_id="LunarLanderContinuous-v3", seed=2).key != a.key


def test_fields_added_later_keep_every_stored_jobs_key_and_condition() -> None:
    """grad_clip and noise.scale enter the key only when they depart from their defaults, so the
    jobs stored before they existed (the shipped example, the LunarLander run) keep their keys; the
    controls stored since keep theirs, their variant in their condition."""
    import sqlite3

    for path in (REPO / "runs.sqlite.example", REPO / "results" / "lunarlander.sqlite"):
        rows = sqlite3.connect(f"file:{path}?mode=ro&immutable=1", uri=True).execute(
            "SELECT key, condition, config FROM jobs").fetchall()
        assert rows, path
        for key, condition, config in rows:
            job = JobConfig.from_dict(json.loads(config))
            variant = condition.split("|", 4)[4] if condition.count("|") >= 4 else ""
            assert (job.key, job.condition, job.variant) == (key, condition, variant), path
    base = JobConfig(env_id="LunarLanderContinuous-v3", arch="frame_attention")
    scaled = JobConfig(env_id="LunarLanderContinuous-v3", arch="frame_attention", noise=NoiseConfig("uniform", 20, scale=0.5))
    assert len({base.key, replace(base, grad_clip="per_module").key, scaled.key,
                replace(scaled, noise=NoiseConfig("uniform", 20)).key}) == 4


def test_a_control_is_a_condition_of_its_own(tmp_path: Path) -> None:
    spec = tmp_path / "controls.toml"
    spec.write_text(
        '[defaults]\nenv = "LunarLanderContinuous-v3"\nframe_stack = 4\nseeds = [0]\n'
        '[[phase]]\nname = "paper"\narch = ["mlp", "frame_attention"]\nnoise = { type = "uniform", dims = 20 }\n'
        '[[phase]]\nname = "control-scale"\narch = ["mlp", "frame_attention"]\nnoise = { type = "uniform", dims = 20, scale = 0.1 }\n'
        '[[phase]]\nname = "control-critic"\narch = ["mlp", "frame_attention"]\nattention_in = "both"\nnormalize = true\n'
        '[[phase]]\nname = "control-clip"\narch = "frame_attention"\ngrad_clip = "per_module"\n'
    )
    conditions = {(j.config.phase, j.config.arch): j.config.condition for j in expand_spec(spec)}
    f4 = "LunarLanderContinuous-v3|{}|F4|"
    assert conditions == {
        ("paper", "mlp"): f4.format("mlp") + "uniform-20",
        ("paper", "frame_attention"): f4.format("frame_attention") + "uniform-20",
        ("control-scale", "mlp"): f4.format("mlp") + "uniform-20|noise-x0.1",
        ("control-scale", "frame_attention"): f4.format("frame_attention") + "uniform-20|noise-x0.1",
        ("control-critic", "mlp"): f4.format("mlp") + "clean|normalize",  # mlp has no attention to move
        ("control-critic", "frame_attention"): f4.format("frame_attention") + "clean|normalize+attention-both",
        ("control-clip", "frame_attention"): f4.format("frame_attention") + "clean|clip-per-module",
    }
    # The grouped engine clips as SB3 does: the per-module control is refused there, in one line.
    spec.write_text('[[phase]]\nname = "p"\nenv = "LunarLanderContinuous-v3"\narch = "frame_attention"\n'
                    'grad_clip = "per_module"\nengine = "grouped"\n')
    with pytest.raises(SpecError, match="per_module.*engine 'sb3' only"):
        expand_spec(spec)
    # Ant's preset normalizes: turning it off is the departure there.
    assert JobConfig(env_id="AntBulletEnv-v0", normalize=False).variant == "no-normalize"
    assert JobConfig(env_id="AntBulletEnv-v0", normalize=True).variant == ""


def test_only_filters_and_overrides(tmp_path: Path) -> None:
    path = spec(tmp_path, GRID)
    jobs = expand_spec(path, only=["arch=mlp", "noise=uniform-10"], seeds=3, timesteps=100)
    assert {j.config.seed for j in jobs} == {0, 1, 2}
    assert {(j.config.arch, j.config.noise.label) for j in jobs} == {("mlp", "uniform-10")}
    assert all(j.config.timesteps == j.config.rollout_steps for j in jobs)  # rounded up to one rollout


def test_planning_twice_adds_nothing(tmp_path: Path, sqlite_url: str) -> None:
    store = open_store(sqlite_url)
    jobs = expand_spec(spec(tmp_path, GRID))
    first = add_jobs(store, jobs)
    second = add_jobs(store, jobs)
    assert sum(first.added.values()) == len(jobs) and sum(first.existing.values()) == 0
    assert sum(second.added.values()) == 0 and sum(second.existing.values()) == len(jobs)
    assert queue_counts(store) == {"queued": len(jobs)}


@pytest.mark.parametrize(
    ("body", "expected"),
    [
        ('[[phase]]\nname="p"\nenv="LunarLanderContinuous-v3"\narch="mlp"\nfrobnicate=1\n', "unknown key 'frobnicate'"),
        ('[[phase]]\nname="p"\nenv="NoSuchEnv-v0"\narch="mlp"\n', "NoSuchEnv-v0"),
        ('[[phase]]\nname="p"\nenv="LunarLanderContinuous-v3"\narch="transformer"\n', "unknown arch 'transformer'"),
        ('[[phase]]\nname="p"\nenv="LunarLanderContinuous-v3"\narch="mlp"\nnoise={type="pink",dims=[3]}\n', "pink"),
        ('[[phase]]\nname="p"\nenv="LunarLanderContinuous-v3"\narch="mlp"\nnoise={type="ramp",dims=[0]}\n', "dims"),
        ('[[phase]]\nname="p"\nenv="LunarLanderContinuous-v3"\narch="mlp"\nnoise={type="ramp",dims=[9],mode="corrupt"}\n', "k <= d"),
        ('[[phase]]\nname="p"\nenv="LunarLanderContinuous-v3"\narch="mlp"\nframe_stack=0\n', "frame_stack"),
        ('[[phase]]\nname="p"\nenv="LunarLanderContinuous-v3"\narch="mlp"\ntimesteps=-5\n', "timesteps"),
        ('[[phase]]\nname="p"\nenv="LunarLanderContinuous-v3"\narch=[]\n', "empty list"),
        ('[[phase]]\nname="p"\nenv="LunarLanderContinuous-v3"\narch="mlp"\nseeds=[-1]\n', "negative seed"),
        ('[[phase]]\nname="p"\nenv="LunarLanderContinuous-v3"\narch="frame_attention"\narch_kwargs={depth=3}\n', "arch_kwargs.depth"),
        ("[[phase]\nname=", "does not parse"),
        ("", "at least one [[phase]]"),
    ],
)
def test_bad_specs_are_one_line_errors(tmp_path: Path, body: str, expected: str) -> None:
    path = spec(tmp_path, body)
    with pytest.raises(SpecError) as info:
        expand_spec(path)
    message = str(info.value)
    assert expected in message and str(path) in message and "\n" not in message


def test_cli_plan_errors_exit_2_without_traceback_and_change_nothing(tmp_path: Path, sqlite_url: str) -> None:
    good = spec(tmp_path, GRID)
    assert runner.invoke(app, ["plan", str(good), "--db", sqlite_url]).exit_code == 0
    store = open_store(sqlite_url)
    before = queue_counts(store)
    bad = tmp_path / "bad.toml"
    bad.write_text('[[phase]]\nname="p"\nenv="LunarLanderContinuous-v3"\narch="mlp"\nframe_stack=0\n')
    for args in (["plan", str(bad), "--db", sqlite_url], ["plan", str(tmp_path / "missing.toml"), "--db", sqlite_url],
                 ["plan", str(good), "--db", sqlite_url, "--only", "colour=red"],
                 ["plan", str(good), "--db", sqlite_url, "--only", "arch=hard_gated_attention"]):
        result = runner.invoke(app, args)
        assert result.exit_code == 2, result.output
        assert "Traceback" not in result.output and result.output.count("\n") <= 2
        assert "error:" in result.output
    assert queue_counts(store) == before


def test_cli_plan_reports_added_and_existing_with_cpu_hours(tmp_path: Path, sqlite_url: str) -> None:
    path = spec(tmp_path, GRID)
    first = runner.invoke(app, ["plan", str(path), "--db", sqlite_url])
    again = runner.invoke(app, ["plan", str(path), "--db", sqlite_url])
    assert first.exit_code == 0 and again.exit_code == 0
    assert "32" in first.output and "CPU-hours" in first.output
    row = [line for line in again.output.splitlines() if "grid" in line][0]
    assert row.split("│")[2].strip() == "0" and row.split("│")[3].strip() == "32"
    dry = runner.invoke(app, ["plan", str(path), "--dry-run"])
    assert dry.exit_code == 0 and "dry run" in dry.output


def test_unreachable_database_is_one_line(tmp_path: Path) -> None:
    result = runner.invoke(app, ["status", "--db", "postgresql+psycopg://nobody@127.0.0.1:1/none"])
    # a failure (exit 1), not a usage error: the database, not the command line, is at fault
    assert result.exit_code == 1 and "cannot open database" in result.output and "Traceback" not in result.output
    result = runner.invoke(app, ["status", "--db", str(tmp_path / "nothing.sqlite")])
    assert result.exit_code == 2 and "no database" in result.output


SHIPPED_PHASES = {  # jobs per phase of each shipped spec
    "example.toml": {"example-clean": 6, "example-uniform-20": 6},
    "grid.toml": {"grid-clean": 12, "grid-noise": 144},
    "paper.toml": {"clean": 12, "stack-sweep": 36, "noise": 144, "ablation": 90, "ramp-additive": 6, "ramp-additive-ant": 12,
                   "control-normalize": 12, "control-normalize-gaussian": 6, "control-scale-uniform": 12,
                   "control-scale-gaussian": 6, "control-attention-both": 6, "control-attention-both-ramp": 3,
                   "control-clip": 9},
    "smoke.toml": {"smoke-clean": 4, "smoke-noise": 6, "smoke-stack": 4, "smoke-attention": 2},
}


def test_shipped_specs_expand_to_their_phases_with_noise_where_it_belongs() -> None:
    assert {p.name for p in (REPO / "jobs").glob("*.toml")} == set(SHIPPED_PHASES)
    for name, phases in SHIPPED_PHASES.items():
        jobs = expand_spec(REPO / "jobs" / name)
        assert Counter(j.config.phase for j in jobs) == phases, name
        for job in jobs:
            noise = job.config.noise
            assert len(job.noisy_positions) == (0 if noise.type == "none" else noise.dims)
            assert list(job.noisy_positions) == sorted(set(job.noisy_positions))


def test_a_file_that_is_not_a_database_is_one_line(tmp_path: Path) -> None:
    junk = tmp_path / "junk.sqlite"
    junk.write_text("not a database, just text " * 100)
    result = runner.invoke(app, ["status", "--db", str(junk)])
    assert result.exit_code == 2 and "file is not a database" in result.output
    assert result.output.strip().count("\n") <= 1 and junk.read_text().startswith("not a database")


def test_unwritable_report_folder_is_one_line(tmp_path: Path) -> None:
    db = REPO / "runs.sqlite.example"
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    result = runner.invoke(app, ["report", "--db", f"sqlite:///{db}", "--out", str(blocker / "report")])
    assert result.exit_code == 2 and "cannot write the report" in result.output and "Traceback" not in result.output

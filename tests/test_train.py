"""Real tiny PPO runs of every arch in both envs, with noise and stacking, through `fa plan` and `fa work`."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import select

from fa_cli import checkpoints, queue
from fa_cli.config import JobConfig
from fa_cli.envs import build_vec_env, find_vecnormalize
from fa_cli.store import Job, Metric, open_store
from fa_cli.checkpoints import CheckpointError, load_model, unpack_checkpoint

from conftest import run_fa

SPEC = """
[defaults]
seeds = [0]
eval_points = 2
eval_episodes = 1
n_envs = 2
timesteps = 512
ppo = { n_steps = 128, batch_size = 64, n_epochs = 2 }

[[phase]]
name = "every-arch"
env = ["LunarLanderContinuous-v3", "AntBulletEnv-v0"]
arch = ["mlp", "frame_attention", "feature_attention", "selective_attention", "hard_gated_attention"]
frame_stack = 3
noise = { type = "uniform", dims = [10] }
"""


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> str:
    folder = tmp_path_factory.mktemp("train")
    db = f"sqlite:///{folder / 'runs.sqlite'}"
    (folder / "spec.toml").write_text(SPEC)
    assert run_fa("plan", str(folder / "spec.toml"), "--db", db).returncode == 0
    result = run_fa("work", "--db", db, "--workers", "2", "--exit-when-empty")
    assert result.returncode == 0, result.stdout + result.stderr
    return db


def rows(db: str, statement):
    with open_store(db).read() as conn:
        return conn.execute(statement).all()


def test_every_arch_finishes_in_both_envs(trained: str) -> None:
    jobs = rows(trained, select(Job.env_id, Job.arch, Job.status, Job.steps_done, Job.timesteps, Job.error))
    assert len(jobs) == 10
    for job in jobs:
        assert job.status == "done", (job.env_id, job.arch, job.error)
        assert job.steps_done == job.timesteps == 512


def test_eval_points_carry_behaviour_and_noise_positions(trained: str) -> None:
    for job_id, env_id, arch, noisy in rows(trained, select(Job.id, Job.env_id, Job.arch, Job.noisy_positions)):
        assert len(noisy) == 10 and len(set(noisy)) == 10
        evals = rows(trained, select(Metric.timestep, Metric.value, Metric.data)
                     .where(Metric.job_id == job_id, Metric.kind == "eval").order_by(Metric.timestep))
        assert [e.timestep for e in evals] == [256, 512]
        for e in evals:
            assert len(e.data["returns"]) == 1 and np.isfinite(e.value)
            behaviour = e.data["behaviour"]
            if env_id == "AntBulletEnv-v0":
                assert np.isfinite(behaviour["forward_distance"]) and np.isfinite(behaviour["forward_speed"])
            else:
                assert behaviour["landed"] in (0.0, 1.0) and behaviour["fuel"] >= 0
            if arch == "mlp":
                assert "attention" not in e.data
            else:
                attention = e.data["attention"]
                matrix = np.array(attention["matrix"])
                assert matrix.shape[0] == matrix.shape[1]
                np.testing.assert_allclose(matrix.sum(axis=1), 1.0, atol=1e-3)
                if matrix.shape[0] == (8 if env_id.startswith("Lunar") else 28) + 10:
                    assert 0.0 <= attention["noise_share"] <= 1.0
        train = rows(trained, select(Metric.timestep).where(Metric.job_id == job_id, Metric.kind == "train"))
        assert all(0 < t.timestep <= 512 for t in train)


def test_final_checkpoint_restores_model_and_normalization(trained: str) -> None:
    store = open_store(trained)
    (job_id, config) = rows(trained, select(Job.id, Job.config).where(Job.env_id == "AntBulletEnv-v0", Job.arch == "frame_attention"))[0]
    config = JobConfig.from_dict(config)
    assert config.normalize  # the Ant preset normalizes observations
    step = checkpoints.checkpoint_steps(store, job_id)[0]
    blob, sha = checkpoints.load_checkpoint(store, job_id, step)
    checkpoint = unpack_checkpoint(blob, sha, job_id=job_id, step=step)
    assert checkpoint.step == 512 and checkpoint.vecnormalize.obs_rms.count > 512
    venv = build_vec_env(config, training=False)
    model = load_model(checkpoint, venv, config)
    np.testing.assert_array_equal(find_vecnormalize(venv).obs_rms.mean, checkpoint.vecnormalize.obs_rms.mean)
    obs = venv.reset()
    again = load_model(unpack_checkpoint(blob, sha, job_id=job_id, step=step), build_vec_env(config, training=False), config)
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], again.predict(obs, deterministic=True)[0])
    assert model.num_timesteps == 512


def test_bad_checksum_is_a_clear_error(trained: str) -> None:
    store = open_store(trained)
    step = checkpoints.checkpoint_steps(store, 1)[0]
    blob, sha = checkpoints.load_checkpoint(store, 1, step)
    with pytest.raises(CheckpointError, match="corrupt"):
        unpack_checkpoint(blob[:-10], sha, job_id=1, step=step)
    with pytest.raises(CheckpointError, match="unreadable"):
        import hashlib

        junk = b"not a zip"
        unpack_checkpoint(junk, hashlib.sha256(junk).hexdigest(), job_id=1, step=step)


def test_status_json_counts(trained: str) -> None:
    result = run_fa("status", "--db", trained, "--json")
    assert result.returncode == 0 and '"done": 10' in result.stdout


def test_report_and_render_through_the_cli(trained: str, tmp_path: Path) -> None:
    report = run_fa("report", "--db", trained, "--out", str(tmp_path / "report"))
    assert report.returncode == 0, report.stderr
    assert (tmp_path / "report" / "index.md").is_file() and (tmp_path / "report" / "summary.csv").is_file()
    video = tmp_path / "job1.mp4"
    render = run_fa("render-policy", "1", "--db", trained, "--out", str(video), "--max-steps", "20")
    assert render.returncode == 0, render.stderr
    assert video.stat().st_size > 0 and str(video) in render.stdout
    missing = run_fa("render-policy", "99", "--db", trained, "--out", str(tmp_path / "x.mp4"))
    assert missing.returncode == 2 and "no job with id 99" in missing.stderr and "Traceback" not in missing.stderr
    assert not (tmp_path / "x.mp4").exists()

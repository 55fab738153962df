"""Real tiny PPO runs of every arch in both envs, with noise and stacking, through `fa plan` and `fa work`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from sqlalchemy import select

from fa_cli import records
from fa_cli.checkpoints import storage
from fa_cli.config import JobConfig
from fa_cli.envs import build_vec_env, find_vecnormalize
from fa_cli.db.engine import open_store
from fa_cli.db.models import Job, Metric
from fa_cli.checkpoints.format import unpack_checkpoint
from fa_cli.training.agent import load_model
from fa_cli.errors import CheckpointError

from conftest import run_fa

pytestmark = pytest.mark.slow  # real jobs of every arch in both envs through fa work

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
            behaviour, (episode,) = e.data["behaviour"], e.data["episodes"]
            assert sum(e.data["outcomes"].values()) == 1 and e.data["outcomes"].get(episode["outcome"]) == 1
            assert e.data["action_std"] >= 0.0
            if env_id == "AntBulletEnv-v0":
                assert np.isfinite(behaviour["forward_distance"]) and np.isfinite(behaviour["forward_speed"])
                assert 0.0 <= behaviour["moving_share"] <= 1.0 and episode["outcome"] in ("fell", "timed_out")
                assert behaviour["fell"] == float(episode["outcome"] == "fell")
            else:
                assert behaviour["at_rest_in_pad"] in (0.0, 1.0) and behaviour["fuel"] >= 0
                assert episode["outcome"] in ("landed", "crashed", "timed_out")
            if arch == "mlp":
                assert "attention" not in e.data
            else:
                attention = e.data["attention"]
                tokens = (8 if env_id.startswith("Lunar") else 28) + 10
                assert 0.0 < attention["entropy"] <= attention["max_entropy"] + 1e-9
                heads = len(attention["entropy_by_head"])
                if attention["tokens"] == tokens:  # attention over the feature tokens, noisy ones among them
                    assert attention["uniform_share"] == pytest.approx(10 / tokens)
                    for key in ("real_to_noisy", "noisy_to_noisy"):
                        assert 0.0 <= attention[key] <= 1.0 and len(attention[f"{key}_by_head"]) == heads
                # the d x d matrix only at the last eval point
                assert ("matrix" in attention) == (e.timestep == 512)
                if "matrix" in attention:
                    matrix = np.array(attention["matrix"])
                    assert matrix.shape == (attention["tokens"],) * 2
                    np.testing.assert_allclose(matrix.sum(axis=1), 1.0, atol=1e-3)
        stretches = rows(trained, select(Metric.timestep, Metric.data).where(Metric.job_id == job_id, Metric.kind == "episodes"))
        assert all(0 < t <= s.timestep <= 512 for s in stretches for t in s.data["t"])
        # PPO's diagnostics: one entry per update (2 rollouts of 256 steps), SB3's own key names
        updates = [u for r in rows(trained, select(Metric.data).where(Metric.job_id == job_id, Metric.kind == "ppo"))
                   for u in records.expand_ppo(r.data)]
        assert [t for t, _ in updates] == [256, 512]
        for _, values in updates:
            for key in ("train/approx_kl", "train/clip_fraction", "train/entropy_loss", "train/explained_variance",
                        "train/policy_gradient_loss", "train/value_loss", "train/learning_rate", "train/std",
                        "time/fps", "time/total_timesteps"):
                assert key in values and np.isfinite(values[key]), key
            modules = ["actor", "critic"] + (["extractor"] if arch != "mlp" else [])  # mlp's Flatten has no weights
            assert sorted(k for k in values if k.startswith("grad/") and k.endswith("_norm")) == sorted(
                f"grad/{m}_norm" for m in modules)
            assert 0.0 < values["grad/clip_factor"] <= 1.0
            for m in modules:
                assert values[f"grad/{m}_norm_clipped"] <= values[f"grad/{m}_norm"] + 1e-12
        assert [v["train/n_updates"] for _, v in updates] == [u * ppo_epochs(trained, job_id) for u in (1, 2)]


def ppo_epochs(url: str, job_id: int) -> int:
    (config,) = rows(url, select(Job.config).where(Job.id == job_id))[0]
    return int(config["ppo"].get("n_epochs", 10))


@pytest.mark.parametrize("arch", ["mlp", "frame_attention"])
def test_gradient_norms_per_module_before_and_after_the_clip(arch: str) -> None:
    from fa_cli.nets.registry import gradient_module
    from fa_cli.training.agent import build_model
    from fa_cli.training.callbacks import GradientNorms

    cfg = JobConfig(env_id="LunarLanderContinuous-v3", arch=arch, frame_stack=2, n_envs=1, seed=0)
    policy = build_model(cfg, build_vec_env(cfg)).policy
    obs = torch.randn(16, *policy.observation_space.shape)

    def backward(scale: float) -> dict[str, torch.Tensor]:
        policy.optimizer.zero_grad()
        _, values, log_prob = policy(obs)
        (scale * (values.sum() + log_prob.sum())).backward()
        return {n: p.grad.clone() for n, p in policy.named_parameters() if p.grad is not None}

    def module_norms(grads: dict[str, torch.Tensor]) -> dict[str, float]:
        squares: dict[str, float] = {}
        for name, grad in grads.items():
            squares[gradient_module(name)] = squares.get(gradient_module(name), 0.0) + float(grad.double().pow(2).sum())
        return {m: x ** 0.5 for m, x in squares.items()}

    meter = GradientNorms(policy, max_grad_norm=0.5, every=1)
    before = module_norms(backward(3.0))
    torch.nn.utils.clip_grad_norm_(policy.parameters(), 0.5)  # what SB3's PPO.train does next
    after = module_norms({n: p.grad for n, p in policy.named_parameters() if p.grad is not None})
    taken = meter.take()
    meter.close()
    assert ("extractor" in before) == (arch != "mlp") and set(before) >= {"actor", "critic"}
    assert set(taken) == {f"grad/{m}_norm" for m in before} | {f"grad/{m}_norm_clipped" for m in before} | {"grad/clip_factor"}
    assert taken["grad/clip_factor"] < 1.0  # this backward was clipped
    for module in before:
        assert taken[f"grad/{module}_norm"] == pytest.approx(before[module], rel=1e-4)
        assert taken[f"grad/{module}_norm_clipped"] == pytest.approx(after[module], rel=1e-4)
    assert meter.take() == {}  # taken means reset

    # One backward in `every` is measured, and take() gives the measured ones' mean.
    meter = GradientNorms(policy, max_grad_norm=0.5, every=2)
    norms = [module_norms(backward(scale))["actor"] for scale in (1.0, 5.0, 2.0)]
    assert meter.take()["grad/actor_norm"] == pytest.approx((norms[0] + norms[2]) / 2, rel=1e-4)
    meter.close()


def test_per_module_clip_clips_each_module_in_real_ppo_updates() -> None:
    """grad_clip = "per_module": every Adam step sees each module's gradient at most max_grad_norm,
    SB3's global clip is off, and the diagnostics say what each module got."""
    from fa_cli.training.agent import build_model
    from fa_cli.nets.registry import gradient_module
    from fa_cli.training.callbacks import DiagnosticsRecorder

    cfg = JobConfig(env_id="LunarLanderContinuous-v3", arch="frame_attention", frame_stack=2, n_envs=2, seed=0,
                    grad_clip="per_module", ppo={"n_steps": 64, "batch_size": 32, "n_epochs": 2, "max_grad_norm": 0.1})
    model = build_model(cfg, build_vec_env(cfg))
    assert model.max_grad_norm == float("inf") and model.fa_per_module_clip == 0.1
    seen: list[dict[str, float]] = []

    def record(optimizer, args, kwargs) -> None:  # runs after the clip's own pre-hook
        squares: dict[str, float] = {}
        for name, p in model.policy.named_parameters():
            if p.grad is not None:
                squares[gradient_module(name)] = squares.get(gradient_module(name), 0.0) + float(p.grad.double().pow(2).sum())
        seen.append({m: x ** 0.5 for m, x in squares.items()})

    model.policy.optimizer.register_step_pre_hook(record)
    diagnostics = DiagnosticsRecorder()
    model.learn(256, callback=diagnostics)
    assert len(seen) == 2 * 2 * 4  # 256 steps: 2 rollouts of 2 x 64, each an update of 2 epochs x 4 minibatches
    assert set(seen[0]) == {"extractor", "actor", "critic"}
    assert all(norm <= 0.1 * (1 + 1e-4) for step in seen for norm in step.values())
    assert any(norm > 0.099 for step in seen for norm in step.values())  # the clip did bite
    (_, update), *_ = diagnostics.updates
    assert "grad/clip_factor" not in update
    for module in ("extractor", "actor", "critic"):
        assert update[f"grad/{module}_norm_clipped"] <= min(0.1 * (1 + 1e-4), update[f"grad/{module}_norm"] + 1e-9)


def test_attention_meter_matches_a_direct_computation() -> None:
    from fa_cli.training.evaluation import AttentionMeter

    rng = np.random.default_rng(0)
    logits = rng.normal(size=(2, 5, 3, 6, 6))  # two eval steps of (batch 5, heads 3, d 6, d 6)
    weights = np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)
    noisy, real = [1, 4], [0, 2, 3, 5]
    meter = AttentionMeter(noisy)
    for w in weights:
        meter.add(torch.tensor(w, dtype=torch.float32))
    summary = meter.summary(keep_matrix=True)
    all_w = weights.reshape(10, 3, 6, 6)
    on_noisy = all_w[..., noisy].sum(-1)  # (samples, heads, queries)
    np.testing.assert_allclose(summary["real_to_noisy_by_head"], on_noisy[..., real].mean(axis=(0, 2)), rtol=1e-5)
    np.testing.assert_allclose(summary["noisy_to_noisy_by_head"], on_noisy[..., noisy].mean(axis=(0, 2)), rtol=1e-5)
    entropy = -(all_w * np.log(all_w)).sum(-1).mean(axis=(0, 2))
    np.testing.assert_allclose(summary["entropy_by_head"], entropy, rtol=1e-5)
    assert summary["uniform_share"] == pytest.approx(2 / 6) and summary["max_entropy"] == pytest.approx(np.log(6))
    np.testing.assert_allclose(summary["matrix"], all_w.mean(axis=(0, 1)), atol=1e-5)
    assert "matrix" not in meter.summary(keep_matrix=False)


def test_final_checkpoint_restores_model_and_normalization(trained: str) -> None:
    store = open_store(trained)
    (job_id, config) = rows(trained, select(Job.id, Job.config).where(Job.env_id == "AntBulletEnv-v0", Job.arch == "frame_attention"))[0]
    config = JobConfig.from_dict(config)
    assert config.normalize  # the Ant preset normalizes observations
    step = storage.checkpoint_steps(store, job_id)[0]
    blob, sha = storage.load_checkpoint(store, job_id, step)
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
    step = storage.checkpoint_steps(store, 1)[0]
    blob, sha = storage.load_checkpoint(store, 1, step)
    with pytest.raises(CheckpointError, match="corrupt"):
        unpack_checkpoint(blob[:-10], sha, job_id=1, step=step)
    with pytest.raises(CheckpointError, match="unreadable"):
        import hashlib

        junk = b"not a zip"
        unpack_checkpoint(junk, hashlib.sha256(junk).hexdigest(), job_id=1, step=step)


def test_status_json_counts(trained: str) -> None:
    result = run_fa("status", "--db", trained, "--json")
    assert result.returncode == 0, result.stderr
    shown = json.loads(result.stdout)
    assert shown["totals"] == {"queued": 0, "running": 0, "done": 10, "failed": 0, "cancelled": 0}
    assert shown["progress"]["steps_done"] == shown["progress"]["steps_total"] and shown["running"] == []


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
